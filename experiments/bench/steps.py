"""The step-count comparison: every run trains the same number of steps, in rounds.

Runs train in rounds of eval_every steps, in turn (the order rotates each round), so that
a machine's changing load falls on all of them alike; after each round each is scored on
a fixed subset of the test split (evaluation time is not training time).
"""

from __future__ import annotations

import os
from typing import Callable, Dict, List

import numpy as np

from experiments.bench import bookkeeping, budget
from experiments.bench.configs import Settings, eval_positions, make_config


def milestones(steps: int, every: int) -> List[int]:
    out = list(range(every, steps + 1, every)) if every > 0 else []
    if not out or out[-1] != steps:
        out.append(steps)
    return out


def compare(s: Settings, run_root: str, methods: List[str], log: Callable,
            resumable: bool = False) -> Dict:
    """Train every method s.steps steps in rounds; score each after every round.

    resumable: run_root persists (--run_root, the hierarchical study): each run keeps
    its checkpoint there (saved at the end of every round) and run_root/progress.json its
    curve, so the same command started again restores every run and goes on from its
    last finished round. Views of every round are kept for the figure
    (views/<method>-<step>.npy); with s.final_stride the final states are also scored on
    every final_stride-th test view (all where that leaves fewer than 25).
    """
    from cheaper_nerf_tf.training.trainer import Trainer

    # the step count is not part of a study's identity: a larger --steps later extends it
    settings = {"scene": s.scene, "data_dir": s.data_dir, "eval_every": s.eval_every, "eval_images": s.eval_images,
                "eval_stride": s.eval_stride, "seed": s.seed, "precision": s.precision,
                "extra": list(s.extra), "quick": s.quick,
                "variants": [[label, base, list(f)] for label, base, f in s.variants]}
    progress = (bookkeeping.Progress(run_root, settings, methods, log) if resumable
                else bookkeeping.Progress.in_memory(settings, methods))
    trainers = {m: Trainer(make_config(s, run_root, m), log=log) for m in methods}
    first = trainers[methods[0]].scene
    n_test = len(first.splits["test"])
    eval_pos = eval_positions(n_test, s.eval_images, s.eval_stride)
    log(f"scoring test images {eval_pos} (positions in the test split of {n_test})")
    views = os.path.join(run_root, "views")
    os.makedirs(views, exist_ok=True)
    if resumable:
        for m in methods:
            bookkeeping.reconcile(trainers[m], progress.runs[m], log)
    for r, stop in enumerate(milestones(s.steps, s.eval_every)):
        order = methods[r % len(methods):] + methods[:r % len(methods)]
        for m in order:
            run, trainer = progress.runs[m], trainers[m]
            if run["curve"] and run["curve"][-1]["step"] >= stop:
                continue  # this round was finished before a restart
            if run["step"] < stop:
                train_round(trainer, run, r, stop, log)
                progress.save()
            res = trainer.evaluate("test", indices=eval_pos, write=False, nets=("vgg",))
            np.save(os.path.join(views, f"{m}-{stop}.npy"), res["images"][0])
            mlp = run["rounds"][-1]["mlp_points"] if run["rounds"] else float("nan")
            run["curve"].append({"step": stop, "seconds": run["train_seconds"],
                                 "psnr": res["psnr"], "ssim": res["ssim"],
                                 "lpips_vgg": res["lpips_vgg"], "mlp_points": mlp})
            run["eval_rounds"].append(r)
            progress.save()
            log(f"[{m}] step {stop}: {run['train_seconds']:.1f} s training, test PSNR "
                f"{res['psnr']:.2f}, SSIM {res['ssim']:.4f}, LPIPS {res['lpips_vgg']:.4f}")
    if s.final_stride and resumable:
        budget.score_final(trainers, progress, eval_positions(n_test, 0, s.final_stride), log)
    out = [budget.summarize({**progress.runs[m], "stop": "steps"}, trainers[m])
           for m in methods]
    last = milestones(s.steps, s.eval_every)[-1]
    images = {m: np.load(os.path.join(views, f"{m}-{last}.npy")) for m in methods}
    return {"runs": out, "eval_indices": [int(p) for p in eval_pos], "images": images,
            "target": first.images[first.splits["test"][eval_pos[0]]],
            "views": views, "config": {m: trainers[m].cfg.to_dict() for m in methods}}


def train_round(trainer, run: Dict, r: int, stop: int, log: Callable) -> None:
    """Train a run to step `stop`; record the round's steps and training seconds. A
    resumed run's first step (which traces the step again) is charged at its last
    round's seconds per step, as an uninterrupted run would have paid."""
    step0, calls, grid0 = trainer.step_value, len(trainer.step_times), trainer.grid_points
    stats = trainer.train(until=stop)
    steps, seconds = trainer.step_value - step0, stats["train_seconds"]
    if calls == 0 and step0 > 0 and run["rounds"] and steps > 0:
        last = run["rounds"][-1]
        charged = last["seconds"] / max(last["steps"], 1)
        seconds += charged - trainer.step_times[0]
        log(f"[{run['method']}] resumed: its first step ({trainer.step_times[0]:.2f} s, with "
            f"the tracing) is charged {charged:.3f} s")
    run["rounds"].append({"round": r, "steps": steps, "seconds": seconds,
                          "mlp_points": stats.get("mean_mlp_points", float("nan")),
                          "composited_fraction": stats.get("mean_composited_fraction", 1.0),
                          "grid_points": trainer.grid_points - grid0})
    run["train_seconds"] += seconds
    run["step"] = trainer.step_value


def ratios(runs: List[Dict], method: str = "cheaper", baseline: str = "vanilla") -> Dict:
    """method against baseline: time ratios, PSNR difference, time to the baseline's
    final PSNR."""
    by = {r["method"]: r for r in runs}
    if baseline not in by or method not in by:
        return {}
    v, c = by[baseline], by[method]
    goal = v["final"]["psnr"]
    reach = next((p["seconds"] for p in c["curve"] if p["psnr"] >= goal), None)
    return {"baseline": baseline if baseline != "vanilla" else "vanilla NeRF",
            "seconds_per_step": c["seconds_per_step"] / v["seconds_per_step"],
            "train_seconds": c["train_seconds"] / v["train_seconds"],
            "psnr_delta_db": c["final"]["psnr"] - v["final"]["psnr"],
            "seconds_to_vanilla_final_psnr": None if reach is None else reach / v["train_seconds"]}
