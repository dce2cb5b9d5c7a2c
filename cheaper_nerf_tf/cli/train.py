"""Train NeRF or Cheaper-NeRF: flags -> RunSetup (the resolved config) -> Trainer.train().

    python -m cheaper_nerf_tf.cli.train --flagfile=experiments/configs/lego.flags --method=cheaper
    python -m cheaper_nerf_tf.cli.train --flagfile=experiments/configs/fern.flags --budget=15m
"""

import time

from absl import flags

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import define_flags, setup_from_flags
from cheaper_nerf_tf.progress import fmt_seconds, parse_budget

define_flags()
flags.DEFINE_string("budget", "", "Train for this much training time, e.g. 15m, 900s, 1.5h "
                    "(make train BUDGET=15m): sets --max_seconds and lifts --max_steps; the "
                    "same command resumes with what is left.")
FLAGS = flags.FLAGS
# --max_steps under --budget: the time ends the run
BUDGET_MAX_STEPS = 10 ** 9


def apply_budget(values=FLAGS) -> None:
    """--budget=15m as --max_seconds=900 --max_steps=BUDGET_MAX_STEPS (a UserError for a
    text that is not a time)."""
    if values.budget:
        values.max_seconds = parse_budget(values.budget)
        values.max_steps = BUDGET_MAX_STEPS


def main(argv):
    from cheaper_nerf_tf.training.trainer import Trainer

    apply_budget()
    trainer = Trainer(setup_from_flags(cli.log), log=cli.log)
    t = trainer.cfg.train
    viewer = None
    if t.viewer and trainer.is_chief:
        from cheaper_nerf_tf.viewer.server import Viewer

        # at most about 15% of the time goes to the browser's frames, none without one
        viewer = Viewer(trainer, t.viewer_host, t.viewer_port, log=cli.log,
                        max_share=0.15).start()
    try:
        stats = trainer.train()
    finally:
        if viewer is not None:
            viewer.stop()
            cli.log("the viewer stopped with training: make view serves the checkpoint")
    if stats.get("steps_run"):
        cli.log(f"trained {stats['steps_run']} steps in {stats['seconds']:.0f} s; "
                f"checkpoints and TensorBoard logs in {trainer.run_dir}")
    if t.max_seconds > 0:
        cli.log(f"time budget: {trainer.elapsed:.0f} s of {t.max_seconds:.0f} s of training "
                f"used, at step {trainer.step_value}")
    if not trainer.is_chief:  # evaluation, like checkpoints and logs, is the chief's
        return
    final_views(trainer, stats)


# the end of make train scores at full size when that costs at most this many seconds, or
# FINAL_SHARE of the training time if more; otherwise it renders a preview (unscored)
FINAL_SECONDS, FINAL_SHARE = 120.0, 0.25


def final_views(trainer, stats) -> None:
    """The test views make eval scores, at full size, when affordable (their PSNR is
    make eval's); else a smaller preview for a person, with no PSNR."""
    scene, out_dir = trainer.scene, f"{trainer.run_dir}/final_views"
    positions = trainer.score_positions("test")
    n = len(positions) if positions is not None else min(
        trainer.cfg.train.eval_max_images, len(scene.splits["test"]))
    allowed = max(FINAL_SECONDS, FINAL_SHARE * stats.get("seconds", 0.0))
    cost = None if trainer.view_factor() == 1 else n * view_seconds(trainer, allowed / n)
    if cost is None or cost <= allowed:
        result = trainer.score("test", out_dir=out_dir, with_lpips=False, log=cli.log)
        cli.log(f"held-out test views: PSNR {result['psnr']:.2f} dB, SSIM "
                f"{result['ssim']:.3f} over {result['num_images']} views at full size "
                f"({scene.height}x{scene.width}), make eval's views; rendered into {out_dir}")
        return
    factor = trainer.view_factor()
    cli.log(f"scoring {n} test views at full size ({scene.height}x{scene.width}) would take "
            f"about {fmt_seconds(cost)}: make eval scores them; here, a preview at "
            f"1/{factor} size")
    count = trainer.preview(out_dir, factor, max_images=4, log=cli.log)
    cli.log(f"{count} test views at 1/{factor} size in {out_dir}: a preview, not a score "
            "(make eval prints the PSNR)")


# the probe view is this much smaller a side (1/16 of the rays)
PROBE_FACTOR = 4


def view_seconds(trainer, limit: float) -> float:
    """Seconds to render one full-size test view: a view at 1/PROBE_FACTOR size timed
    (after one at twice that factor, which traces the renderer) and scaled by the rays.
    Where training's pace (slower than rendering) puts a view far above limit (an
    800x800 vanilla view), that estimate, without rendering."""
    scene = trainer.scene
    pace = trainer.rays_per_second
    if pace and scene.height * scene.width / pace > 20 * limit:
        return scene.height * scene.width / pace
    pose = scene.poses[scene.splits["test"][0]]
    trainer.render_image(pose, scene.downscaled(2 * PROBE_FACTOR))
    probe = scene.downscaled(PROBE_FACTOR)
    t0 = time.perf_counter()
    trainer.render_image(pose, probe)
    seconds = time.perf_counter() - t0
    return seconds * scene.height * scene.width / (probe.height * probe.width)


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
