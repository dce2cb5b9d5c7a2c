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
from typing import Callable, Dict, Optional


@dataclasses.dataclass
class StepInfo:
    """One finished step as the hooks see it.

    step: the global step after it; out: its statistics (floats), which in-step hooks
    may add to; last: the step the loop trains to; time_up: the time limit was reached
    with it; seconds_left: training time left under a time limit (None without one);
    finite: the step was applied (loss and gradients finite).
    """

    step: int
    out: Dict[str, float]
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
    """The grid methods: the estimator's update (a grid refresh when due) after a step."""

    in_step = True

    def __init__(self, estimator):
        self.estimator = estimator

    def after_step(self, info: StepInfo) -> None:
        self.estimator.update(info.step)
        info.out["occupied_fraction"] = self.estimator.occupied_fraction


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


class XlaShapes(Hook):
    """cheaper_hash: the padded sizes the XLA field has met (each one compiled once, with
    its backward), logged when a new one appears, so that a run compiling anew every step
    would show at once. bucket_of: points -> padded size (fields/hash_field.py)."""

    def __init__(self, bucket_of: Callable[[int], int], log: Callable[[str], None],
                 sizes: set):
        self.bucket_of, self.log = bucket_of, log
        self.sizes = sizes  # the run's, kept across its train() calls

    def after_step(self, info: StepInfo) -> None:
        size = self.bucket_of(int(info.out["mlp_points"]))
        if size not in self.sizes:
            self.sizes.add(size)
            self.log(f"step {info.step}: XLA field compiled for {size} points "
                     f"({len(self.sizes)} training shapes so far)")
