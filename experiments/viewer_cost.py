"""What the viewer costs: frame latency per method, and training throughput beside it.

    python -m experiments.viewer_cost --runs=<run dir>,... [--out=experiments/results/viewer]

1. Latency: each run's newest checkpoint rendered by the viewer's own path
   (Viewer.render_frame) at 100x100 and 400x400 from the first test camera's pose,
   median of --repeats frames after one warm-up frame.
2. Throughput (--train_run, a run to continue): seconds per training step in windows of
   --window steps (mean), in turn with no viewer, a viewer without clients, and a viewer
   with headless Chromium dragging the camera without pause (the worst case: every frame
   is new), then no viewer again (the drift of the machine). Needs Debian's chromium.
   Pin the process with taskset and give the browser other cores with --browser_cpus.
Writes viewer.json and viewer.md into --out.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
from absl import app, flags

from experiments.bench import commands
from experiments.bench.configs import config_of_run

flags.DEFINE_list("runs", [], "Run folders (each with config.json and checkpoints).")
flags.DEFINE_string("train_run", "", "A run folder to continue training in the throughput "
                    "windows (it is trained further: use a copy).")
flags.DEFINE_integer("window", 200, "Training steps per throughput window.")
flags.DEFINE_integer("repeats", 5, "Frames per latency figure.")
flags.DEFINE_string("out", "experiments/results/viewer", "Output folder.")
flags.DEFINE_integer("port", 8099, "The throughput windows' viewer port.")
flags.DEFINE_string("browser_cpus", "", "Run Chromium on these CPUs (taskset's list, "
                    "e.g. 0) instead of the training's own: the viewer's cost without the "
                    "browser's software WebGL competing with training for a core.")
FLAGS = flags.FLAGS
CHROMIUM = "/usr/bin/chromium"


def latency(run_dir: str, repeats: int):
    from cheaper_nerf_tf.training.run import load_run
    from cheaper_nerf_tf.viewer import cameras
    from cheaper_nerf_tf.viewer.server import Viewer

    run = load_run(config_of_run(run_dir), log=lambda s: None)
    s = run.scene
    viewer = Viewer(run)
    wxyz, pos = cameras.viewer_from_c2w(s.poses[s.splits["test"][0]])
    key = (tuple(wxyz), tuple(pos), cameras.fov_y(s.height, s.focal), 1.0, "rgb")
    out = {"method": run.cfg.render.method, "run": run_dir, "step": run.step_value}
    for h in (100, 400):
        viewer.render_frame(key, h, "rgb")  # traces and compiles this size's shapes
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            viewer.render_frame(key, h, "rgb")
            times.append(time.perf_counter() - t0)
        out[f"seconds_{h}"] = float(np.median(times))
    return out


def cpu_list(text: str) -> set:
    """taskset's list syntax ("0", "0,2", "1-3") as a set of CPU numbers."""
    cpus = set()
    for part in filter(None, text.split(",")):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def throughput(run_dir: str, window: int):
    from playwright.sync_api import sync_playwright

    from cheaper_nerf_tf.training.trainer import Trainer
    from cheaper_nerf_tf.viewer.server import Viewer

    trainer = Trainer(config_of_run(run_dir).replace(train={"max_steps": 10 ** 7,
                                                        "image_every": 0}),
                      log=lambda s: None)
    trainer.train(until=trainer.restore() + 20)  # traced, compiled, warm

    def timed():
        """Mean seconds per step over one window (a frame slows the steps it overlaps)."""
        t0 = len(trainer.step_times)
        trainer.train(until=trainer.step_value + window)
        return float(np.mean(trainer.step_times[t0:]))

    rows = [("no viewer", timed())]
    viewer = Viewer(trainer, "127.0.0.1", FLAGS.port, max_share=0.15,
                    log=lambda s: None).start()
    rows.append(("viewer, no client", timed()))
    train_cpus = os.sched_getaffinity(0)
    if FLAGS.browser_cpus:  # this thread, so the playwright driver, Chromium and the
        os.sched_setaffinity(0, cpu_list(FLAGS.browser_cpus))  # mouse loop run there
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
        page = browser.new_page(viewport={"width": 600, "height": 400})
        page.goto(f"http://127.0.0.1:{FLAGS.port}")
        while viewer.frames < 2:
            time.sleep(0.2)
        done = threading.Event()
        result = {}

        def train():
            os.sched_setaffinity(0, train_cpus)  # (a new thread inherits its parent's)
            result["s"] = timed()
            done.set()

        frames0, render0 = viewer.frames, viewer.render_seconds
        worker = threading.Thread(target=train)
        worker.start()
        x = 0
        while not done.is_set():  # drag without pause: every frame is a new camera
            page.mouse.move(200 + x % 200, 200)
            page.mouse.down()
            page.mouse.move(260 + x % 200, 210, steps=4)
            page.mouse.up()
            x += 37
            time.sleep(0.05)  # a hand's pace: still a new camera before each render ends
        worker.join()
        where = f"on CPUs {FLAGS.browser_cpus}" if FLAGS.browser_cpus else "same CPUs"
        rows.append((f"viewer, Chromium ({where}) dragging: {viewer.frames - frames0} "
                     f"frames, {viewer.render_seconds - render0:.1f} s rendering",
                     result["s"]))
        browser.close()
    os.sched_setaffinity(0, train_cpus)
    viewer.stop()
    rows.append(("no viewer, again", timed()))
    return [{"condition": c, "seconds_per_step": s} for c, s in rows]


def main(argv):
    import sys

    os.makedirs(FLAGS.out, exist_ok=True)
    report = {"command": commands.command("experiments.viewer_cost", sys.argv[1:]),
              "cpus": sorted(os.sched_getaffinity(0)),
              "latency": [latency(r, FLAGS.repeats) for r in FLAGS.runs]}
    if FLAGS.train_run:
        report["throughput"] = throughput(FLAGS.train_run, FLAGS.window)
    commands.write_json(os.path.join(FLAGS.out, "viewer.json"), report)
    lines = ["# Viewer cost", "", "Command:", "", f"    {report['command']}", ""]
    if report["latency"]:
        lines += ["| method | step | 100x100 frame s | 400x400 frame s |", "|---|---|---|---|"]
    for r in report["latency"]:
        lines.append(f"| {r['method']} | {r['step']} | {r['seconds_100']:.3f} | "
                     f"{r['seconds_400']:.3f} |")
    if "throughput" in report:
        base = report["throughput"][0]["seconds_per_step"]
        lines += ["", f"Training beside the viewer ({FLAGS.window} steps per window, mean "
                  f"s/step; the process on CPUs {report['cpus']}):", "", "| condition | s/step | vs no viewer |", "|---|---|---|"]
        for r in report["throughput"]:
            lines.append(f"| {r['condition']} | {r['seconds_per_step']:.4f} | "
                         f"{r['seconds_per_step'] / base:.2f}x |")
    with open(os.path.join(FLAGS.out, "viewer.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    app.run(main)
