"""The hook contract of the training loop, and the hooks that methods bring.

The loop (training/trainer.py) runs a compiled step, then its hooks in order. A hook
whose `in_step` is true is part of the step's cost (its time counts as training time:
the grid refresh, the precision switch); the others run after the step's time is taken,
and only after a finite step. nerfstudio's training callbacks are the model.

    hook.after_step(info)   after every step; info: StepInfo
    hook.end(info)          once, when the loop stops (info of the last step, or None)

The loop's own hooks (progress, stage health, held-out images, checkpoints) are in
training/hooks.py; a method adds its own through Method.hooks (methods/base.py).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, NamedTuple, Optional

import numpy as np


class StepStats(NamedTuple):
    """One train step's numbers: tensors out of the compiled step (train_step.py), floats
    in the hooks (StepStats.to_floats). Counts are over the stages and the replicas.

    loss: the sum of the stages' MSEs; finite: 1 when the update was applied, else 0;
    mlp_points: points the fields evaluated; composited_fraction: samples composited per
    MLP point (below 1 where the density mask drops samples); coarse_composited: the
    coarse stage's samples composited (0: the mask dropped them all); pool_factor: the
    coarse stage's; psnr, live_fraction: {stage: value}, live_fraction being the share of
    the stage's MLP points with sigma > 0; occupied_fraction: the grid's, set by its
    refresh hook (None without a grid); losses: the method's loss terms by name
    (Method.losses), whose sum is loss.
    """

    loss: Any
    finite: Any
    mlp_points: Any
    composited_fraction: Any
    coarse_composited: Any
    pool_factor: Any
    psnr: Dict[str, Any]
    live_fraction: Dict[str, Any]
    occupied_fraction: Any = None
    losses: Optional[Dict[str, Any]] = None

    def to_floats(self) -> "StepStats":
        return StepStats(*[_map(v, float) for v in self])

    @staticmethod
    def mean(window: List["StepStats"]) -> "StepStats":
        """Each number's mean over a window of steps (a stage or the grid's fraction over
        the steps that have it)."""
        def avg(values):
            values = [v for v in values if v is not None]
            return float(np.mean(values)) if values else None
        fields = {}
        for name in StepStats._fields:
            column = [getattr(w, name) for w in window]
            if isinstance(column[0], dict):
                fields[name] = {s: avg([c.get(s) for c in column]) for s in column[0]}
            else:
                fields[name] = avg(column)
        return StepStats(**fields)

    def scalars(self) -> Dict[str, float]:
        """The numbers by their TensorBoard names (train/<name>): psnr_<stage> and
        live_fraction_<stage> per stage, loss_<term> per loss term; None values left
        out."""
        out = {}
        for name, v in self._asdict().items():
            prefix = "loss" if name == "losses" else name
            items = ({f"{prefix}_{s}": x for s, x in v.items()} if isinstance(v, dict)
                     else {name: v})
            out.update({k: x for k, x in items.items() if x is not None})
        return out


def _map(v, fn):
    if isinstance(v, dict):
        return {k: _map(x, fn) for k, x in v.items()}
    return None if v is None else fn(v)


@dataclasses.dataclass
class StepInfo:
    """One finished step as the hooks see it.

    step: the global step after it; stats: its StepStats (floats), which in-step hooks
    may complete (stats._replace); last: the step the loop trains to; time_up: the time
    limit was reached with it; seconds_left: training time left under a time limit (None
    without one); finite: the step was applied (loss and gradients finite).
    """

    step: int
    stats: StepStats
    last: int
    time_up: bool = False
    seconds_left: Optional[float] = None
    finite: bool = True


class Hook:
    in_step = False

    def after_step(self, info: StepInfo) -> None:
        pass

    def end(self, info: Optional[StepInfo]) -> None:
        pass


class GridRefresh(Hook):
    """The grid methods: the grid sampler's update (a refresh from density_fn, sigma [N]
    at points [N, 3], when due) after a step."""

    in_step = True

    def __init__(self, estimator, density_fn: Callable):
        self.estimator, self.density_fn = estimator, density_fn

    def after_step(self, info: StepInfo) -> None:
        self.estimator.update(info.step, self.density_fn)
        info.stats = info.stats._replace(occupied_fraction=self.estimator.occupied_fraction)


class WarmupPrecision(Hook):
    """Under --precision=auto, cheaper_occ's unpruned warm-up steps may train in
    bfloat16 (precision.py): at the grid's first refresh the MLPs go back to the run's
    policy and retrace() makes the step anew in it."""

    in_step = True

    def __init__(self, policy, warmup: int, retrace: Callable[[], None]):
        self.policy, self.warmup, self.retrace = policy, warmup, retrace

    def after_step(self, info: StepInfo) -> None:
        if self.policy.warm and info.step >= self.warmup:  # the grid prunes from here
            self.policy.set(False)
            self.retrace()


class LevelRelease(Hook):
    """--hash_release_steps: a hash field's levels released for the next step
    (HashField.release), until every level is."""

    in_step = True

    def __init__(self, field):
        self.field = field

    def after_step(self, info: StepInfo) -> None:
        if info.step <= self.field.release_steps:
            self.field.release(info.step)


class XlaShapes(Hook):
    """cheaper_hash: the padded sizes the XLA field has met (each one compiled once, with
    its backward), logged when a new one appears, so that a run compiling anew every step
    would show at once. bucket_of: points -> padded size (fields/hash_field.py)."""

    def __init__(self, bucket_of: Callable[[int], int], log: Callable[[str], None],
                 sizes: set):
        self.bucket_of, self.log = bucket_of, log
        self.sizes = sizes  # the run's, kept across its train() calls

    def after_step(self, info: StepInfo) -> None:
        size = self.bucket_of(int(info.stats.mlp_points))
        if size not in self.sizes:
            self.sizes.add(size)
            self.log(f"step {info.step}: XLA field compiled for {size} points "
                     f"({len(self.sizes)} training shapes so far)")
