"""make benchmark: Cheaper-NeRF against vanilla NeRF, error against run time.

Four runs train from scratch on one scene with one seed, data and step budget:
  vanilla             NeRF, S samples per ray
  cheaper             Cheaper-NeRF: S samples pooled by k (S/k MLP points), density mask
  vanilla_equal_cost  NeRF with S/k samples: the same MLP points per step as cheaper
  cheaper_occ         Cheaper-NeRF plus an occupancy grid and rays clipped to the scene
                      box: the MLP runs only on pooled points in occupied cells
They train in rounds of --eval_every steps, in turn (the order rotates each round), so
that a machine's changing load falls on all of them alike; after each round each is
scored on a fixed subset of the test split (evaluation time is not training time).
Peak memory is measured per method in a separate short process (the process-wide peak
of one process cannot be split between methods on a CPU).

A second study measures the renderer alone on the embedded analytic scene: the error of
the quadrature against the exact colour and depth, against its run time.
"""

from __future__ import annotations

import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from typing import Dict, List

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_LEGO = os.path.join(ROOT, "..", "shared", "data", "nerf_synthetic", "lego_100")
METHODS = ("vanilla", "cheaper", "vanilla_equal_cost", "cheaper_occ")
# the --method each benchmark run trains with
TRAIN_METHOD = {"vanilla": "vanilla", "vanilla_equal_cost": "vanilla", "cheaper": "cheaper",
                "cheaper_occ": "cheaper_occ"}

flags.DEFINE_string("scene", "", "Scene (a flagfile in experiments/configs); default lego on "
                    "../shared/data/nerf_synthetic/lego_100 when present, else embedded.")
flags.DEFINE_string("data_dir", "", "Scene folder (default: the scene's usual place).")
flags.DEFINE_integer("steps", 1000, "Training steps per method.")
flags.DEFINE_integer("eval_every", 250, "Steps between evaluations.")
flags.DEFINE_integer("eval_images", 4, "Test images scored, evenly spaced over the split.")
flags.DEFINE_list("methods", list(METHODS), "Runs to compare.")
flags.DEFINE_string("out_dir", "", "Output folder; default experiments/results/<scene>.")
flags.DEFINE_bool("quick", False, "A toy size of the same pipeline (under 2 minutes).")
flags.DEFINE_bool("render_study", True, "Also run the renderer-only work-precision study.")
flags.DEFINE_integer("seed", 0, "Seed shared by all runs.")
flags.DEFINE_string("precision", "float32", "MLP precision for all runs.")
flags.DEFINE_list("extra", [], "Extra --flag=value overrides for every run.")
flags.DEFINE_integer("memory_probe_steps", 20, "Steps of the per-method memory probe (0: off).")
flags.DEFINE_string("probe", "", "Internal: run the memory probe of this method and exit.")
flags.DEFINE_bool("update_memory", False, "Re-measure only the peak memory of the runs in an "
                  "existing benchmark.json (same flags as the run) and rewrite its tables.")
FLAGS = flags.FLAGS


def log(msg: str) -> None:
    print(msg, flush=True)


# --- configuration ------------------------------------------------------------------------

def default_scene() -> tuple:
    if FLAGS.scene:
        return FLAGS.scene, FLAGS.data_dir
    if os.path.isdir(SHARED_LEGO) and not FLAGS.quick:
        return "lego", FLAGS.data_dir or SHARED_LEGO
    return "embedded", FLAGS.data_dir


def run_overrides(scene: str, data_dir: str, run_root: str, method: str) -> List[str]:
    """The flags of one run, applied after the scene's flagfile."""
    base = ["--method=" + TRAIN_METHOD[method],
            f"--max_steps={FLAGS.steps}", f"--run_dir={os.path.join(run_root, method)}",
            f"--seed={FLAGS.seed}", "--image_every=0", "--ckpt_every=0",
            f"--log_every={max(FLAGS.eval_every, 1)}", f"--precision={FLAGS.precision}"]
    if data_dir:
        base.append(f"--data_dir={data_dir}")
    if scene == "embedded":
        # the paper's scale on the embedded scene: 100x100 images, NeRF's full-width MLP
        base += ["--procedural_size=100", "--netwidth=256", "--lrate=5e-4"]
    if FLAGS.quick:
        base += ["--procedural_size=32", "--netdepth=2", "--netwidth=32", "--n_samples=16",
                 "--batch_size=128", "--multires=4", "--multires_views=2", "--chunk=1024",
                 "--occ_resolution=16", "--occ_warmup=5", "--occ_update_every=5"]
    base += [f"--{x.lstrip('-')}" for x in FLAGS.extra]
    return base


def make_config(scene: str, data_dir: str, run_root: str, method: str):
    from cheaper_nerf_tf.flags import config_from_flagfile

    flagfile = os.path.join(ROOT, "experiments", "configs", f"{scene}.flags")
    cfg = config_from_flagfile(flagfile, run_overrides(scene, data_dir, run_root, method))
    if method == "vanilla_equal_cost":
        k = cfg.replace(render={"method": "cheaper"}).render.stage_pool_factor("coarse")
        cfg = cfg.replace(render={"n_samples": cfg.render.n_samples // k,
                                  "n_importance": cfg.render.n_importance // k})
    return cfg


# --- the training comparison ----------------------------------------------------------------

def peak_memory_mb() -> float:
    import tensorflow as tf

    if tf.config.list_physical_devices("GPU"):
        return tf.config.experimental.get_memory_info("GPU:0")["peak"] / 2 ** 20
    # VmHWM is this process's own high-water mark. getrusage's ru_maxrss is not: Linux
    # carries it across fork and exec, so a probe started by a large parent would report
    # the parent's size.
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def probe_memory(method: str) -> None:
    """In a fresh process: a few train steps and one image render; print the peak."""
    from cheaper_nerf_tf.train_lib import Trainer

    scene, data_dir = default_scene()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = make_config(scene, data_dir, tmp, method)
        cfg = cfg.replace(train={"max_steps": FLAGS.memory_probe_steps})
        trainer = Trainer(cfg, log=lambda s: None)
        trainer.train()
        trainer.render_pose(trainer.scene.poses[trainer.scene.splits["test"][0]])
        print(json.dumps({"peak_memory_mb": peak_memory_mb()}))


def measure_memory(method: str) -> float:
    if FLAGS.memory_probe_steps <= 0:
        return float("nan")
    cmd = [sys.executable, "-m", "experiments.benchmark", f"--probe={method}"] + [
        a for a in sys.argv[1:] if not a.startswith("--probe")]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode:
        log(f"memory probe of {method} failed: {proc.stderr.strip().splitlines()[-1:]}")
        return float("nan")
    return float(json.loads(proc.stdout.strip().splitlines()[-1])["peak_memory_mb"])


def milestones(steps: int, every: int) -> List[int]:
    out = list(range(every, steps + 1, every)) if every > 0 else []
    if not out or out[-1] != steps:
        out.append(steps)
    return out


def compare(scene: str, data_dir: str, run_root: str, methods: List[str]) -> Dict:
    from cheaper_nerf_tf.train_lib import Trainer

    trainers = {m: Trainer(make_config(scene, data_dir, run_root, m), log=log) for m in methods}
    first = trainers[methods[0]].scene
    n_test = len(first.splits["test"])
    eval_pos = sorted({int(p) for p in np.linspace(0, n_test - 1, FLAGS.eval_images).round()})
    log(f"scoring test images {eval_pos} (positions in the test split of {n_test})")
    runs = {m: {"method": m, "curve": [], "train_seconds": 0.0} for m in methods}
    last_images = {}
    for r, stop in enumerate(milestones(FLAGS.steps, FLAGS.eval_every)):
        order = methods[r % len(methods):] + methods[:r % len(methods)]
        for m in order:
            stats = trainers[m].train(until=stop)
            run = runs[m]
            run["train_seconds"] += stats["train_seconds"]
            for k in ("mlp_points", "kept_fraction"):
                if k in stats:
                    run.setdefault("_" + k, []).append(stats[k])
            res = trainers[m].evaluate("test", indices=eval_pos, write=False, nets=("vgg",))
            last_images[m] = res["images"][0]
            run["curve"].append({"step": stop, "seconds": run["train_seconds"],
                                 "psnr": res["psnr"], "ssim": res["ssim"],
                                 "lpips_vgg": res["lpips_vgg"],
                                 "mlp_points": stats.get("mlp_points", float("nan"))})
            log(f"[{m}] step {stop}: {run['train_seconds']:.1f} s training, test PSNR "
                f"{res['psnr']:.2f}, SSIM {res['ssim']:.4f}, LPIPS {res['lpips_vgg']:.4f}")
    out = []
    for m in methods:
        t, run = trainers[m], runs[m]
        warm = t.step_times[min(10, len(t.step_times) - 1):]
        run.update(steps=t.step_value, seconds_per_step=float(np.median(warm)),
                   mlp_points_per_step=float(np.mean(run.pop("_mlp_points", [0]))),
                   kept_fraction=float(np.mean(run.pop("_kept_fraction", [1]))),
                   final={k: run["curve"][-1][k] for k in ("psnr", "ssim", "lpips_vgg")},
                   n_samples=t.cfg.render.n_samples,
                   pool_factor=t.cfg.render.stage_pool_factor("coarse"),
                   all_masked_steps=t.all_masked_steps, bad_steps=t.bad_steps,
                   grid_points_per_step=t.grid_points / max(t.step_value, 1),
                   occupied_fraction=(None if t.grid is None
                                      else float(t.grid.occupied_fraction())))
        out.append(run)
    target = first.images[first.splits["test"][eval_pos[0]]]
    return {"runs": out, "eval_indices": [int(p) for p in eval_pos],
            "images": last_images, "target": target,
            "config": {m: trainers[m].cfg.to_dict() for m in methods}}


def ratios(runs: List[Dict], method: str = "cheaper") -> Dict:
    """method against vanilla: time ratios, PSNR difference, time to vanilla's PSNR."""
    by = {r["method"]: r for r in runs}
    if "vanilla" not in by or method not in by:
        return {}
    v, c = by["vanilla"], by[method]
    goal = v["final"]["psnr"]
    reach = next((p["seconds"] for p in c["curve"] if p["psnr"] >= goal), None)
    return {"seconds_per_step": c["seconds_per_step"] / v["seconds_per_step"],
            "train_seconds": c["train_seconds"] / v["train_seconds"],
            "psnr_delta_db": c["final"]["psnr"] - v["final"]["psnr"],
            "seconds_to_vanilla_final_psnr": None if reach is None else reach / v["train_seconds"]}


# --- the renderer-only study ------------------------------------------------------------------

def render_study(quick: bool) -> Dict:
    """Quadrature error against exact colour and depth on the analytic scene, vs time."""
    import tensorflow as tf

    from cheaper_nerf_tf import pipeline, rays
    from cheaper_nerf_tf.config import RenderConfig
    from cheaper_nerf_tf.datasets import procedural

    scene = procedural.AnalyticScene()
    size = 16 if quick else 64
    focal = 0.5 * size / np.tan(0.5 * procedural.CAMERA_ANGLE_X)
    c2w = procedural.camera_poses(1, seed=3, random=False)[0]
    o, d = rays.image_rays(size, size, focal, c2w)
    o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
    batch = {"origins": o, "directions": d, "viewdirs": tf.math.l2_normalize(d, -1)}
    exact = scene.render_exact(o, d, procedural.NEAR, procedural.FAR)
    ex_rgb, ex_depth = exact["rgb"].numpy(), exact["depth"].numpy()
    results = []
    for n in ((16, 32) if quick else (16, 32, 64, 128, 256)):
        for k in ((1, 4) if quick else (1, 2, 4, 8)):
            if n % k:
                continue
            cfg = RenderConfig(method="cheaper" if k > 1 else "vanilla", n_samples=n,
                               pool_factor=k, perturb=False)
            field = pipeline.PooledField(scene.field, k)
            fn = tf.function(lambda b, cfg=cfg, field=field: pipeline.render_rays(
                field, None, b, procedural.NEAR, procedural.FAR, tf.zeros(3), cfg)["coarse"])
            out = fn(batch)  # trace
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                out = fn(batch)
                out["rgb"].numpy()
                times.append(time.perf_counter() - t0)
            err_rgb = np.abs(out["rgb"].numpy() - ex_rgb)
            err_depth = np.abs(out["depth"].numpy() - ex_depth)
            results.append({"n_samples": n, "pool_factor": k, "field_points_per_ray": n // k,
                            "seconds": float(np.median(times)),
                            "rgb_mean_abs_error": float(err_rgb.mean()),
                            "rgb_max_abs_error": float(err_rgb.max()),
                            "depth_mean_abs_error": float(err_depth.mean()),
                            "depth_max_abs_error": float(err_depth.max())})
            log(f"render study N={n} k={k}: rgb error mean {err_rgb.mean():.4f} max "
                f"{err_rgb.max():.3f}, depth mean {err_depth.mean():.4f}, "
                f"{np.median(times) * 1e3:.1f} ms")
    return {"rays": int(o.shape[0]), "image_size": size, "results": results}


# --- outputs -----------------------------------------------------------------------------------

def write_plots(out_dir: str, report: Dict, cmp: Dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(20, 4.2))
    for run in report["runs"]:
        secs = [max(p["seconds"], 1e-3) for p in run["curve"]]
        for ax, key, fn in ((axes[0], "psnr", lambda x: x), (axes[1], "ssim", lambda x: 1 - x),
                            (axes[2], "lpips_vgg", lambda x: x)):
            ax.plot(secs, [fn(p[key]) for p in run["curve"]], "o-", label=run["method"])
        axes[3].plot([p["step"] for p in run["curve"]],
                     [p.get("mlp_points", float("nan")) for p in run["curve"]], "o-",
                     label=run["method"])
    axes[3].set_xlabel("training step")
    axes[3].set_ylabel("MLP points per step (log)")
    axes[3].set_yscale("log")
    axes[3].grid(True, which="both", alpha=0.3)
    for ax, label in zip(axes[:3], ("test PSNR (dB), higher is better", "1 - SSIM",
                                    "LPIPS (VGG)")):
        ax.set_xscale("log")
        ax.set_xlabel("training seconds (log)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].set_yscale("log")
    axes[0].legend()
    fig.suptitle(f"{report['scene']}: error against training time ({report['device']})")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "error_vs_time.png"), dpi=110)
    plt.close(fig)

    names = [r["method"] for r in report["runs"]]
    target = cmp["target"]
    fig, axes = plt.subplots(2, len(names) + 1, figsize=(3 * (len(names) + 1), 6))
    axes[0, 0].imshow(np.clip(target, 0, 1))
    axes[0, 0].set_title("ground truth")
    axes[1, 0].axis("off")
    for i, m in enumerate(names, 1):
        img = cmp["images"][m]
        axes[0, i].imshow(np.clip(img, 0, 1))
        axes[0, i].set_title(m)
        axes[1, i].imshow(np.abs(img - target).mean(-1), cmap="magma", vmin=0, vmax=0.5)
        err = float(np.mean((np.clip(img, 0, 1) - target) ** 2))
        axes[1, i].set_title(f"|error|, this view {-10 * np.log10(err):.2f} dB")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "samples.png"), dpi=110)
    plt.close(fig)

    study = report.get("render_study")
    if study:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        for k in sorted({r["pool_factor"] for r in study["results"]}):
            rows = [r for r in study["results"] if r["pool_factor"] == k]
            secs = [r["seconds"] for r in rows]
            axes[0].plot(secs, [r["rgb_mean_abs_error"] for r in rows], "o-", label=f"k={k}")
            axes[1].plot(secs, [r["depth_mean_abs_error"] for r in rows], "o-", label=f"k={k}")
            for r in rows:
                axes[0].annotate(str(r["n_samples"]), (r["seconds"], r["rgb_mean_abs_error"]),
                                 fontsize=7)
        for ax, label in zip(axes, ("colour: mean |error|", "depth: mean |error|")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("render seconds (log); labels: samples per ray N")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(title="pool factor")
        fig.suptitle(f"renderer alone on the analytic scene ({study['rays']} rays)")
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "render_error_vs_time.png"), dpi=110)
        plt.close(fig)


def write_markdown(out_dir: str, report: Dict) -> None:
    lines = [f"# Benchmark: {report['scene']}", "",
             f"Device: {report['device']}; TensorFlow {report['tensorflow']}; "
             f"{report['config']['steps']} steps; test images {report['config']['eval_indices']}.",
             "", "Command:", "", f"    {report['command']}", ""]
    if report.get("memory_command"):
        lines += ["Peak memory re-measured (per method, in a fresh process) with:", "",
                  f"    {report['memory_command']}", ""]
    lines += ["| method | samples/ray | MLP points/step | grid refresh points/step | s/step | "
              "training s | PSNR | SSIM | LPIPS (VGG) | kept by mask | peak MB |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["runs"]:
        f = r["final"]
        grid = r.get("grid_points_per_step", 0.0)
        lines.append(f"| {r['method']} | {r['n_samples']} (k={r['pool_factor']}) | "
                     f"{r['mlp_points_per_step']:.0f} | {grid:.0f} | "
                     f"{r['seconds_per_step']:.3f} | "
                     f"{r['train_seconds']:.0f} | {f['psnr']:.2f} | {f['ssim']:.4f} | "
                     f"{f['lpips_vgg']:.4f} | {r['kept_fraction']:.3f} | "
                     f"{r['peak_memory_mb']:.0f} |")
    if any(r.get("occupied_fraction") is not None for r in report["runs"]):
        lines += ["", "MLP points per step (mean over the steps since the previous "
                  "evaluation) by step; occupied fraction of the grid at the end:", "",
                  "| method | " + " | ".join(str(p["step"]) for p in report["runs"][0]["curve"])
                  + " | occupied |", "|---|" + "---|" * (len(report["runs"][0]["curve"]) + 1)]
        for r in report["runs"]:
            occ = r.get("occupied_fraction")
            lines.append(f"| {r['method']} | " + " | ".join(
                f"{p.get('mlp_points', float('nan')):.0f}" for p in r["curve"])
                + f" | {'-' if occ is None else f'{occ:.3f}'} |")
    steps = [p["step"] for p in report["runs"][0]["curve"]]
    lines += ["", "Test PSNR (dB) by step:", "",
              "| method | " + " | ".join(str(s) for s in steps) + " |",
              "|---|" + "---|" * len(steps)]
    for r in report["runs"]:
        lines.append(f"| {r['method']} | " + " | ".join(f"{p['psnr']:.2f}" for p in r["curve"])
                     + " |")
    by_method = report.get("ratios_by_method") or (
        {"cheaper": report["ratios"]} if report["ratios"] else {})
    for method, q in by_method.items():
        reach = q["seconds_to_vanilla_final_psnr"]
        lines += ["", f"{method} against vanilla NeRF:", "",
                  f"- seconds per step: {q['seconds_per_step']:.3f}x",
                  f"- training seconds: {q['train_seconds']:.3f}x",
                  f"- PSNR difference: {q['psnr_delta_db']:+.2f} dB",
                  "- training seconds to reach vanilla's final PSNR: "
                  + ("never, within the budget" if reach is None else f"{reach:.3f}x")]
    study = report.get("render_study")
    if study:
        lines += ["", f"Renderer alone on the analytic scene ({study['rays']} rays, exact "
                  "reference): colour and depth error against render time", "",
                  "| N | k | field points/ray | ms | colour mean / max abs error | "
                  "depth mean / max abs error |", "|---|---|---|---|---|---|"]
        for r in study["results"]:
            lines.append(f"| {r['n_samples']} | {r['pool_factor']} | "
                         f"{r['field_points_per_ray']} | {r['seconds'] * 1e3:.1f} | "
                         f"{r['rgb_mean_abs_error']:.4f} / {r['rgb_max_abs_error']:.3f} | "
                         f"{r['depth_mean_abs_error']:.4f} / {r['depth_max_abs_error']:.3f} |")
    lines += ["", "![error against time](error_vs_time.png)", "", "![samples](samples.png)"]
    if study:
        lines += ["", "![renderer study](render_error_vs_time.png)"]
    with open(os.path.join(out_dir, "benchmark.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def update_memory(out_dir: str) -> None:
    """Re-run the per-method memory probes for an existing report; rewrite JSON and tables."""
    path = os.path.join(out_dir, "benchmark.json")
    with open(path) as f:
        report = json.load(f)
    for run in report["runs"]:
        run["peak_memory_mb"] = measure_memory(run["method"])
        log(f"{run['method']}: peak {run['peak_memory_mb']:.0f} MB")
    report["memory_command"] = "python -m experiments.benchmark " + " ".join(
        shlex.quote(a) for a in sys.argv[1:])
    with open(path, "w") as f:
        json.dump(report, f, indent=2)
    write_markdown(out_dir, report)


def main(argv):
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    if FLAGS.probe:
        probe_memory(FLAGS.probe)
        return
    import tensorflow as tf

    from cheaper_nerf_tf import devices
    from cheaper_nerf_tf.errors import UserError

    unknown = set(FLAGS.methods) - set(METHODS)
    if unknown:
        print(f"error: unknown --methods {sorted(unknown)}: use {', '.join(METHODS)}",
              file=sys.stderr)
        sys.exit(2)
    scene, data_dir = default_scene()
    suffix = "" if FLAGS.precision == "float32" else f"-{FLAGS.precision}"
    out_dir = FLAGS.out_dir or os.path.join(
        ROOT, "runs" if FLAGS.quick else "experiments", "benchmark-quick" if FLAGS.quick
        else os.path.join("results", scene + suffix))
    os.makedirs(out_dir, exist_ok=True)
    if FLAGS.update_memory:
        update_memory(out_dir)
        return
    if FLAGS.quick:
        FLAGS.steps, FLAGS.eval_every, FLAGS.eval_images = (
            min(FLAGS.steps, 20), min(FLAGS.eval_every, 10), 1)
    command = "python -m experiments.benchmark " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as run_root:
            cmp = compare(scene, data_dir, run_root, list(FLAGS.methods))
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    for run in cmp["runs"]:
        run["peak_memory_mb"] = measure_memory(run["method"])
    first_cfg = next(iter(cmp["config"].values()))
    report = {"scene": scene, "device": devices.describe(), "tensorflow": tf.__version__,
              "command": command.strip(),
              "config": {"steps": FLAGS.steps, "eval_every": FLAGS.eval_every,
                         "eval_indices": cmp["eval_indices"], "seed": FLAGS.seed,
                         "data_dir": data_dir or "(default)", "precision": FLAGS.precision,
                         "batch_size": first_cfg["train"]["batch_size"],
                         "netdepth": first_cfg["model"]["netdepth"],
                         "netwidth": first_cfg["model"]["netwidth"],
                         "image_size": None, "runs": cmp["config"]},
              "runs": cmp["runs"], "ratios": ratios(cmp["runs"]),
              "ratios_by_method": {m: q for m in FLAGS.methods if m != "vanilla"
                                   for q in [ratios(cmp["runs"], m)] if q}}
    report["config"]["image_size"] = list(cmp["target"].shape[:2])
    if FLAGS.render_study:
        report["render_study"] = render_study(FLAGS.quick)
    report["wall_seconds"] = time.perf_counter() - t0
    with open(os.path.join(out_dir, "benchmark.json"), "w") as f:
        json.dump(report, f, indent=2)
    write_markdown(out_dir, report)
    write_plots(out_dir, report, cmp)
    log(f"wrote {out_dir}/benchmark.json, benchmark.md and plots in "
        f"{report['wall_seconds'] / 60:.1f} min; ratios {report['ratios']}")


if __name__ == "__main__":
    app.run(main)
