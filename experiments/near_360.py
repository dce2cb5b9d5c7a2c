"""Where a 360 scene's rays start, on the procedural 360 capture: a short run at each
--near, scored on its held-out views (the capture of tests/test_unbounded.py: 48 views
of 96x72 around a ball inside a textured shell, the ball 0.75 from the cameras).

    python -m experiments.near_360 --nears=default,0.05

Prints one line a setting: the scene's near, held-out PSNR and SSIM.
"""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

flags.DEFINE_list("nears", ["default", "0.05"], "--near of each run ('default': the loader's).")
flags.DEFINE_integer("steps", 300, "Steps a run.")
FLAGS = flags.FLAGS


def main(argv):
    from cheaper_nerf_tf.cli import flags as cli_flags
    from cheaper_nerf_tf.data import procedural_360
    from cheaper_nerf_tf.training import setup
    from cheaper_nerf_tf.training.trainer import Trainer

    tmp = tempfile.mkdtemp(prefix="near_360_")
    capture = procedural_360.write_capture(os.path.join(tmp, "capture"), n_views=48,
                                           width=96, height=72)
    for near in FLAGS.nears:
        extra = [] if near == "default" else [f"--near={near}"]
        cfg = cli_flags.config_from_flagfile("experiments/configs/custom.flags", [
            "--flagfile=experiments/configs/custom/cheaper_prop.flags",
            f"--data_dir={capture}", f"--run_dir={tmp}/run-{near}",
            f"--max_steps={FLAGS.steps}", "--batch_size=256", "--n_samples=16",
            "--prop_samples=32,16", "--hash_log2_size=12", "--hash_max_res=64",
            "--image_every=0", "--ckpt_every=0", f"--log_every={FLAGS.steps}"] + extra)
        rs = setup.resolve(cfg, log=lambda s: None)
        trainer = Trainer(rs, log=lambda s: None)
        trainer.train()
        m = trainer.evaluate("test", with_lpips=False, write=False)
        print(f"--near={near} (rays from {rs.scene.near:g}), {FLAGS.steps} steps: held-out "
              f"PSNR {m['psnr']:.2f}, SSIM {m['ssim']:.3f}", flush=True)


if __name__ == "__main__":
    app.run(main)
