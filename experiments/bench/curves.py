"""A budget run's curve, read: the value at a training time, the time to a PSNR level,
and from those the best method at each time and the paper's comparison restated.

A curve is a list of evaluations {"seconds", "step", "psnr", ...} in training order.
"""

from __future__ import annotations

from typing import Dict, List, Optional


def value_at(curve: List[Dict], seconds: float, key: str = "psnr",
             slack: float = 0.01) -> Optional[float]:
    """What the run had at a training time: its latest evaluation at or before it (within
    `slack` of it: a round ends after the step that crosses its time)."""
    done = [p[key] for p in curve if p["seconds"] <= seconds * (1 + slack)]
    return done[-1] if done else None


def time_to(curve: List[Dict], level: float) -> Optional[float]:
    """Training seconds of the first evaluation at or above a PSNR level (None: never)."""
    return next((p["seconds"] for p in curve if p["psnr"] >= level), None)


def analyse(runs: List[Dict], budget: float, times: List[float], levels: List[float]) -> Dict:
    """time_to_psnr, the best method at each evaluation time (the lower envelope of error
    against time) and the paper's comparison restated from the curves."""
    by = {r["method"]: r for r in runs}
    time_to_psnr = {m: {f"{lv:g}": time_to(r["curve"], lv) for lv in levels}
                    for m, r in by.items()}
    envelope = []
    for t in times:
        have = {m: value_at(r["curve"], t) for m, r in by.items()}
        have = {m: v for m, v in have.items() if v is not None}
        if not have:
            continue
        best = max(have, key=have.get)
        envelope.append({"seconds": t, "method": best, "psnr": have[best]})
    paper = {}
    v = by.get("vanilla")
    for m, r in by.items():
        if v is None or m == "vanilla":
            continue
        level = min(r["final"]["psnr"], v["final"]["psnr"])
        t_m, t_v = time_to(r["curve"], level), time_to(v["curve"], level)
        common = min(r["curve"][-1]["seconds"], v["curve"][-1]["seconds"])
        a, b = value_at(r["curve"], common), value_at(v["curve"], common)
        paper[m] = {"equal_psnr_db": level, "seconds": t_m, "vanilla_seconds": t_v,
                    "time_ratio": (None if t_m is None or not t_v else t_m / t_v),
                    "equal_seconds": common, "psnr": a, "vanilla_psnr": b,
                    "psnr_delta_db": None if a is None or b is None else a - b}
    return {"budget_seconds": budget, "time_to_psnr": time_to_psnr, "envelope": envelope,
            "paper_comparison": paper}
