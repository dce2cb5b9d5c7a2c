"""The convergence study (--converge): the paper's claim about trained models.

Cheaper-NeRF's paper says pooling by 4 takes about 40% less training time than vanilla
NeRF and ends about 2 dB lower. Both claims are about runs trained until they stop
improving, so this study trains pool 1 (vanilla_occ) and pool 4 (cheaper_occ) side by
side in the budget mode (both on the occupancy grid, which prunes only space that is
empty for the network, so that convergence is affordable on a CPU) and reads from each
curve:

    gain(f)  = the first training time (and step) at which the test PSNR reaches
               psnr_0 + f (psnr_final - psnr_0), linearly interpolated between
               evaluations, for f = 0.95 and 0.99; psnr_0 is the empty scene's (the
               background alone on the same views), where both methods start
    saved    = 1 - t_99(pool 4) / t_99(pool 1)          the paper: about 0.4
    lost     = psnr_final(pool 1) - psnr_final(pool 4)  the paper: about 2 dB
"""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

FRACTIONS = (0.95, 0.99)
REFERENCE, POOLED = "vanilla_occ", "cheaper_occ"
PAPER = {"time_saved": 0.40, "psnr_lost_db": 2.0}


def gain_time(curve: List[Dict], fraction: float, p0: float) -> Optional[Dict[str, float]]:
    """{'seconds', 'step', 'psnr'} where the curve first reaches `fraction` of its final
    PSNR gain over p0, the PSNR at step 0 and time 0 (linear between evaluations); None
    without a gain."""
    if not curve:
        return None
    final = curve[-1]["psnr"]
    if final <= p0:
        return None
    target = p0 + fraction * (final - p0)
    start = {"seconds": 0.0, "step": 0, "psnr": p0}
    for a, b in zip([start] + curve, curve):
        if b["psnr"] >= target:
            u = 0.0 if b["psnr"] == a["psnr"] else (target - a["psnr"]) / (b["psnr"] - a["psnr"])
            u = min(max(u, 0.0), 1.0)
            return {"seconds": a["seconds"] + u * (b["seconds"] - a["seconds"]),
                    "step": a["step"] + u * (b["step"] - a["step"]), "psnr": target}
    return None


def analyse(runs: List[Dict], empty_psnr: float,
            pair: Tuple[str, str] = (REFERENCE, POOLED)) -> Dict:
    """Per run: its final scores and gain times over empty_psnr; and the paper's two
    figures restated (when both runs of pair, pool 1 and pool 4, are there)."""
    out: Dict = {"empty_psnr": empty_psnr, "runs": {}}
    for r in runs:
        out["runs"][r["method"]] = {
            "final": r["final"], "steps": r["steps"], "train_seconds": r["train_seconds"],
            "converged": r["converged"],
            **{f"gain_{round(f * 100)}": gain_time(r["curve"], f, empty_psnr)
               for f in FRACTIONS}}
    ref, pooled = (out["runs"].get(m) for m in pair)
    if ref and pooled:
        paper = {"psnr_lost_db": ref["final"]["psnr"] - pooled["final"]["psnr"],
                 "both_converged": ref["converged"] and pooled["converged"]}
        for f in FRACTIONS:
            key = f"gain_{round(f * 100)}"
            a, b = ref[key], pooled[key]
            paper[f"time_saved_{round(f * 100)}"] = (
                None if not a or not b or a["seconds"] <= 0 else 1 - b["seconds"] / a["seconds"])
        out["paper"] = paper
    return out


def markdown(study: Dict) -> List[str]:
    """The study's section of benchmark.md."""
    lines = ["## At convergence: what pooling by 4 costs and saves", "",
             f"Gains are counted from the empty scene's {study['empty_psnr']:.2f} dB (the "
             "background alone on the same views).", "",
             "| method | stopped | steps | training s | PSNR | SSIM | LPIPS (VGG) | "
             "95% of the gain: s (step) | 99%: s (step) |", "|---|---|---|---|---|---|---|---|---|"]

    def at(g):
        return "not reached" if g is None else f"{g['seconds']:.0f} ({g['step']:.0f})"

    for m, r in study["runs"].items():
        f = r["final"]
        lines.append(f"| {m} | {'converged' if r['converged'] else 'budget'} | {r['steps']} | "
                     f"{r['train_seconds']:.0f} | {f['psnr']:.2f} | {f['ssim']:.4f} | "
                     f"{f['lpips_vgg']:.4f} | {at(r['gain_95'])} | {at(r['gain_99'])} |")
    p = study.get("paper")
    if p:
        def pct(x):
            return "-" if x is None else f"{100 * x:.0f}%"

        state = ("both converged" if p["both_converged"] else
                 "not both converged: a partial result, cut by the budget")
        lines += ["", f"The paper's figures restated ({state}): pooling by 4 saves "
                  f"{pct(p['time_saved_99'])} of the training time to 99% of the final gain "
                  f"({pct(p['time_saved_95'])} to 95%; the paper: about "
                  f"{pct(PAPER['time_saved'])}) and loses {p['psnr_lost_db']:.2f} dB at the end "
                  f"(the paper: about {PAPER['psnr_lost_db']:.0f} dB)."]
    return lines + [""]
