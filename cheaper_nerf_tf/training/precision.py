"""--precision=auto: mixed_bfloat16 where the chip has bfloat16 units and the MLP's work
per step is large enough for them to pay, float32 otherwise.

Below some thousands of MLP points a step is a chain of small matmuls whose casts and
launches bfloat16 does not speed up: on a CPU with AMX, vanilla lego's 65k points a step
ran 1.7x faster in mixed_bfloat16 and cheaper_occ's 3.6k after its grid prunes 1.2x
slower, so the crossover lies between 3.6k and 14k points and MIN_POINTS sits in that
gap (docs/precision.md has the figures and the machine). The embedding and compositing stay in float32 under
either policy (fields/nerf.py, rendering/compositing.py).
"""

from __future__ import annotations

import contextlib
from typing import Optional, Sequence, Tuple

import tensorflow as tf

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.training.devices import cpu_bf16

# MLP points per train step from which mixed_bfloat16 is chosen (see above)
MIN_POINTS = 8192
# the fraction of pooled points an occupancy grid keeps once it prunes: 2200 of 16384 on
# lego_100 and about as few on the embedded scene (the grid runs prune from step 200 on)
GRID_KEEP = 0.15


def gpu_bf16() -> Optional[str]:
    """'GPU compute capability X.Y' when every visible GPU has 8.0 or more, else None."""
    caps = [tf.config.experimental.get_device_details(g).get("compute_capability")
            for g in tf.config.list_physical_devices("GPU")]
    if not caps or any(c is None or tuple(c) < (8, 0) for c in caps):
        return None
    return "GPU compute capability " + ".".join(map(str, min(tuple(c) for c in caps)))


def chip_bf16() -> Optional[str]:
    """The bfloat16 units of the device the run trains on (the GPUs where there are any)."""
    return gpu_bf16() if tf.config.list_physical_devices("GPU") else cpu_bf16()


def expected_points(cfg) -> float:
    """MLP points per train step that the config will evaluate (coarse + fine)."""
    r, b = cfg.render, cfg.train.batch_size
    grid = methods.get(r.method).grid
    if grid and r.render_step != 0:
        bound = r.budget_per_ray(True)
        coarse = b * bound if bound else b * r.n_samples
    else:
        coarse = b * r.n_samples / r.stage_pool_factor("coarse")
        if grid:
            coarse *= GRID_KEEP
    fine = 0.0
    if r.n_importance > 0:
        fine = b * (r.n_samples + r.n_importance) / r.stage_pool_factor("fine")
    return coarse + fine


def resolve(cfg) -> Tuple[str, str]:
    """(the policy --precision=auto runs, why), for this machine and config."""
    fixed = methods.get(cfg.render.method).fixed_precision(cfg)
    if fixed is not None:
        return fixed
    chip = chip_bf16()
    points = expected_points(cfg)
    if chip is None:
        return "float32", "no bfloat16 units on this device"
    if points < MIN_POINTS:
        return "float32", (f"{chip}, but about {points:.0f} MLP points per step, fewer than "
                           f"the {MIN_POINTS} where bfloat16 pays")
    return "mixed_bfloat16", f"{chip} and about {points:.0f} MLP points per step"


def warmup_policy(cfg, policy: str) -> Optional[str]:
    """'mixed_bfloat16' when a cheaper_occ run that auto put in float32 should run its
    warm-up in it (the chip has bfloat16 units and the unpruned warm-up steps evaluate
    at least MIN_POINTS MLP points: 16384 for a 1024-ray lego batch, 1.85x faster in
    bfloat16 here, against about 2k once the grid prunes); else None."""
    r = cfg.render
    if policy != "float32" or not methods.get(r.method).bf16_warmup or r.render_step != 0 \
            or r.occ_warmup <= 0:
        return None
    per_ray = r.n_samples // r.stage_pool_factor("coarse")
    bound = r.budget_per_ray(marching=False)
    if bound > 0:
        per_ray = min(per_ray, bound)
    if chip_bf16() is None or cfg.train.batch_size * per_ray < MIN_POINTS:
        return None
    return "mixed_bfloat16"


class PolicySwitch:
    """Which policy the fields' MLPs run in: the warm-up's (warmup_policy) or the run's.

    A switch changes the compute dtype of the functions traced after it; those traced
    before keep theirs (the trainer traces its step again at the switch).
    """

    def __init__(self, fields: Sequence, warm_policy: Optional[str], run_policy: str):
        self.fields, self.warm_policy, self.run_policy = list(fields), warm_policy, run_policy
        self.warm = False

    def set(self, warm: bool) -> bool:
        """Put the MLPs in the warm-up's policy (warm, if there is one) or the run's;
        returns whether they are in the warm-up's."""
        warm = warm and self.warm_policy is not None
        if warm != self.warm:
            for field in self.fields:
                field.set_mlp_policy(self.warm_policy if warm else self.run_policy)
        self.warm = warm
        return warm

    @contextlib.contextmanager
    def using(self, warm: bool):
        """The policy set(warm) gives inside the block, the previous one after it."""
        before = self.warm
        self.set(warm)
        try:
            yield
        finally:
            self.set(before)
