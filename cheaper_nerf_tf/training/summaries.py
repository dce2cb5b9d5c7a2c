"""What a run reports while it trains: progress lines, TensorBoard scalars, and a watch
on its steps (skipped, all-masked) and on each stage that says when one stops learning.

StageMonitor is plain Python over per-step numbers (no TensorFlow), so its rules are
tested directly. Summary writing takes an explicit tf.summary writer.
"""

from __future__ import annotations

import collections
import math
from typing import Callable, Deque, Dict, List, Optional, Sequence

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.errors import TrainingDiverged
from cheaper_nerf_tf.evaluation import metrics
from cheaper_nerf_tf.methods.hooks import StepStats
from cheaper_nerf_tf.progress import fmt_seconds

STAGES = ("coarse", "fine")
# the StepStats.scalars written as train/<name> (finite and coarse_composited drive the
# watch below instead)
SCALARS = ("loss", "psnr_coarse", "psnr_fine", "composited_fraction", "live_fraction_coarse",
           "live_fraction_fine", "mlp_points", "occupied_fraction", "pool_factor")


class StageMonitor:
    """Warns, once per episode, when a stage has stopped learning.

    A stage is *dead* when its density has been 0 on every sample it evaluated for
    `patience` consecutive steps (a dead ReLU: no gradient reaches its density, so it
    cannot recover by itself). A stage is *stalled* when, over the last `patience`
    steps, its PSNR rose less than `still_db` while another stage's rose more than
    `moving_db` (PSNRs are averaged over `smooth` steps at each end of the window,
    default a quarter of it: a 256-ray batch's PSNR scatters by about 1 dB a step, and
    10-step means still differed by 1.1 dB on a flat stretch of a hierarchical run).
    A warning is given again only after the stage has recovered (a dead stage: some
    density again; a stalled one: risen by `moving_db`, as the mover did).

    update() takes per-step {stage: psnr} and {stage: live fraction} (the fraction of
    the stage's MLP points with density > 0) and returns the warning lines of this step.
    """

    def __init__(self, stages: Sequence[str], patience: int = 200, still_db: float = 0.1,
                 moving_db: float = 1.0, smooth: Optional[int] = None):
        self.stages = list(stages)
        self.patience = int(patience)
        self.still_db, self.moving_db = still_db, moving_db
        quarter = max(1, self.patience // 4)
        self.smooth = quarter if smooth is None else max(1, min(int(smooth), quarter))
        self.history: Dict[str, Deque[float]] = {
            s: collections.deque(maxlen=self.patience + 1) for s in self.stages}
        self.zero_run = {s: 0 for s in self.stages}
        self.warned = {(s, kind): False for s in self.stages for kind in ("dead", "stalled")}
        self.warnings = 0

    def _gain(self, stage: str) -> Optional[float]:
        h = self.history[stage]
        if len(h) <= self.patience:
            return None
        first = list(h)[:self.smooth]
        last = list(h)[-self.smooth:]
        return float(np.mean(last) - np.mean(first))

    def update(self, step: int, psnr: Dict[str, float],
               live: Dict[str, float]) -> List[str]:
        if self.patience <= 0:
            return []
        lines = []
        for s in self.stages:
            if s in psnr and math.isfinite(psnr[s]):
                self.history[s].append(psnr[s])
            if s in live:
                self.zero_run[s] = self.zero_run[s] + 1 if live[s] == 0 else 0
        gains = {s: self._gain(s) for s in self.stages}
        for s in self.stages:
            dead = self.zero_run[s] >= self.patience
            if dead and not self.warned[(s, "dead")]:
                self.warned[(s, "dead")] = True
                lines.append(
                    f"step {step}: the {s} stage's density has been 0 on every sample for "
                    f"{self.zero_run[s]} steps (a dead ReLU: it gets no gradient and cannot "
                    "recover): restart it with a lower --lrate or "
                    "--density_activation=softplus" + _size_hint(s))
            elif not dead:
                self.warned[(s, "dead")] = False
            others = [o for o in self.stages if o != s and gains[o] is not None]
            mover = max(others, key=lambda o: gains[o], default=None)
            stalled = (gains[s] is not None and gains[s] < self.still_db and mover is not None
                       and gains[mover] > self.moving_db)
            if stalled and not self.warned[(s, "stalled")] and not self.warned[(s, "dead")]:
                self.warned[(s, "stalled")] = True
                level = float(np.mean(list(self.history[s])[-self.smooth:]))
                lines.append(
                    f"step {step}: the {s} stage's PSNR has stayed at {level:.2f} dB for "
                    f"{self.patience} steps while the {mover} stage's rose "
                    f"{gains[mover]:.1f} dB: the {s} stage is not learning; try a lower "
                    "--lrate or --density_activation=softplus" + _size_hint(s))
            elif gains[s] is not None and gains[s] >= self.moving_db:  # not noise: risen
                self.warned[(s, "stalled")] = False
        self.warnings += len(lines)
        return lines


class StepHealth:
    """The run's watch over its steps: skipped (non-finite) steps, steps whose density
    mask dropped every coarse sample, and stages that stopped learning (StageMonitor).
    Counts run over every train() call of one process.

    Args:
      stages: the run's stage names; patience: --stall_steps; max_bad: --max_bad_steps;
      use_mask, has_grid: what the all-masked message says; log: the run's logger.
    """

    def __init__(self, stages: Sequence[str], *, patience: int, max_bad: int,
                 use_mask: bool, has_grid: bool, log: Callable[[str], None]):
        self.monitor = StageMonitor(stages, patience=patience)
        self.max_bad, self.use_mask, self.has_grid, self.log = max_bad, use_mask, has_grid, log
        self.bad_steps = 0
        self.all_masked_steps = 0

    def counters(self) -> Dict[str, float]:
        return {"all_masked_steps": self.all_masked_steps, "bad_steps": self.bad_steps,
                "stage_warnings": self.monitor.warnings}

    def bad_step(self, writer, step: int, bad_run: int, run_dir: str) -> int:
        """Count a skipped step (the bad_run-th in a row); raise TrainingDiverged after
        max_bad in a row. Returns bad_run."""
        self.bad_steps += 1
        self.log(f"step {step}: non-finite loss or gradient, update skipped "
                 f"({bad_run} in a row, {self.bad_steps} in all)")
        with writer.as_default(step=step):
            tf.summary.scalar("train/bad_steps", self.bad_steps)
        if bad_run >= self.max_bad:
            raise TrainingDiverged(
                f"{bad_run} consecutive steps had a NaN/Inf loss or gradient at step {step}; "
                f"the last good checkpoint is kept in {run_dir}: lower --lrate, or use "
                "--precision=float32")
        return bad_run

    def watch(self, step: int, stats: StepStats) -> None:
        """Say when the mask dropped every coarse sample, or when a stage stopped learning
        (stats: the step's, floats)."""
        if self.use_mask and stats.coarse_composited == 0:
            self.all_masked_steps += 1
            if self.all_masked_steps == 1 or self.all_masked_steps % 100 == 0:
                why = (" (or the occupancy grid pruned them: see train/occupied_fraction)"
                       if self.has_grid else "")
                self.log(f"step {step}: the density mask dropped every coarse sample{why} "
                         f"({self.all_masked_steps} such steps): sigma is 0 everywhere on "
                         "this batch, so the loss has no density gradient; if this persists "
                         "use --density_activation=softplus")
        for line in self.monitor.update(step, stats.psnr, stats.live_fraction):
            self.log(f"warning: {line}")


def _size_hint(stage: str) -> str:
    return (", or a fine network of the coarse one's size (--netwidth_fine=0 "
            "--netdepth_fine=0 follow --netwidth/--netdepth)" if stage == "fine" else "")


def write_scalars(writer, step: int, mean: Dict[str, float], extra: Dict[str, float]) -> None:
    """The train/ scalars of one logging window."""
    with writer.as_default(step=step):
        for k in SCALARS:
            if k in mean:
                tf.summary.scalar(f"train/{k}", mean[k])
        for k, v in extra.items():
            tf.summary.scalar(f"train/{k}", v)


def progress_line(step: int, max_steps: int, mean: StepStats, sec_per_step: float,
                  use_mask: bool, use_grid: bool, seconds_left: Optional[float] = None) -> str:
    """One progress line of a window's means; seconds_left: a time-limited call's
    remaining training time (shown instead of the ETA to max_steps, and no max_steps)."""
    fine = mean.psnr.get("fine")
    psnr = mean.psnr["coarse"] if fine is None else fine
    coarse = "" if fine is None else f" (coarse {mean.psnr['coarse']:.2f})"
    extra = f" composited {mean.composited_fraction:.3f}" if use_mask else ""
    if use_grid:
        occupied = mean.occupied_fraction
        extra += (f" MLP points {mean.mlp_points:.0f} occupied "
                  f"{float('nan') if occupied is None else occupied:.3f}"
                  f" pool {mean.pool_factor:.1f}")
    eta = (max_steps - step) * sec_per_step if seconds_left is None else seconds_left
    total = "" if seconds_left is not None else f"/{max_steps}"
    return (f"step {step}{total} loss {mean.loss:.5f} psnr {psnr:.2f}"
            f"{coarse}{extra} {1 / sec_per_step:.2f} it/s ETA {fmt_seconds(eta)}")


def write_images(writer, step: int, rendered: Dict[str, np.ndarray], target: np.ndarray,
                 depth01: np.ndarray, psnr: Optional[float]) -> None:
    """A held-out view: rendered and target rgb, depth in [0, 1], opacity, and its PSNR
    (None: a preview below full size, whose PSNR is not a score and is not logged)."""
    with writer.as_default(step=step):
        tf.summary.image("heldout/rgb", np.stack([rendered["rgb"], target]), max_outputs=2)
        tf.summary.image("heldout/depth", depth01[None, ..., None])
        tf.summary.image("heldout/acc", rendered["acc"][None, ..., None])
        if psnr is not None:
            tf.summary.scalar("heldout/psnr", psnr)


def heldout_index(scene) -> int:
    """The held-out view TensorBoard shows: the first val view (test where there is none)."""
    split = "val" if len(scene.splits.get("val", [])) else "test"
    return int(scene.splits[split][0])


def log_heldout_view(writer, step: int, render: Callable[[np.ndarray], Dict], scene,
                     depth01: Callable[[np.ndarray], np.ndarray], score: bool = True) -> None:
    """TensorBoard's held-out image, rendered by render(c2w) beside its target, with
    depth01(depth); and its PSNR where score (the view is at the scene's full size)."""
    idx = heldout_index(scene)
    out = render(scene.poses[idx])
    target = scene.images[idx]
    psnr = metrics.psnr(np.clip(out["rgb"], 0, 1), target) if score else None
    write_images(writer, step, out, target, depth01(out["depth"]), psnr)


def log_heldout_psnr(writer, step: int, render: Callable[[np.ndarray], Dict], scene) -> None:
    """'heldout/psnr': the held-out view rendered by render(c2w) at the full size of scene."""
    idx = heldout_index(scene)
    out = render(scene.poses[idx])
    with writer.as_default(step=step):
        tf.summary.scalar("heldout/psnr", metrics.psnr(np.clip(out["rgb"], 0, 1),
                                                       scene.images[idx]))
