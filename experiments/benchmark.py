"""make benchmark: Cheaper-NeRF against vanilla NeRF, error against run time.

Two modes, one scene, one seed, the same data and the same fixed test views:
  steps (default)   every run trains --steps steps (the paper's 250/500/750/1000 table)
  budget            --budget=15m: every run trains the same training seconds, scored at
                    log-spaced times, stops early once converged, resumes when restarted
The runs:
  vanilla             NeRF, S samples per ray
  cheaper             Cheaper-NeRF: S samples pooled by k (S/k MLP points), density mask
  vanilla_equal_cost  NeRF with S/k samples: the same MLP points per step as cheaper
  cheaper_occ         Cheaper-NeRF plus an occupancy grid and rays clipped to the scene
                      box: the MLP runs only on pooled points in occupied cells
Peak memory is measured per method in a separate short process (the process-wide peak
of one process cannot be split between methods on a CPU). The step mode also runs a
renderer-only study on the embedded analytic scene (experiments/bench/render_study.py).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from cheaper_nerf_tf.cli import sigterm_as_interrupt  # noqa: E402
from cheaper_nerf_tf.cli.flags import define_setting  # noqa: E402
from experiments.bench import (  # noqa: E402
    bookkeeping,
    commands,
    curves,
    parallel,
    report_budget,
    report_steps,
    steps,
)
from experiments.bench import budget as budget_mode  # noqa: E402
from experiments.bench.configs import (  # noqa: E402
    BUDGET_METHODS,
    CONVERGE_METHODS,
    HIERARCHICAL,
    HIERARCHICAL_CONVERGE,
    METHODS,
    ROOT,
    STEP_METHODS,
    Settings,
    default_scene,
    make_config,
    parse_variant,
)

flags.DEFINE_string("scene", "", "Scene (a flagfile in experiments/configs); default lego on "
                    "../shared/data/nerf_synthetic/lego_100 when present, else embedded.")
flags.DEFINE_string("data_dir", "", "Scene folder (default: the scene's usual place).")
flags.DEFINE_integer("steps", 1000, "Training steps per method (steps mode).")
flags.DEFINE_integer("eval_every", 250, "Steps between evaluations (steps mode).")
flags.DEFINE_string("budget", "", "Budget mode: training time per method, e.g. 15m, 900s.")
flags.DEFINE_float("budget_seconds", 0.0, "Budget mode: training seconds per method.")
flags.DEFINE_integer("budget_evals", 10, "Budget mode: log-spaced evaluations per method.")
flags.DEFINE_enum("schedule", "constant", ["constant", "budget"], "Budget mode: the "
                  "learning rate, constant (a larger --budget later extends the runs) or "
                  "budget: make train BUDGET=...'s decay by the elapsed fraction of the "
                  "budget, so that a run's figure is the one make train gives.")
flags.DEFINE_float("converge_db", 0.1, "Budget mode: a run stops once its test PSNR rose less "
                   "than this over the last quarter of its training time (0: never).")
flags.DEFINE_list("psnr_levels", ["18", "20", "22", "24", "26", "28", "30", "32"],
                  "Budget mode: PSNR levels of the time-to-quality table.")
flags.DEFINE_string("run_root", "", "Budget mode: where the runs and their checkpoints live "
                    "(default runs/benchmark/<results folder name>).")
flags.DEFINE_bool("fresh", False, "Budget mode: move the old runs aside and start over.")
flags.DEFINE_integer("eval_images", 4, "Test images scored, evenly spaced over the split.")
flags.DEFINE_integer("eval_stride", 0, "Score every Nth test image instead (all of them where "
                     "that leaves fewer than 25); 0: --eval_images.")
flags.DEFINE_integer("final_stride", 8, "Budget mode: score each run's final state again on "
                     "every Nth test view (all where that leaves fewer than 25): the quoted "
                     "final quality (0: off; the intermediate points use --eval_images).")
flags.DEFINE_list("score_at", [], "Budget mode: training seconds (e.g. 300,900) at which "
                  "each run is also scored on the --final_stride views.")
flags.DEFINE_bool("converge", False, "The convergence study: pool 1 (vanilla_occ) against pool "
                  "4 (cheaper_occ) on the paper's network, trained side by side until both "
                  "converge or --budget (default 90m) runs out; every 8th test view; "
                  "evaluations at 60 s x 2^(k/3) once a run's grid prunes, so a larger "
                  "--budget later resumes and extends the same study. Writes experiments/results/<scene>-converge.")
flags.DEFINE_bool("hierarchical", False, "The hierarchical study: NeRF's two passes (64 + 128 "
                  "samples) pooled on neither, both, the coarse or the fine pass, and the "
                  "equal-cost controls (experiments/bench/configs.py HIERARCHICAL), --steps "
                  "each in rounds of --eval_every, resumable in --run_root (default "
                  "runs/benchmark/<scene>-hierarchical); the final states scored on every "
                  "--final_stride-th test view. Writes experiments/results/<scene>-hierarchical. "
                  "With --budget the same runs at equal training time instead (the budget "
                  "benchmark's constant learning rate), in <scene>-hierarchical-budget; "
                  "with --converge the convergence study on both passes (h_vanilla_occ "
                  "against h_cheaper_occ, HIERARCHICAL_CONVERGE), in "
                  "<scene>-hierarchical-converge.")
flags.DEFINE_list("methods", [], "Runs to compare (default: " + ", ".join(STEP_METHODS) +
                  " in steps mode; "
                  + ", ".join(BUDGET_METHODS) + " in budget mode).")
flags.DEFINE_string("out_dir", "", "Output folder; default experiments/results/<scene>"
                    "[-budget].")
flags.DEFINE_bool("quick", False, "A toy size of the same pipeline (under 2 minutes).")
flags.DEFINE_bool("render_study", True, "Also run the renderer-only work-precision study "
                  "(steps mode).")
# every run's seed and MLP precision, declared as train's (config.py); the precision is
# float32 here, not auto, so that the methods compared share one precision on any machine
define_setting("seed")
define_setting("precision", default="float32")
flags.DEFINE_list("extra", [], "Extra --flag=value overrides for every run.")
flags.DEFINE_multi_string("variant", [], "A further run: label:method[:flag=value...], e.g. "
                          "occ_march:cheaper_occ:render_step=-1 (added to the default "
                          "--methods; name it there when giving them).")
flags.DEFINE_bool("parallel", False, "Budget mode: train the runs side by side, each in its own "
                  "process on its own core (experiments/bench/parallel.py).")
flags.DEFINE_string("shard", "", "Internal (--parallel): train this run alone and exit.")
flags.DEFINE_integer("memory_probe_steps", 20, "Steps of the per-method memory probe (0: off).")
flags.DEFINE_string("probe", "", "Internal: run the memory probe of this method and exit.")
flags.DEFINE_bool("update_memory", False, "Re-measure only the peak memory of the runs in an "
                  "existing benchmark.json (same flags as the run) and rewrite its tables.")
FLAGS = flags.FLAGS
CONVERGE_BUDGET = "90m"
# three evaluations per doubling of the training time (25 views each: a pool-1 evaluation
# costs about 100 s on one core of this CPU)
CONVERGE_RATIO = 2 ** (1 / 3)


def log(msg: str) -> None:
    print(msg, flush=True)


def settings() -> Settings:
    scene, data_dir = default_scene(FLAGS.scene, FLAGS.data_dir, FLAGS.quick)
    if FLAGS.budget and FLAGS.budget_seconds:
        raise_user("give the budget once: --budget or --budget_seconds")
    seconds = (budget_mode.parse_budget(FLAGS.budget) if FLAGS.budget
               else FLAGS.budget_seconds)
    if FLAGS.converge and not seconds:
        seconds = budget_mode.parse_budget(CONVERGE_BUDGET)
    if FLAGS.schedule == "budget" and (not seconds or FLAGS.converge):
        raise_user("--schedule=budget decays over a fixed budget: give --budget, without "
                   "--converge (whose budget may grow)")
    if seconds < 0 or not np.isfinite(seconds):
        raise_user(f"--budget_seconds={seconds} must be a positive number of seconds")
    return Settings(scene=scene, data_dir=data_dir, steps=FLAGS.steps,
                    eval_every=FLAGS.eval_every, eval_images=FLAGS.eval_images,
                    quick=FLAGS.quick, seed=FLAGS.seed, precision=FLAGS.precision,
                    extra=tuple(FLAGS.extra), budget_seconds=seconds,
                    variants=hierarchical_runs() + tuple(
                        parse_variant(v) for v in FLAGS.variant),
                    schedule=FLAGS.schedule,
                    eval_ratio=CONVERGE_RATIO if FLAGS.converge else 0.0,
                    eval_stride=FLAGS.eval_stride or (8 if FLAGS.converge else 0),
                    final_stride=0 if FLAGS.converge or FLAGS.quick else FLAGS.final_stride,
                    score_at=tuple(sorted(float(budget_mode.parse_budget(t))
                                          for t in FLAGS.score_at)))


def hierarchical_runs() -> tuple:
    """The --hierarchical study's runs: the passes pooled and their controls, or with
    --converge pool 1 against pool 4 on both passes on the grid."""
    if not FLAGS.hierarchical:
        return ()
    return HIERARCHICAL_CONVERGE if FLAGS.converge else HIERARCHICAL


def raise_user(msg: str) -> None:
    from cheaper_nerf_tf.errors import UserError

    raise UserError(msg)


# --- peak memory, per method in its own process ---------------------------------------------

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
    from cheaper_nerf_tf.training.trainer import Trainer

    s = settings()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = make_config(s, tmp, method)
        cfg = cfg.replace(train={"max_steps": FLAGS.memory_probe_steps})
        trainer = Trainer(cfg, log=lambda s: None)
        trainer.train()
        trainer.render_image(trainer.scene.poses[trainer.scene.splits["test"][0]])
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


def update_memory(out_dir: str) -> None:
    """Re-run the per-method memory probes for an existing report; rewrite JSON and tables."""
    path = os.path.join(out_dir, "benchmark.json")
    with open(path) as f:
        report = json.load(f)
    for run in report["runs"]:
        run["peak_memory_mb"] = measure_memory(run["method"])
        log(f"{run['method']}: peak {run['peak_memory_mb']:.0f} MB")
    report["memory_command"] = commands.command("experiments.benchmark", sys.argv[1:])
    commands.write_json(path, report)
    (report_budget if "budget_seconds" in report else report_steps).write_markdown(
        out_dir, report)



def report_head(s: Settings, cmp, command: str) -> dict:
    import tensorflow as tf

    from cheaper_nerf_tf.training import devices

    first_cfg = next(iter(cmp["config"].values()))
    return {"scene": s.scene, "device": devices.describe(), "tensorflow": tf.__version__,
            "command": command,
            "config": {"steps": s.steps, "eval_every": s.eval_every,
                       "eval_indices": cmp["eval_indices"], "seed": s.seed,
                       "data_dir": s.data_dir or "(default)", "precision": s.precision,
                       "batch_size": first_cfg["train"]["batch_size"],
                       "netdepth": first_cfg["model"]["netdepth"],
                       "netwidth": first_cfg["model"]["netwidth"],
                       "image_size": list(cmp["target"].shape[:2]), "runs": cmp["config"]}}


def by_method_ratios(runs, methods) -> dict:
    base = "h_vanilla" if FLAGS.hierarchical else "vanilla"
    return {m: q for m in methods if m != base for q in [steps.ratios(runs, m, base)] if q}


def run_steps(s: Settings, methods, out_dir: str, command: str) -> dict:
    if FLAGS.run_root or FLAGS.hierarchical:  # resumable: the runs outlive the process
        # the study's runs belong to its scene, not to the folder a report is written to
        run_root = FLAGS.run_root or (
            os.path.join(ROOT, "runs", "benchmark", f"{s.scene}-hierarchical")
            if FLAGS.hierarchical else bookkeeping.run_root_default(ROOT, out_dir))
        if FLAGS.fresh:
            bookkeeping.move_aside(run_root, log)
        os.makedirs(run_root, exist_ok=True)
        cmp = steps.compare(s, run_root, methods, log, resumable=True)
    else:
        with tempfile.TemporaryDirectory() as run_root:
            cmp = steps.compare(s, run_root, methods, log)
    for run in cmp["runs"]:
        run["peak_memory_mb"] = measure_memory(run["method"])
    report = report_head(s, cmp, command)
    report.update(runs=cmp["runs"], ratios=steps.ratios(cmp["runs"]),
                  ratios_by_method=by_method_ratios(cmp["runs"], methods))
    if FLAGS.hierarchical:  # the first two runs: h_vanilla and h_cheaper by default
        report_steps.write_progression(out_dir, cmp, list(methods)[:2])
    if FLAGS.render_study and not FLAGS.hierarchical:
        from experiments.bench.render_study import render_study

        report["render_study"] = render_study(s.quick, log)
    return report, cmp


def run_budget(s: Settings, methods, out_dir: str, command: str) -> dict:
    run_root = FLAGS.run_root or bookkeeping.run_root_default(ROOT, out_dir)
    if FLAGS.fresh:
        bookkeeping.move_aside(run_root, log)
    if FLAGS.parallel and not FLAGS.shard:
        parallel.run_shards(methods, sys.argv[1:], ROOT, log)
    cmp = budget_mode.compare_budget(s, run_root, methods, FLAGS.budget_evals,
                                     FLAGS.converge_db, log, shard=FLAGS.shard)
    if cmp is None:  # a --parallel child: the parent writes the report
        return None, None
    for run in cmp["runs"]:
        run["peak_memory_mb"] = measure_memory(run["method"])
    report = report_head(s, cmp, command)
    report["config"].update(eval_times=cmp["eval_times"], run_root=run_root,
                            converge_db=FLAGS.converge_db)
    report.update(runs=cmp["runs"], ratios=steps.ratios(cmp["runs"]),
                  ratios_by_method=by_method_ratios(cmp["runs"], methods))
    levels = [float(x) for x in FLAGS.psnr_levels]
    # an open-ended schedule trains to its first evaluation at or past the budget
    budget = cmp["eval_times"][-1] if s.eval_ratio > 0 else s.budget_seconds
    report.update(curves.analyse(cmp["runs"], budget, cmp["eval_times"], levels))
    if FLAGS.converge:
        from experiments.bench import converge

        pair = (tuple(label for label, _, _ in HIERARCHICAL_CONVERGE) if FLAGS.hierarchical
                else (converge.REFERENCE, converge.POOLED))
        report["converge"] = converge.analyse(cmp["runs"], cmp["empty_psnr"], pair)
    return report, cmp


def main(argv):
    from absl import logging

    from cheaper_nerf_tf.errors import UserError

    logging.set_verbosity(logging.WARNING)
    sigterm_as_interrupt()  # a stop during an evaluation says so too
    if FLAGS.probe:
        probe_memory(FLAGS.probe)
        return
    try:
        s = settings()
        labels = [label for label, _, _ in s.variants]
        default = () if FLAGS.hierarchical else CONVERGE_METHODS if FLAGS.converge else (
            BUDGET_METHODS if s.budget else STEP_METHODS)
        methods = list(FLAGS.methods) or list(default) + labels
        if (FLAGS.parallel or FLAGS.shard) and not s.budget:
            raise_user("--parallel runs the budget mode's runs side by side: give --budget "
                       "or --converge")
        if FLAGS.shard and FLAGS.shard not in methods:
            raise_user(f"--shard={FLAGS.shard} is none of this benchmark's runs {methods}")
        unknown = set(methods) - set(METHODS) - set(labels)
        if unknown:
            raise_user(f"unknown --methods {sorted(unknown)}: use {', '.join(METHODS)} or a "
                       "--variant's label")
        suffix = ("" if FLAGS.precision == "float32" else f"-{FLAGS.precision}") + (
            "-hierarchical" if FLAGS.hierarchical else "") + (
            "-converge" if FLAGS.converge else "-budget" if s.budget else "")
        out_dir = FLAGS.out_dir or os.path.join(
            ROOT, "runs" if s.quick else "experiments",
            f"benchmark-quick{suffix}" if s.quick else os.path.join("results", s.scene + suffix))
        os.makedirs(out_dir, exist_ok=True)
        if FLAGS.update_memory:
            update_memory(out_dir)
            return
        if s.quick and not s.budget:
            s = Settings(**{**s.__dict__, "steps": min(s.steps, 20),
                            "eval_every": min(s.eval_every, 10), "eval_images": 1})
        elif s.quick:
            s = Settings(**{**s.__dict__, "eval_images": 1})
        command = commands.command("experiments.benchmark", sys.argv[1:])
        t0 = time.perf_counter()
        report, cmp = (run_budget if s.budget else run_steps)(s, methods, out_dir,
                                                              command.strip())
        if report is None:
            return
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        resumable = (FLAGS.budget or FLAGS.budget_seconds or FLAGS.converge
                     or FLAGS.hierarchical or FLAGS.run_root)
        again = (" (the runs and their evaluations are kept: the same command resumes)"
                 if resumable else "")
        print(f"interrupted{again}", file=sys.stderr)
        sys.exit(130)
    report["wall_seconds"] = time.perf_counter() - t0
    commands.write_json(os.path.join(out_dir, "benchmark.json"), report)
    names = [r["method"] for r in report["runs"]]
    report_steps.write_samples(out_dir, names, cmp["images"], cmp["target"])
    if s.budget:
        report_budget.write_markdown(out_dir, report)
        report_budget.write_plots(out_dir, report)
    else:
        report_steps.write_markdown(out_dir, report)
        report_steps.write_plots(out_dir, report, cmp)
    log(f"wrote {out_dir}/benchmark.json, benchmark.md and plots in "
        f"{report['wall_seconds'] / 60:.1f} min; ratios {report['ratios']}")


if __name__ == "__main__":
    app.run(main)
