"""The step-count comparison: every run trains the same number of steps, in rounds.

Runs train in rounds of eval_every steps, in turn (the order rotates each round), so that
a machine's changing load falls on all of them alike; after each round each is scored on
a fixed subset of the test split (evaluation time is not training time).
"""

from __future__ import annotations

from typing import Callable, Dict, List

import numpy as np

from experiments.bench.configs import Settings, eval_positions, make_config, run_summary


def milestones(steps: int, every: int) -> List[int]:
    out = list(range(every, steps + 1, every)) if every > 0 else []
    if not out or out[-1] != steps:
        out.append(steps)
    return out


def compare(s: Settings, run_root: str, methods: List[str], log: Callable) -> Dict:
    from cheaper_nerf_tf.training.trainer import Trainer

    trainers = {m: Trainer(make_config(s, run_root, m), log=log) for m in methods}
    first = trainers[methods[0]].scene
    n_test = len(first.splits["test"])
    eval_pos = eval_positions(n_test, s.eval_images, s.eval_stride)
    log(f"scoring test images {eval_pos} (positions in the test split of {n_test})")
    runs = {m: {"method": m, "curve": [], "train_seconds": 0.0} for m in methods}
    last_images = {}
    for r, stop in enumerate(milestones(s.steps, s.eval_every)):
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
                   **run_summary(t))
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
