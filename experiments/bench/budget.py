"""The budget comparison: every run trains for the same number of training seconds.

Runs train in rounds that end at log-spaced training times t_1 < ... < t_n = budget, in
turn (the order rotates each round, so that a machine's changing load falls on all of
them alike); after each round each is scored on the same fixed test views (evaluation
time is not training time). A run whose test PSNR rose less than converge_db over the
last quarter of its training time has converged and trains no further.

Everything is resumable: each run keeps its checkpoints under run_root/<method>, and
run_root/progress.json (bookkeeping.py) holds each run's training seconds, step and
evaluations, written after every round and every evaluation (atomically). Started again
with the same settings, the benchmark restores each run, keeps its evaluations and goes on.
"""

from __future__ import annotations

import os
import time
from typing import Callable, Dict, List, Optional

import numpy as np

from cheaper_nerf_tf.progress import parse_budget as _parse_budget
from experiments.bench.bookkeeping import Progress, reconcile
from experiments.bench.configs import Settings, eval_positions, make_config, run_summary


def parse_budget(text: str) -> float:
    """'15m', '900s', '900', '1.5h' -> seconds (> 0) (progress.parse_budget, which make
    train's --budget reads too)."""
    return _parse_budget(text)


def eval_times(budget: float, n: int) -> List[float]:
    """n log-spaced training times from the first minute (budget/8 if shorter) to budget."""
    first = min(60.0, budget / 8.0)
    return [float(t) for t in np.geomspace(first, budget, max(n, 2))]


SERIES_FIRST = 60.0


def series_times(budget: float, ratio: float, first: float = SERIES_FIRST) -> List[float]:
    """first * ratio ** k for k = 0, 1, ... up to the first at or past the budget. The
    times do not depend on the budget, so a larger budget later extends the same
    schedule (the study resumes where it stopped)."""
    times, k = [], 0
    while True:
        t = float(first * ratio ** k)
        times.append(round(t, 3))
        if t >= budget:
            return times
        k += 1


def in_warmup(trainer) -> bool:
    """A grid run before its first refresh: nothing is pruned yet, so an evaluation would
    cost a whole unpruned render (minutes for 25 views of the 8x256 field on a CPU)."""
    return trainer.grid is not None and int(trainer.grid.refreshes.numpy()) == 0


def has_converged(curve: List[Dict], converge_db: float, min_points: int = 4) -> bool:
    """True when the PSNR rose less than converge_db over the last quarter of the time,
    at the latest evaluation and at the one before it: one flat stretch between two
    noisy evaluations is not convergence (on 4 lego views Cheaper-NeRF read 19.14 dB at
    200 s and 19.01 at 270 s, then kept rising)."""
    if converge_db <= 0 or len(curve) < min_points:
        return False

    def flat(c):
        now = c[-1]
        earlier = [p for p in c[:-1] if p["seconds"] <= 0.75 * now["seconds"]]
        return bool(earlier) and now["psnr"] - earlier[-1]["psnr"] < converge_db

    return flat(curve) and flat(curve[:-1])


def train_round(trainer, run: Dict, i: int, t_end: float, log: Callable) -> bool:
    """Train a run up to training time t_end; record the round. False: no step was made.

    The first step of a process traces the train step. A fresh run pays that once, like a
    user; a resumed run would pay it again, which an uninterrupted benchmark does not: its
    first step after a restart is charged at its last round's seconds per step instead.
    """
    grid0, step0, calls = trainer.grid_points, trainer.step_value, len(trainer.step_times)
    masked0, bad0 = trainer.health.all_masked_steps, trainer.health.bad_steps
    stats = trainer.train(max_seconds=t_end - run["train_seconds"])
    steps = trainer.step_value - step0
    seconds = stats["train_seconds"]
    if calls == 0 and step0 > 0 and run["rounds"] and steps > 0:
        last = run["rounds"][-1]
        charged = last["seconds"] / max(last["steps"], 1)
        traced = trainer.step_times[0]
        seconds += charged - traced
        run["restart_seconds_excluded"] = run.get("restart_seconds_excluded", 0.0) + (
            traced - charged)
        log(f"[{run['method']}] resumed: its first step ({traced:.2f} s, with the tracing) "
            f"is charged {charged:.3f} s, its last round's seconds per step")
    run["rounds"].append({"round": i, "steps": steps, "seconds": seconds,
                          "mlp_points": stats.get("mean_mlp_points", float("nan")),
                          "composited_fraction": stats.get("mean_composited_fraction", 1.0),
                          "grid_points": trainer.grid_points - grid0,
                          "all_masked_steps": trainer.health.all_masked_steps - masked0,
                          "bad_steps": trainer.health.bad_steps - bad0})
    run["train_seconds"] += seconds
    run["step"] = trainer.step_value
    return steps > 0


def compare_budget(s: Settings, run_root: str, methods: List[str], n_evals: int,
                   converge_db: float, log: Callable, shard: str = "") -> Optional[Dict]:
    """Train every method for s.budget_seconds; returns the runs, images and configs.

    shard: train that run of methods alone and return None (--parallel starts one process
    per run; the report is the parent's, from the progress file they leave)."""
    from cheaper_nerf_tf.training.trainer import Trainer

    os.makedirs(run_root, exist_ok=True)
    settings, times = budget_settings(s, n_evals, converge_db)
    progress = Progress(run_root, settings, methods, log, owned=[shard] if shard else None)
    trained = [shard] if shard else methods
    times = progress.settings.get("eval_times", times)  # a grown budget keeps the old ones
    if s.score_at:
        times = sorted(set(times) | {t for t in s.score_at if t <= s.budget_seconds})
    trainers = {m: Trainer(make_config(s, run_root, m), log=log) for m in trained}
    first = trainers[trained[0]].scene
    n_test = len(first.splits["test"])
    eval_pos = eval_positions(n_test, s.eval_images, s.eval_stride)
    log(f"budget {s.budget_seconds:.0f} s of training per method; evaluations at "
        + ", ".join(f"{t:.0f}" for t in times) + f" s on test images {eval_pos}")
    for m in trained:
        reconcile(trainers[m], progress.runs[m], log)
        run = progress.runs[m]
        if run["stop"] == "converged" and not has_converged(run["curve"], converge_db):
            # the stop is derived from the curve: a rule that has since become stricter
            # lets the run go on
            log(f"[{m}] was stopped as converged by an older rule; its curve is not flat "
                "by the present one, so it trains on")
            run["stop"] = None
    for i, t_end in enumerate(times):
        order = trained[i % len(trained):] + trained[:i % len(trained)]
        for m in order:
            run, trainer = progress.runs[m], trainers[m]
            if run["stop"] == "converged":
                continue
            while run["train_seconds"] < t_end:
                if not train_round(trainer, run, i, t_end, log):
                    break
                progress.save()
            if i in run["done"]:
                continue
            if run["curve"] and run["curve"][-1]["step"] == run["step"]:
                run["done"].append(i)  # one step overshot this round's time: no new state
                continue
            if s.eval_ratio > 0 and in_warmup(trainer) and i < len(times) - 1:
                # the open-ended study's curves start once pruned; a run still unpruned
                # at the budget's end is scored there all the same (it has no other state)
                run["done"].append(i)
                continue
            evaluate_round(trainer, run, m, i, t_end, s, eval_pos, n_test, converge_db, log)
            progress.save()
    for m in trained:
        progress.runs[m]["stop"] = progress.runs[m]["stop"] or "budget"
    progress.save()
    if s.final_stride:
        score_final(trainers, progress, eval_positions(n_test, 0, s.final_stride), log)
    if shard:
        return None
    images = {m: np.load(os.path.join(trainers[m].run_dir, "last_view.npy")) for m in methods}
    return {"runs": [summarize(progress.runs[m], trainers[m]) for m in methods],
            "empty_psnr": empty_psnr(first, eval_pos), "eval_indices": eval_pos,
            "eval_times": times, "images": images,
            "target": first.images[first.splits["test"][eval_pos[0]]],
            "config": {m: trainers[m].cfg.to_dict() for m in methods}}


def budget_settings(s: Settings, n_evals: int, converge_db: float):
    """What a budget study's run root records of its settings (a resume must match them),
    and its evaluation times in seconds of training."""
    settings = {"scene": s.scene, "data_dir": s.data_dir, "eval_images": s.eval_images,
                "seed": s.seed, "precision": s.precision, "extra": list(s.extra),
                "quick": s.quick, "converge_db": converge_db}
    if s.eval_ratio > 0:  # an open-ended schedule: the budget may grow between runs
        first = 1.0 if s.quick else SERIES_FIRST  # --quick: seconds, not minutes
        times = series_times(s.budget_seconds, s.eval_ratio, first)
        settings.update(eval_series=[first, s.eval_ratio], eval_stride=s.eval_stride)
    else:
        times = eval_times(s.budget_seconds, n_evals)
        settings.update(budget_seconds=s.budget_seconds, eval_times=times)
        if s.eval_stride:
            settings["eval_stride"] = s.eval_stride
    if s.schedule != "constant":  # absent for the constant rate: older run roots resume
        settings["schedule"] = s.schedule
    if s.final_stride:
        settings["final_stride"] = s.final_stride
    if s.score_at:
        settings["score_at"] = list(s.score_at)
    if s.variants:
        settings["variants"] = [[label, base, list(f)] for label, base, f in s.variants]
    return settings, times


def evaluate_round(trainer, run: Dict, m: str, i: int, t_end: float, s: Settings,
                   eval_pos: List[int], n_test: int, converge_db: float,
                   log: Callable) -> None:
    """Round i's evaluation of method m's run at t_end seconds: a point of its curve on
    the test views at eval_pos (its last view kept for the report), every final_stride-th
    view scored where t_end is one of --score_at, and the converged stop where its curve
    has flattened."""
    res = trainer.evaluate("test", indices=eval_pos, write=False, nets=("vgg",))
    np.save(os.path.join(trainer.run_dir, "last_view.npy"), res["images"][0])
    mlp = run["rounds"][-1]["mlp_points"] if run["rounds"] else float("nan")
    run["curve"].append({"step": run["step"], "seconds": run["train_seconds"],
                         "psnr": res["psnr"], "ssim": res["ssim"],
                         "lpips_vgg": res["lpips_vgg"], "mlp_points": mlp})
    run["eval_rounds"].append(i)
    if t_end in s.score_at:
        score_views(trainer, run, t_end, eval_positions(n_test, 0, s.final_stride or 8), log)
    run["done"].append(i)
    log(f"[{m}] {run['train_seconds']:.1f} s training, step {run['step']}: "
        f"test PSNR {res['psnr']:.2f}, SSIM {res['ssim']:.4f}, "
        f"LPIPS {res['lpips_vgg']:.4f}")
    if has_converged(run["curve"], converge_db):
        run["stop"] = "converged"
        log(f"[{m}] converged: under {converge_db} dB gained over the last "
            "quarter of its training time")


def scored(trainer, run: Dict, positions: List[int], log: Optional[Callable] = None) -> Dict:
    """The run's current state scored on the test views at positions: step, num_images,
    psnr, ssim, lpips_vgg (log: the evaluation's progress lines)."""
    res = trainer.evaluate("test", indices=positions, write=False, nets=("vgg",), log=log)
    return {"step": run["step"], "num_images": len(positions),
            **{k: res[k] for k in ("psnr", "ssim", "lpips_vgg")}}


def score_views(trainer, run: Dict, t: float, positions: List[int], log: Callable) -> None:
    """Score the state at training time t on the test views at positions into
    run['scored'] (the --score_at times)."""
    q = {"at_seconds": t, "seconds": run["train_seconds"], **scored(trainer, run, positions)}
    run.setdefault("scored", []).append(q)
    log(f"[{run['method']}] at {run['train_seconds']:.0f} s on {len(positions)} test views: "
        f"PSNR {q['psnr']:.2f}, SSIM {q['ssim']:.4f}, LPIPS {q['lpips_vgg']:.4f}")


def score_final(trainers: Dict, progress: Progress, positions: List[int],
                log: Callable) -> None:
    """Score each run's final state on the test views at positions (once per final step:
    a resumed benchmark does not score it again) into run['final_views']."""
    for m, trainer in trainers.items():
        run = progress.runs[m]
        if (run.get("final_views") or {}).get("step") == run["step"]:
            continue
        t0 = time.perf_counter()
        res = run["final_views"] = scored(trainer, run, positions, log)
        log(f"[{m}] final state on {len(positions)} test views: PSNR {res['psnr']:.2f}, SSIM "
            f"{res['ssim']:.4f}, LPIPS {res['lpips_vgg']:.4f} "
            f"({time.perf_counter() - t0:.0f} s)")
        progress.save()


def empty_psnr(scene, positions) -> float:
    """The mean test PSNR of an empty scene (the background alone) on the scored views:
    where every PSNR gain starts, the same for every method."""
    from cheaper_nerf_tf.evaluation import metrics

    views = scene.splits["test"][positions]
    return float(np.mean([metrics.psnr(np.broadcast_to(scene.background, scene.images[i].shape),
                                       scene.images[i]) for i in views]))


def composited_fraction(record: dict) -> float:
    """A round's or a run's samples composited per MLP point (older records name it
    kept_fraction)."""
    return record.get("composited_fraction", record.get("kept_fraction", 1.0))


def summarize(run: Dict, trainer) -> Dict:
    """A run's entry in benchmark.json (the present schema plus converged and stop)."""
    rounds = [r for r in run["rounds"] if r["steps"] > 0]
    steps = max(sum(r["steps"] for r in rounds), 1)
    # the first round holds the tracing of the step: the median is over the later ones;
    # a stretch reconcile() charged is an estimate, not a measurement
    measured = [r for r in rounds if not r.get("estimated")]
    per_step = [r["seconds"] / r["steps"] for r in measured[1:] or measured]
    mlp = [(r["mlp_points"], r["steps"]) for r in rounds if np.isfinite(r["mlp_points"])]
    out = {"method": run["method"], "curve": run["curve"],
           "train_seconds": run["train_seconds"], "steps": run["step"],
           "seconds_per_step": float(np.median(per_step)) if per_step else float("nan"),
           "mlp_points_per_step": (float(np.average([a for a, _ in mlp],
                                                    weights=[w for _, w in mlp]))
                                   if mlp else float("nan")),
           "composited_fraction": float(np.mean([composited_fraction(r) for r in measured]
                                                 or [1.0])),
           "final": {k: run["curve"][-1][k] for k in ("psnr", "ssim", "lpips_vgg")},
           "converged": run["stop"] == "converged", "stop": run["stop"],
           "final_views": run.get("final_views"), "scored": run.get("scored", []),
           "seconds_estimated": run["seconds_estimated"],
           "rounds": run["rounds"]}
    out.update(run_summary(trainer))
    # counted over every round, not only this process's
    out["grid_points_per_step"] = sum(r["grid_points"] for r in rounds) / steps
    for k in ("all_masked_steps", "bad_steps"):
        out[k] = sum(r.get(k, 0) for r in rounds)
    return out
