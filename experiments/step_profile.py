"""Where a training step's time goes, op by op, under TensorFlow's profiler.

    python -m experiments.step_profile [--data_dir=.../lego_100] [--warm=350] [--steps=50]
        [--scene_flags=experiments/configs/lego.flags] [--method=cheaper_hash]
        [--set=points_per_ray=32 ...] [--out=experiments/results/step-profile]

A run of --method on the scene of --scene_flags and its file for the method where it has
one, as make train reads them (default: cheaper_hash on lego_100 with the benchmark's
settings, float32), trains --warm steps, past its grid's warm-up; then
--steps more run under the profiler. Each
op's self time (its events on the executor's threads, less the events nested in them)
is summed over those steps and divided by their count. ExecutorDoneCallback is the
time from a step's last op until the loop has called the next step: on one core, the
Python of the loop (the batch, the hooks) runs inside it. Writes step_profile.json and
step_profile.md into --out: the loop's mean step, the ops by self time and their sum.
"""

from __future__ import annotations

import os
import sys
import tempfile

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402
from experiments.bench.configs import method_flagfile  # noqa: E402
from experiments.bench.tfprofile import self_times  # noqa: E402

flags.DEFINE_string("data_dir", os.path.join(os.path.dirname(__file__), "..", "..", "shared",
                                             "data", "nerf_synthetic", "lego_100"),
                    "A Blender-layout scene.")
flags.DEFINE_string("scene_flags", "experiments/configs/lego.flags", "The scene's flagfile.")
flags.DEFINE_string("method", "cheaper_hash", "The method profiled.")
flags.DEFINE_multi_string("set", [], "More settings, name=value (as --name=value).")
flags.DEFINE_string("precision", "float32", "--precision of the run.")
flags.DEFINE_bool("profile", True, "Profile the steps; --noprofile only times them (for two "
                  "versions side by side, one core each).")
flags.DEFINE_integer("warm", 350, "Steps trained before the profiled ones.")
flags.DEFINE_integer("steps", 50, "Steps profiled.")
flags.DEFINE_integer("top", 30, "Ops listed in the table (the JSON keeps all).")
flags.DEFINE_string("out", "", "Output folder (default: print only).")
FLAGS = flags.FLAGS


def profile(root: str) -> dict:
    import tensorflow as tf

    from cheaper_nerf_tf.cli.flags import config_from_flagfile
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg = config_from_flagfile(FLAGS.scene_flags, [
        *method_flagfile(FLAGS.scene_flags, FLAGS.method),
        f"--method={FLAGS.method}", f"--data_dir={FLAGS.data_dir}",
        f"--run_dir={os.path.join(root, 'run')}", "--image_every=0", "--ckpt_every=0",
        f"--precision={FLAGS.precision}", f"--max_steps={FLAGS.warm + FLAGS.steps}",
        *[f"--{s}" for s in FLAGS.set]])
    trainer = Trainer(cfg, log=lambda s: None)
    trainer.train(until=FLAGS.warm)
    n0 = len(trainer.step_times)
    logdir = os.path.join(root, "profile")
    if FLAGS.profile:
        tf.profiler.experimental.start(logdir)
    trainer.train()
    steps = len(trainer.step_times) - n0
    ops = {}
    if FLAGS.profile:
        tf.profiler.experimental.stop()
        ops = {k: v / steps for k, v in self_times(logdir).items()}
    return {"steps": steps, "step_seconds": float(np.mean(trainer.step_times[n0:])),
            "step_seconds_median": float(np.median(trainer.step_times[n0:])),
            "ops_total_seconds": sum(ops.values()),
            "ops": dict(sorted(ops.items(), key=lambda kv: -kv[1]))}


def main(argv):
    from cheaper_nerf_tf.training import devices

    with tempfile.TemporaryDirectory(prefix="step-profile-") as root:
        result = profile(root)
    # an older package (PYTHONPATH at a worktree, run side by side) may lack cpu_kind
    model = devices.cpu_kind() if hasattr(devices, "cpu_kind") else devices.cpu_info()
    cmd = commands.command("experiments.step_profile", sys.argv[1:])
    title = f"# A {FLAGS.method} step's ops by self time ({os.path.basename(FLAGS.scene_flags)})"
    lines = [title, "", "Command:", "", f"    {cmd}", "",
             f"CPU: {model}; {result['steps']} steps profiled after "
             f"{FLAGS.warm}; the loop's mean step {1e3 * result['step_seconds']:.2f} ms "
             f"({'under the profiler' if FLAGS.profile else 'not profiled'}); the ops' self "
             f"times sum to {1e3 * result['ops_total_seconds']:.2f} ms a step.", "",
             "| op | ms a step |", "|---|---|"]
    for name, s in list(result["ops"].items())[:FLAGS.top]:
        lines.append(f"| {name} | {1e3 * s:.3f} |")
    print("\n".join(lines))
    if FLAGS.out:
        os.makedirs(FLAGS.out, exist_ok=True)
        commands.write_json(os.path.join(FLAGS.out, "step_profile.json"),
                            {"command": cmd, "cpu": model, **result})
        with open(os.path.join(FLAGS.out, "step_profile.md"), "w") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    app.run(main)
