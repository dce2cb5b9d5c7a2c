"""The training loop's own hooks: stage health, progress and summaries, held-out images,
checkpoints. The contract (Hook, StepInfo) and the hooks a method brings (the grid
refresh, the warm-up's precision, XLA shapes) are in methods/hooks.py.
"""

from __future__ import annotations

import time
from typing import Callable, Dict, List, Optional

from cheaper_nerf_tf.methods.hooks import Hook, StepInfo, StepStats
from cheaper_nerf_tf.training import summaries

__all__ = ["Hook", "StepInfo", "StepStats", "StageHealth", "Progress", "HeldoutImages",
           "Checkpoints"]


class StageHealth(Hook):
    """summaries.StepHealth's watch on each finite step (dead or stalled stages)."""

    def __init__(self, health):
        self.health = health

    def after_step(self, info: StepInfo) -> None:
        self.health.watch(info.step, info.stats)


# the longest a training run goes without a progress line (slow steps: a full-size
# vanilla step takes over a second, 50 of them over a minute)
QUIET_SECONDS = 30.0


class Progress(Hook):
    """A progress line and the train/ scalars every log_every steps, at least every
    QUIET_SECONDS, at the last step and when the time is up; `stats` keeps the last
    window's means (line's return: StepStats.scalars and the window's pace)."""

    def __init__(self, writer, every: int, line: Callable[..., Dict[str, float]]):
        self.writer, self.every, self.line = writer, every, line
        self.window: List[StepStats] = []
        self.steps = 0
        self.t0 = time.perf_counter()
        self.stats: Dict[str, float] = {}

    def after_step(self, info: StepInfo) -> None:
        self.window.append(info.stats)
        if (info.step % self.every == 0 or info.step == info.last or info.time_up
                or time.perf_counter() - self.t0 >= QUIET_SECONDS):
            self.stats = self.line(self.writer, info.step, self.window, self.t0,
                                   self.steps, info.seconds_left)
            self.window, self.steps, self.t0 = [], 0, time.perf_counter()

    def count(self) -> None:
        """One more step in the window, finite or not (seconds per step count them all)."""
        self.steps += 1


class HeldoutImages(Hook):
    """The held-out view in TensorBoard every `every` steps (0: never), rendered by
    render(c2w, camera) at the size of `preview` (the run's scene, maybe downscaled).

    Its PSNR ('heldout/psnr') is always scored at the full size of `scene`: on the view
    itself where the preview is full size; else on a full-size render of the same view,
    whenever that costs at most `share` of the wall time since the last one (the first
    cost estimated at pace() rays/s, training's pace, which rendering exceeds; none
    before a pace is known), so a downscaled preview never passes for a score.
    """

    def __init__(self, writer, every: int, render, scene, preview, depth01,
                 pace: Callable[[], Optional[float]], share: float = 0.1):
        self.writer, self.every = writer, every
        self.render, self.scene, self.preview, self.depth01 = render, scene, preview, depth01
        self.pace, self.share = pace, share
        self.full = (preview.height, preview.width) == (scene.height, scene.width)
        self.cost: Optional[float] = None  # seconds of the last full-size render
        self.since = time.perf_counter()

    def after_step(self, info: StepInfo) -> None:
        if not (self.every and info.step % self.every == 0):
            return
        summaries.log_heldout_view(self.writer, info.step,
                                   lambda c2w: self.render(c2w, self.preview), self.preview,
                                   self.depth01, score=self.full)
        if self.full:
            return
        pace = self.pace()
        cost = self.cost if self.cost is not None else (
            self.scene.height * self.scene.width / pace if pace else None)
        if cost is None or cost > self.share * (time.perf_counter() - self.since):
            return
        t0 = time.perf_counter()
        summaries.log_heldout_psnr(self.writer, info.step,
                                   lambda c2w: self.render(c2w, self.scene), self.scene)
        self.since = time.perf_counter()
        self.cost = self.since - t0


class Checkpoints(Hook):
    """A checkpoint every `every` steps (0: only at the end), and one at the end unless
    the last step was just saved or the run ended on non-finite steps."""

    def __init__(self, every: int, save: Callable[[], Optional[str]], step: Callable[[], int]):
        self.every, self.save, self.step = every, save, step
        self.last_finite = True

    def after_step(self, info: StepInfo) -> None:
        if self.every and info.step % self.every == 0:
            self.save()

    def end(self, info: Optional[StepInfo]) -> None:
        if self.last_finite and (not self.every or self.step() % self.every):
            self.save()
