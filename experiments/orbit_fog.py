"""Fog in front of the cameras of a 360 run: the opacity its rays gather before they have
gone a distance D, on make render's orbit, the training photos and the held-out ones.

A person watching the orbit sees a floater wherever a ray turns opaque long before it
reaches the scene. Rendering each camera with rays cut at D (Run.set_bounds: from the
run's near to D, the proposal rounds and the field as trained) gives that opacity per
pixel, [0, 1]. The orbit's cameras look at the centre from about the training cameras'
distance, so a D well short of that distance holds no surface a photo showed, and the
training cameras are the control: what they gather before D is what the photos taught.

    python -m experiments.orbit_fog --runs=runs/fruit-15m-v3 --out=experiments/results/X

Writes orbit_fog.json and orbit_fog.md: per run and D, the mean opacity and the share
of pixels past 0.5 on each camera set, and the cameras' distances from the centre; with
--sheet, each run's orbit frames rendered whole, side by side (orbit-<run>.png), for a
person to look at.
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402
from experiments.bench.configs import config_of_run  # noqa: E402

flags.DEFINE_list("runs", [], "Trained 360 run folders (config.json and checkpoints).")
flags.DEFINE_string("out", "", "Folder for orbit_fog.json and orbit_fog.md.")
flags.DEFINE_list("depths", ["0.3", "0.45", "0.6"], "Where the rays are cut (t along the "
                  "camera's axis, the normalised scene's units).")
flags.DEFINE_integer("frames", 8, "Orbit frames, evenly spaced around it.")
flags.DEFINE_integer("views", 8, "Training photos, evenly spaced in the split.")
flags.DEFINE_integer("factor", 4, "Render at 1/factor of the photos' size.")
flags.DEFINE_bool("sheet", False, "Also write each run's orbit frames, rendered whole (near "
                  "to far), side by side: orbit-<run>.png.")
FLAGS = flags.FLAGS


def evenly(n_total: int, n: int) -> np.ndarray:
    """n indices spread evenly over range(n_total) (all of them where n >= n_total)."""
    if n >= n_total:
        return np.arange(n_total)
    return np.round(np.linspace(0, n_total - 1, n)).astype(int)


def camera_sets(scene) -> dict:
    """{name: [M, 4, 4] poses}: the orbit, training photos and held-out photos."""
    if scene.render_poses is None:
        raise SystemExit(f"error: {scene.name} has no orbit (render_poses): this measure is "
                         "for 360 captures")
    train = scene.splits["train"]
    return {"orbit": scene.render_poses[evenly(len(scene.render_poses), FLAGS.frames)],
            "train": scene.poses[train[evenly(len(train), FLAGS.views)]],
            "held-out": scene.poses[scene.splits["test"]]}


def opacity_stats(run, poses: np.ndarray, camera) -> dict:
    acc = np.stack([np.asarray(run.render_image(p, camera)["acc"], np.float64)
                    for p in poses])
    return {"mean_opacity": float(acc.mean()), "opaque_share": float((acc > 0.5).mean())}


def measure(run_dir: str) -> dict:
    from cheaper_nerf_tf.rendering.images import to_uint8
    from cheaper_nerf_tf.training.run import load_run

    run = load_run(config_of_run(run_dir), log=lambda s: None)
    if not run.restore():
        raise SystemExit(f"error: {run_dir} has no checkpoint to measure: train it first")
    scene, near = run.scene, run.near
    camera = scene.downscaled(FLAGS.factor)
    sets = camera_sets(scene)
    dist = {k: float(np.linalg.norm(v[:, :3, 3], axis=-1).mean()) for k, v in sets.items()}
    rows = []
    for d in (float(x) for x in FLAGS.depths):
        if d <= near:
            raise SystemExit(f"error: --depths={d:g} is not past the run's near ({near:g})")
        run.set_bounds(near, d)
        row = {"depth": d, **{k: opacity_stats(run, v, camera) for k, v in sets.items()}}
        print(run_dir, row, flush=True)
        rows.append(row)
    if FLAGS.sheet:
        run.set_bounds(near, scene.far)
        frames = [run.render_image(p, camera)["rgb"] for p in sets["orbit"]]
        name = os.path.basename(run_dir.rstrip("/"))
        imageio.imwrite(os.path.join(FLAGS.out, f"orbit-{name}.png"),
                        to_uint8(np.concatenate(frames, axis=1)))
    return {"run": run_dir, "step": run.step_value, "near": near,
            "camera_distance": dist, "rows": rows}


def _device(run_dir: str) -> str:
    """The machine a run recorded (config.json's device): where these renders ran."""
    with open(os.path.join(run_dir, "config.json")) as f:
        return json.load(f).get("device", "unknown")


def markdown(report: dict) -> str:
    sets = ("orbit", "train", "held-out")
    lines = ["# Fog in front of the cameras: opacity gathered before the rays reach D", "",
             "Command:", "", "    " + report["command"], "",
             f"Machine (the first run's): {report['machine']}. Rendered at 1/{report['factor']} size; "
             "opacity is each pixel's, over rays from the run's near to D (t along the "
             "camera's axis); opaque: past 0.5.", "",
             "| run | step | D | " + " | ".join(f"{s} opacity | {s} opaque" for s in sets)
             + " |", "|---|---|---|" + "---|---|" * len(sets)]
    for r in report["runs"]:
        name = os.path.basename(r["run"].rstrip("/"))
        for row in r["rows"]:
            cells = " | ".join(f"{row[s]['mean_opacity']:.3f} | {row[s]['opaque_share']:.3f}"
                               for s in sets)
            lines.append(f"| {name} | {r['step']} | {row['depth']:g} | {cells} |")
    lines += ["", "Cameras' mean distance from the centre: " + "; ".join(
        os.path.basename(r["run"].rstrip("/")) + ": " + ", ".join(
            f"{k} {v:.2f}" for k, v in r["camera_distance"].items()) for r in report["runs"])
              + "."]
    return "\n".join(lines) + "\n"


def main(argv) -> None:
    if not FLAGS.runs or not FLAGS.out:
        raise SystemExit("give --runs=<run>[,...] and --out=<results folder>")
    os.makedirs(FLAGS.out, exist_ok=True)
    report = {"command": commands.command("experiments.orbit_fog", sys.argv[1:]),
              "machine": _device(FLAGS.runs[0]), "factor": FLAGS.factor,
              "runs": [measure(r) for r in FLAGS.runs]}
    with open(os.path.join(FLAGS.out, "orbit_fog.json"), "w") as f:
        json.dump(report, f, indent=1)
    with open(os.path.join(FLAGS.out, "orbit_fog.md"), "w") as f:
        f.write(markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    app.run(main)
