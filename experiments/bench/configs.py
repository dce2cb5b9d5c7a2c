"""What each benchmark run trains: the scene's flagfile plus the benchmark's overrides."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import List, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHARED_LEGO = os.path.join(ROOT, "..", "shared", "data", "nerf_synthetic", "lego_100")
METHODS = ("vanilla", "cheaper", "vanilla_equal_cost", "cheaper_occ", "vanilla_occ",
           "cheaper_hash", "cheaper_prop")
# the runs of the steps mode unless --methods says otherwise (the paper's table)
STEP_METHODS = ("vanilla", "cheaper", "vanilla_equal_cost", "cheaper_occ")
# the runs of the budget mode unless --methods says otherwise: the paper's two methods, the
# empty-space-skipping one and its hash-grid field (vanilla_equal_cost answers a per-step
# question)
BUDGET_METHODS = ("vanilla", "cheaper", "cheaper_occ", "cheaper_hash")
# the --method each benchmark run trains with
TRAIN_METHOD = {"vanilla": "vanilla", "vanilla_equal_cost": "vanilla", "cheaper": "cheaper",
                "cheaper_occ": "cheaper_occ", "vanilla_occ": "cheaper_occ",
                "cheaper_hash": "cheaper_hash", "cheaper_prop": "cheaper_prop"}
# vanilla_occ: NeRF (pool 1) with cheaper_occ's grid; the density mask it keeps drops only
# sigma == 0 samples, which composites exactly as dense NeRF does (render.render_masked)
METHOD_FLAGS = {"vanilla_occ": ("--pool_factor=1",)}
# the convergence study (--converge): the paper's network, pool 1 against pool 4, both on
# the grid so that training to convergence is affordable on a CPU
CONVERGE_METHODS = ("vanilla_occ", "cheaper_occ")
# the hierarchical study (--hierarchical): NeRF's two passes (64 coarse samples, 128 more
# drawn from the coarse weights for the fine pass, which runs on all 192), pooled on
# neither, both, or one pass, and the equal-cost controls: plain samples at the pooled
# counts (16 + 32 for both passes; 16 + 176 for the coarse pass alone, whose fine pass
# still sees 192 points). Pooling the fine pass alone (64 + 48 MLP points) has no plain
# control: the fine pass always holds the coarse samples, so it cannot have fewer.
HIERARCHICAL = (("h_vanilla", "vanilla", ("--n_importance=128",)),
                ("h_cheaper", "cheaper", ("--n_importance=128",)),
                ("h_pool_coarse", "cheaper", ("--n_importance=128", "--pool_fine=false")),
                ("h_pool_fine", "cheaper", ("--n_importance=128", "--pool_coarse=false")),
                ("h_equal_cost", "vanilla_equal_cost", ("--n_importance=128",)),
                ("h_equal_cost_coarse", "vanilla", ("--n_samples=16", "--n_importance=176")))
# the two-pass convergence study (--hierarchical --converge): pool 1 against pool 4 on
# both passes, on the occupancy grid, which prunes pooled points in empty cells on both
# passes (after pooling, so the groups of 4 are NeRF's own); at 1000 equal steps it moved
# neither run by more than the one-pass check did (experiments/results/lego-hierarchical-grid)
HIERARCHICAL_CONVERGE = (("h_vanilla_occ", "vanilla_occ", ("--n_importance=128",)),
                         ("h_cheaper_occ", "cheaper_occ", ("--n_importance=128",)))
# a budget run stops on time, not on a step count
BUDGET_MAX_STEPS = 100_000_000


@dataclasses.dataclass(frozen=True)
class Settings:
    """The benchmark's own settings (built from its flags in experiments/benchmark.py)."""
    scene: str
    data_dir: str
    steps: int = 1000
    eval_every: int = 250
    eval_images: int = 4
    quick: bool = False
    seed: int = 0
    precision: str = "float32"
    extra: Tuple[str, ...] = ()
    budget_seconds: float = 0.0  # > 0: the budget mode
    # > 0: evaluations at 0 s and at 60 s * eval_ratio ** k up to the budget (an open-ended
    # series, so that a larger budget later continues the same schedule); 0: budget_evals
    # log-spaced times from the first minute to the budget
    eval_ratio: float = 0.0
    # > 0: score every eval_stride-th test view (all of them where that leaves fewer than
    # 25); 0: eval_images views evenly spaced over the split
    eval_stride: int = 0
    # > 0 (budget mode): score each run's final state again on every final_stride-th test
    # view (all where that leaves fewer than 25), the figure quoted as its final quality
    final_stride: int = 0
    # (budget mode) training seconds at which each run is also scored on the final_stride
    # views (a target named at a time, quoted on enough views); added to the eval times
    score_at: Tuple[float, ...] = ()
    # label -> (a method of METHODS, its own --flag=value overrides): --variant
    variants: Tuple[Tuple[str, str, Tuple[str, ...]], ...] = ()
    # (budget mode) the learning rate: "constant" (the studies so far: a budget can grow),
    # or "budget", make train's --max_seconds decay over the budget (BudgetDecay)
    schedule: str = "constant"

    def base_method(self, name: str) -> str:
        return next((base for label, base, _ in self.variants if label == name), name)

    def variant_flags(self, name: str) -> Tuple[str, ...]:
        return next((f for label, _, f in self.variants if label == name), ())

    @property
    def budget(self) -> bool:
        return self.budget_seconds > 0


def default_scene(scene: str, data_dir: str, quick: bool) -> Tuple[str, str]:
    """(scene, data_dir): lego on ../shared's lego_100 when present, else embedded."""
    if scene:
        return scene, data_dir
    if os.path.isdir(SHARED_LEGO) and not quick:
        return "lego", data_dir or SHARED_LEGO
    return "embedded", data_dir


def parse_variant(text: str) -> Tuple[str, str, Tuple[str, ...]]:
    """'label:method:flag=value:flag=value' -> (label, method, ('--flag=value', ...))."""
    from cheaper_nerf_tf.errors import UserError

    parts = text.split(":")
    if len(parts) < 2 or not parts[0] or parts[1] not in METHODS or parts[0] in METHODS or any(
            "=" not in p for p in parts[2:]):
        raise UserError(f"--variant={text!r}: write label:method[:flag=value...] with a new "
                        f"label and a method of {', '.join(METHODS)}, e.g. "
                        "--variant=occ_march:cheaper_occ:render_step=-1")
    return parts[0], parts[1], tuple("--" + p.lstrip("-") for p in parts[2:])


def run_overrides(s: Settings, run_root: str, method: str) -> List[str]:
    """The flags of one run (a method or a --variant's label), after the scene's flagfile."""
    steps = BUDGET_MAX_STEPS if s.budget else s.steps
    # budget runs log once per round (the round's end forces a log line)
    log_every = 10 ** 8 if s.budget else max(s.eval_every, 1)
    base = ["--method=" + TRAIN_METHOD[s.base_method(method)],
            f"--max_steps={steps}", f"--run_dir={os.path.join(run_root, method)}",
            f"--seed={s.seed}", "--image_every=0", "--ckpt_every=0",
            f"--log_every={log_every}", f"--precision={s.precision}"]
    if s.budget and s.schedule == "budget":  # make train BUDGET=...'s schedule
        base.append(f"--max_seconds={s.budget_seconds}")
    if s.data_dir:
        base.append(f"--data_dir={s.data_dir}")
    if s.scene == "embedded":
        # the paper's scale on the embedded scene: 100x100 images, NeRF's full-width MLP
        base += ["--procedural_size=100", "--netwidth=256"]
    if s.quick:
        base += ["--procedural_size=32", "--netdepth=2", "--netwidth=32", "--n_samples=16",
                 "--batch_size=128", "--multires=4", "--multires_views=2", "--chunk=1024",
                 "--occ_resolution=16", "--occ_warmup=5",
                 "--occ_update_every=5",
                 "--hash_levels=4", "--hash_log2_size=10", "--hash_max_res=64",
                 "--hash_hidden=16"]
    base += list(METHOD_FLAGS.get(s.base_method(method), ()))
    base += [f"--{x.lstrip('-')}" for x in s.extra]
    return base + list(s.variant_flags(method))


def method_flagfile(scene_flags: str, method: str) -> List[str]:
    """["--flagfile=<the scene's file for the method>"] where there is one
    (experiments/configs/<scene>/<method>.flags, read after the scene's as make train
    reads it), else []."""
    stem = os.path.splitext(scene_flags)[0]
    own = os.path.join(stem, f"{method}.flags")
    return [f"--flagfile={own}"] if os.path.isfile(own) else []


def make_config(s: Settings, run_root: str, method: str):
    from cheaper_nerf_tf.cli.flags import config_from_flagfile

    flagfile = os.path.join(ROOT, "experiments", "configs", f"{s.scene}.flags")
    overrides = method_flagfile(flagfile, s.base_method(method)) + run_overrides(
        s, run_root, method)
    cfg = config_from_flagfile(flagfile, overrides)
    if s.base_method(method) == "vanilla_equal_cost":  # Cheaper-NeRF's pool factor, unpooled
        cheaper = config_from_flagfile(flagfile, overrides + ["--method=cheaper"])
        k = cheaper.render.stage_pool_factor("coarse")
        cfg = cfg.replace(render={"n_samples": cfg.render.n_samples // k,
                                  "n_importance": cfg.render.n_importance // k})
    return cfg


def eval_positions(n_test: int, eval_images: int, stride: int = 0) -> List[int]:
    """Positions in the test split of the scored images: every stride-th (all of them when
    that leaves fewer than 25: scoring.quoted_positions, make eval's rule), else
    eval_images evenly spaced."""
    import numpy as np

    from cheaper_nerf_tf.evaluation.scoring import quoted_positions

    if stride > 0:
        return quoted_positions(n_test, stride)
    return sorted({int(p) for p in np.linspace(0, n_test - 1, eval_images).round()})


def run_summary(trainer) -> dict:
    """The run's fixed facts for the report (sampling, grid, mask counters)."""
    t = trainer
    r = t.cfg.render
    return dict(n_samples=r.n_samples, n_importance=r.n_importance,
                pool_factor=r.stage_pool_factor("coarse"),
                pool_factor_fine=r.stage_pool_factor("fine") if r.n_importance else None,
                all_masked_steps=t.health.all_masked_steps, bad_steps=t.health.bad_steps,
                grid_points_per_step=t.grid_points / max(t.step_value, 1),
                occupied_fraction=(None if t.grid is None
                                   else float(t.grid.occupied_fraction())))


def config_of_run(run_dir: str):
    """The Config a trained run folder was trained with (its config.json), run_dir set."""
    from cheaper_nerf_tf.methods import config_of_record

    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    cfg = config_of_record({k: saved[k] for k in ("data", "model", "hash", "proposal", "render",
                                                  "train")
                            if k in saved})
    # a recorded --fresh was that start's, not the folder's: reading it resumes
    return cfg.replace(train={"run_dir": run_dir, "fresh": False})
