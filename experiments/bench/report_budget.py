"""The budget comparison's report: benchmark.md (figure first) and error_vs_time.png."""

from __future__ import annotations

import os
from typing import Dict, List, Optional

from experiments.bench import budget as budget_mode
from experiments.bench.curves import value_at
from experiments.bench.report_steps import plot_quality


def _s(x: Optional[float]) -> str:
    return "not within the budget" if x is None else f"{x:.0f} s"


def round_rates(run: Dict) -> List[tuple]:
    """(training seconds at the round's end, seconds per step, MLP points per step) of the
    measured rounds (a charged stretch counts in the time, not as a rate)."""
    out, total = [], run["train_seconds"] - sum(r["seconds"] for r in run["rounds"])
    for r in run["rounds"]:
        total += r["seconds"]
        if r["steps"] > 0 and not r.get("estimated"):
            out.append((total, r["seconds"] / r["steps"], r["mlp_points"]))
    return out


def write_plots(out_dir: str, report: Dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(25, 4.4))
    for run in report["runs"]:
        plot_quality(axes[:3], run)
        rates = round_rates(run)
        axes[3].plot([r[0] for r in rates], [r[2] for r in rates], "o-", label=run["method"])
        axes[4].plot([r[0] for r in rates], [r[1] for r in rates], "o-", label=run["method"])
    env = report["envelope"]
    axes[0].step([e["seconds"] for e in env], [e["psnr"] for e in env], "k:", where="post",
                 lw=1, label="best so far")
    for ax, label in zip(axes, ("test PSNR (dB), higher is better", "1 - SSIM", "LPIPS (VGG)",
                                "MLP points per step", "seconds per step")):
        ax.set_xscale("log")
        ax.set_xlabel("training seconds (log)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[1:]:
        ax.set_yscale("log")
    axes[0].legend()
    fig.suptitle(f"{report['scene']}: error against training time, "
                 f"{report['budget_seconds']:.0f} s budget ({report['device']})")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "error_vs_time.png"), dpi=110)
    plt.close(fig)


def write_markdown(out_dir: str, report: Dict) -> None:
    cfg = report["config"]
    runs = report["runs"]
    lines = [f"# Budget benchmark: {report['scene']}", "",
             f"Device: {report['device']}; TensorFlow {report['tensorflow']}; "
             f"{report['budget_seconds']:.0f} s of training per method (evaluation excluded); "
             f"test images {cfg['eval_indices']} scored at "
             + ", ".join(f"{t:.3g}" for t in cfg["eval_times"]) + " s.", "",
             "Command:", "", f"    {report['command']}", "",
             "![error against time](error_vs_time.png)", ""]
    if "converge" in report:
        from experiments.bench import converge

        lines += converge.markdown(report["converge"])
    paper = report["paper_comparison"]
    if paper:
        lines += ["## The paper's comparison, restated from these curves", ""]
        for m, q in paper.items():
            saved = ("" if q["time_ratio"] is None
                     else f" ({q['time_ratio']:.2f}x vanilla's time)")
            delta = ("" if q["psnr_delta_db"] is None
                     else f"{q['psnr']:.2f} against {q['vanilla_psnr']:.2f} dB "
                          f"({q['psnr_delta_db']:+.2f} dB)")
            lines += [f"- **{m}** against vanilla: to reach {q['equal_psnr_db']:.2f} dB (the "
                      f"lower of the two final PSNRs) it trained {_s(q['seconds'])}, vanilla "
                      f"{_s(q['vanilla_seconds'])}{saved}; at equal time "
                      f"({q['equal_seconds']:.0f} s) {delta}."]
        lines.append("")
    views = next((r["final_views"]["num_images"] for r in runs if r.get("final_views")), None)
    every = " (every 8th)" if views and views >= 25 else ""
    on = (f"on {views} test views{every}; the curves use the {len(cfg['eval_indices'])} above"
          if views else f"on the test images {cfg['eval_indices']}")
    lines += ["## Final quality", "", f"Each run's final state, scored {on}.", "",
              "| method | stopped | steps | training s | PSNR | SSIM | LPIPS (VGG) | "
              "MLP points/step | s/step | grid refresh points/step | composited / MLP point | peak MB |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        f = r.get("final_views") or r["final"]
        stop = "converged" if r["converged"] else "budget"
        lines.append(f"| {r['method']} | {stop} | {r['steps']} | {r['train_seconds']:.0f} | "
                     f"{f['psnr']:.2f} | {f['ssim']:.4f} | {f['lpips_vgg']:.4f} | "
                     f"{r['mlp_points_per_step']:.0f} | {r['seconds_per_step']:.3f} | "
                     f"{r['grid_points_per_step']:.0f} | {budget_mode.composited_fraction(r):.3f} | "
                     f"{r.get('peak_memory_mb', float('nan')):.0f} |")
    scored = [r for r in runs if r.get("scored")]
    if scored:
        lines += ["", "Scored on the same views at fixed training times (--score_at):", "",
                  "| method | training s | step | PSNR | SSIM | LPIPS (VGG) |",
                  "|---|---|---|---|---|---|"]
        for r in scored:
            for q in r["scored"]:
                lines.append(f"| {r['method']} | {q['seconds']:.0f} | {q['step']} | "
                             f"{q['psnr']:.2f} | {q['ssim']:.4f} | {q['lpips_vgg']:.4f} |")
    estimated = [r for r in runs if r["seconds_estimated"] > 0]
    if estimated:
        lines += ["", "Resumed from a checkpoint the progress file had not recorded, "
                  "charged at the last seconds per step: " + ", ".join(
                      f"{r['method']} {r['seconds_estimated']:.1f} s" for r in estimated)]
    levels = list(next(iter(report["time_to_psnr"].values())))
    lines += ["", "## Time to quality", "", "Training seconds of the first evaluation at or "
              "above each test PSNR (an upper bound: evaluations are log-spaced):", "",
              "| method | " + " | ".join(f"{lv} dB" for lv in levels) + " |",
              "|---|" + "---|" * len(levels)]
    for m, row in report["time_to_psnr"].items():
        lines.append(f"| {m} | " + " | ".join("-" if row[lv] is None else f"{row[lv]:.0f}"
                                             for lv in levels) + " |")
    lines += ["", "(-: not within the budget)", "", "## Best method at each time", "",
              "| training s | best | PSNR | " + " | ".join(r["method"] for r in runs) + " |",
              "|---|---|---|" + "---|" * len(runs)]
    for e in report["envelope"]:
        vals = [value_at(r["curve"], e["seconds"]) for r in runs]
        lines.append(f"| {e['seconds']:.3g} | {e['method']} | {e['psnr']:.2f} | " + " | ".join(
            "-" if v is None else f"{v:.2f}" for v in vals) + " |")
    lines += ["", "## Work per step over time", "",
              "| method | training s at the round's end: s/step, MLP points/step |", "|---|---|"]
    for r in runs:
        lines.append(f"| {r['method']} | " + "; ".join(
            f"{t:.0f}: {sps:.3f}, {pts:.0f}" for t, sps, pts in round_rates(r)) + " |")
    lines += ["", "![samples](samples.png)"]
    with open(os.path.join(out_dir, "benchmark.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
