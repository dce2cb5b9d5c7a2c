"""A capture's run beside nerfacto's at equal training time: both scored on the same
pixels of the held-out photos (experiments/peers/patches.py: four 64x64 patches of
each, which nerfacto.sh's nerfacto_patches.py renders with nerfacto and this renders
with ours; on a 2-core CPU nerfacto would take about 2 hours to render the photos
whole), ours also on the whole photos (make eval's metrics.json), the training curves
from their TensorBoard events, and the commands that made both.

    make train SCENE=custom DATA_DIR=<capture> BUDGET=15m ARGS=--run_dir=runs/<name>
    make eval SCENE=custom DATA_DIR=<capture> ARGS=--run_dir=runs/<name>
    experiments/peers/nerfacto.sh <capture> <peer dir> 900
    python -m experiments.capture_peer --run=runs/<name> --peer=<peer dir> \
        --out=experiments/results/<name>

Both curves are PSNR on each one's training batches (what each logs while it trains)
against training time: ours summed from the logged seconds a step, nerfacto's from its
events' wall clock since its first step. Only the end points are held-out scores.
"""

from __future__ import annotations

import glob
import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402
from experiments.bench.capture_patches import our_patches, patch_scores  # noqa: E402

flags.DEFINE_string("run", "", "Our trained and evaluated run folder.")
flags.DEFINE_string("peer", "", "The folder experiments/peers/nerfacto.sh wrote.")
flags.DEFINE_string("out", "", "Folder for peer.json, peer.md and curve.png.")
flags.DEFINE_string("data", "../shared/data/captures/fruit", "The capture (for the commands).")
FLAGS = flags.FLAGS
PEER_PSNR = "Train Metrics Dict/psnr"


def _scalars(path: str, tag: str):
    """[(wall_time, step, value)] of a tag in one events file (scalars or tensors)."""
    from tensorboard.backend.event_processing import event_accumulator as ea

    acc = ea.EventAccumulator(path, size_guidance={ea.SCALARS: 0, ea.TENSORS: 0})
    acc.Reload()
    if tag in acc.Tags().get("scalars", []):
        return [(e.wall_time, e.step, float(e.value)) for e in acc.Scalars(tag)]
    if tag in acc.Tags().get("tensors", []):
        return [(e.wall_time, e.step, float(np.asarray(
            __import__("tensorflow").make_ndarray(e.tensor_proto))))
            for e in acc.Tensors(tag)]
    return []


def our_curve(run: str):
    """[(training seconds, step, training PSNR)] of the run's newest events file."""
    path = sorted(glob.glob(os.path.join(run, "events.out.tfevents.*")))[-1]
    psnr = _scalars(path, "train/psnr_coarse")
    sec = {s: v for _, s, v in _scalars(path, "train/seconds_per_step")}
    out, total, last = [], 0.0, 0
    for _, step, value in psnr:
        total += sec.get(step, 0.0) * (step - last)
        last = step
        out.append((total, step, value))
    return out


def peer_curve(peer: str):
    """[(seconds since its first logged step, step, training PSNR)]."""
    paths = sorted(glob.glob(os.path.join(peer, "events.out.tfevents.*")))
    if not paths:
        return []
    return _scalars(paths[-1], PEER_PSNR)


def main(argv) -> None:
    ours = json.load(open(os.path.join(FLAGS.run, "metrics.json")))
    config = json.load(open(os.path.join(FLAGS.run, "config.json")))
    peer = json.load(open(os.path.join(FLAGS.peer, "nerfacto.json")))
    theirs_npz = np.load(os.path.join(FLAGS.peer, "patches.npz"))
    mine_pred, photo = our_patches(FLAGS.run)
    frames = json.load(open(os.path.join(FLAGS.data, "transforms.json")))["frames"]
    held_out = [os.path.basename(p) for p in sorted(f["file_path"] for f in frames)][::8]
    if [str(n) for n in theirs_npz["names"]] != held_out:
        raise SystemExit(f"nerfacto held out {list(theirs_npz['names'])}, ours {held_out}: "
                         "not the same photos")
    ours_patch, peer_patch = patch_scores(mine_pred, photo), patch_scores(
        theirs_npz["rgb"], photo)
    mine, theirs = our_curve(FLAGS.run), peer_curve(FLAGS.peer)
    # nerfacto's clock from its first logged step: start-up (imports, reading the photos)
    # before it is not training time
    startup = (theirs[0][0] - peer["started"]) if theirs else float("nan")
    theirs = [(w - theirs[0][0], s, v) for w, s, v in theirs]
    report = {
        "command": commands.command("experiments.capture_peer", sys.argv[1:]),
        "made_by": [
            f"make train SCENE=custom DATA_DIR={FLAGS.data} BUDGET=15m "
            f"ARGS=--run_dir={FLAGS.run}",
            f"make eval SCENE=custom DATA_DIR={FLAGS.data} ARGS=--run_dir={FLAGS.run}",
            f"experiments/peers/nerfacto.sh {FLAGS.data} <peer dir> "
            f"{peer.get('budget_seconds', 900)}"],
        "ours": {"method": config.get("render", {}).get("method"), "step": ours["step"],
                 "patches": ours_patch,
                 "whole_photos": {"psnr": ours["psnr"], "ssim": ours["ssim"],
                                  "lpips_alex": ours.get("lpips_alex"),
                                  "lpips_vgg": ours.get("lpips_vgg")},
                 "views": ours["num_images"], "size": ours.get("size"),
                 "machine": config.get("device", "")},
        "nerfacto": {"step": int(theirs_npz["step"]), "patches": peer_patch,
                     "photos": [str(n) for n in theirs_npz["names"]],
                     "wall_seconds": peer["wall_seconds"],
                     "startup_seconds": startup,
                     "training_seconds": peer["wall_seconds"] - startup,
                     "cpu": peer["cpu"], "command": peer["command"]},
        "curves": {"ours": mine, "nerfacto": theirs},
    }
    o, n = report["ours"], report["nerfacto"]
    lines = [f"# {os.path.basename(os.path.normpath(FLAGS.run))}: ours against nerfacto at "
             "equal training time", "", "Made by:", ""]
    lines += [f"    {c}" for c in report["made_by"]] + ["", "Collated by:", "",
                                                         f"    {report['command']}", ""]
    op, np_, ow = o["patches"], n["patches"], o["whole_photos"]
    lines += ["| method | steps | PSNR | SSIM | LPIPS (Alex) |", "|---|---|---|---|---|",
              f"| ours ({o['method']}), the patches | {o['step']} | {op['psnr']:.2f} | "
              f"{op['ssim']:.3f} | {op['lpips_alex']:.3f} |",
              f"| nerfacto (torch, CPU), the patches | {n['step']} | {np_['psnr']:.2f} | "
              f"{np_['ssim']:.3f} | {np_['lpips_alex']:.3f} |",
              f"| ours, the whole photos (make eval) | {o['step']} | {ow['psnr']:.2f} | "
              f"{ow['ssim']:.3f} | {ow['lpips_alex']:.3f} |", "",
              f"The patches: four 64x64 of each of the {o['views']} held-out photos "
              "(every 8th by file name; experiments/peers/patches.py), the same pixels for "
              f"both, scored here against the photos at {o['size']}; "
              f"ours on {o['machine']}; nerfacto on {n['cpu']}, {n['wall_seconds']} s of "
              f"wall clock for ns-train, of which {n['startup_seconds']:.0f} s before its "
              f"first logged step ({n['training_seconds']:.0f} s training).", "",
              "curve.png: each one's PSNR on its training batches against training time."]
    commands.write_result(FLAGS.out, "peer", report, lines)
    _plot(mine, theirs, os.path.join(FLAGS.out, "curve.png"))


def _plot(mine, theirs, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for rows, label in ((mine, "ours (cheaper_prop, contracted)"), (theirs, "nerfacto")):
        if rows:
            ax.plot([r[0] / 60 for r in rows], [r[2] for r in rows], label=label)
    ax.set_xlabel("training minutes")
    ax.set_ylabel("PSNR on training batches (dB)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    app.run(main)
