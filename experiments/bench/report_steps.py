"""The step-count comparison's report: benchmark.md and its plots."""

from __future__ import annotations

import os
from typing import Dict

import numpy as np

from experiments.bench import budget as budget_mode


def plot_quality(axes, run: Dict) -> None:
    """PSNR, 1 - SSIM and LPIPS of a run's curve against training seconds on three axes."""
    secs = [max(p["seconds"], 1e-3) for p in run["curve"]]
    for ax, key, fn in ((axes[0], "psnr", lambda x: x), (axes[1], "ssim", lambda x: 1 - x),
                        (axes[2], "lpips_vgg", lambda x: x)):
        ax.plot(secs, [fn(p[key]) for p in run["curve"]], "o-", label=run["method"])


def write_plots(out_dir: str, report: Dict, cmp: Dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(20, 4.2))
    for run in report["runs"]:
        plot_quality(axes[:3], run)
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

    write_study_plot(out_dir, report.get("render_study"))


def write_samples(out_dir: str, names, images: Dict, target: np.ndarray) -> None:
    """samples.png: each run's last rendering of the first scored view and its error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(names) + 1, figsize=(3 * (len(names) + 1), 6))
    axes[0, 0].imshow(np.clip(target, 0, 1))
    axes[0, 0].set_title("ground truth")
    axes[1, 0].axis("off")
    for i, m in enumerate(names, 1):
        img = images[m]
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


def write_study_plot(out_dir: str, study) -> None:
    """render_error_vs_time.png: the renderer study's error against render time."""
    if not study:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


def write_progression(out_dir: str, cmp: Dict, methods) -> None:
    """progression.png: the first scored test view after every round, for each of
    methods (rows), with its PSNR, beside the ground truth (the paper's Figures 3-6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cheaper_nerf_tf.evaluation import metrics

    methods = [m for m in methods if m in cmp["config"]]
    steps = [p["step"] for p in next(r for r in cmp["runs"])["curve"]]
    if not methods or not steps:
        return
    fig, axes = plt.subplots(len(methods), len(steps) + 1, squeeze=False,
                             figsize=(2.6 * (len(steps) + 1), 2.8 * len(methods)))
    for i, m in enumerate(methods):
        for j, step in enumerate(steps):
            img = np.load(os.path.join(cmp["views"], f"{m}-{step}.npy"))
            axes[i, j].imshow(np.clip(img, 0, 1))
            axes[i, j].set_title(f"{m}, {step} it\n{metrics.psnr(img, cmp['target']):.2f} dB",
                                 fontsize=9)
        axes[i, -1].imshow(np.clip(cmp["target"], 0, 1))
        axes[i, -1].set_title("ground truth", fontsize=9)
    for ax in axes.ravel():
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "progression.png"), dpi=100)
    plt.close(fig)


def samples_text(run: Dict) -> str:
    """'64 (k=4)' for one pass, '64 + 128 (k=4, 1)' for coarse + fine samples."""
    if not run.get("n_importance"):
        return f"{run['n_samples']} (k={run['pool_factor']})"
    return (f"{run['n_samples']} + {run['n_importance']} "
            f"(k={run['pool_factor']}, {run['pool_factor_fine']})")


def write_markdown(out_dir: str, report: Dict) -> None:
    lines = [f"# Benchmark: {report['scene']}", "",
             f"Device: {report['device']}; TensorFlow {report['tensorflow']}; "
             f"{report['config']['steps']} steps; test images {report['config']['eval_indices']}.",
             "", "Command:", "", f"    {report['command']}", ""]
    if report.get("memory_command"):
        lines += ["Peak memory re-measured (per method, in a fresh process) with:", "",
                  f"    {report['memory_command']}", ""]
    lines += ["| method | samples/ray | MLP points/step | grid refresh points/step | s/step | "
              "training s | PSNR | SSIM | LPIPS (VGG) | composited / MLP point | peak MB |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["runs"]:
        f = r["final"]
        grid = r.get("grid_points_per_step", 0.0)
        lines.append(f"| {r['method']} | {samples_text(r)} | "
                     f"{r['mlp_points_per_step']:.0f} | {grid:.0f} | "
                     f"{r['seconds_per_step']:.3f} | "
                     f"{r['train_seconds']:.0f} | {f['psnr']:.2f} | {f['ssim']:.4f} | "
                     f"{f['lpips_vgg']:.4f} | {budget_mode.composited_fraction(r):.3f} | "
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
    finals = [r for r in report["runs"] if r.get("final_views")]
    if finals:
        n = finals[0]["final_views"]["num_images"]
        lines += ["", f"The final states on {n} test views (every 8th):", "",
                  "| method | step | PSNR | SSIM | LPIPS (VGG) |", "|---|---|---|---|---|"]
        for r in finals:
            f = r["final_views"]
            lines.append(f"| {r['method']} | {f['step']} | {f['psnr']:.2f} | {f['ssim']:.4f} "
                         f"| {f['lpips_vgg']:.4f} |")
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
        lines += ["", f"{method} against {q.get('baseline', 'vanilla NeRF')}:", "",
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
    if os.path.isfile(os.path.join(out_dir, "progression.png")):
        lines += ["", "![the first test view by iteration](progression.png)"]
    if study:
        lines += ["", "![renderer study](render_error_vs_time.png)"]
    with open(os.path.join(out_dir, "benchmark.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
