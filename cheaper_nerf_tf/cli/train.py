"""Train NeRF or Cheaper-NeRF: flags -> Config -> Trainer(config).train().

    python -m cheaper_nerf_tf.cli.train --flagfile=experiments/configs/lego.flags --method=cheaper
"""

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import config_from_flags, define_flags

define_flags()


def main(argv):
    from cheaper_nerf_tf.training.trainer import Trainer

    trainer = Trainer(config_from_flags(), log=cli.log)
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
    if not trainer.is_chief:  # evaluation, like checkpoints and logs, is the chief's
        return
    factor = trainer.view_factor()
    size = "full size" if factor == 1 else f"1/{factor} size"
    cli.log(f"the held-out test views for a person to look at, at {size}" + (
        "" if factor == 1 else " (--view_factor=1: full size; make eval scores full size)"))
    result = trainer.evaluate("test", max_images=trainer.cfg.train.eval_max_images or 4,
                              with_lpips=False, out_dir=f"{trainer.run_dir}/final_views",
                              factor=factor, log=cli.log)
    cli.log(f"held-out test views: PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.3f} "
            f"over {result['num_images']} images at {size}, rendered into "
            f"{trainer.run_dir}/final_views")


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
