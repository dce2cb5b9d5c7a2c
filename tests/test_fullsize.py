"""`make train SCENE=drums` at the NeRF synthetic release's real size (800x800, 100 train,
100 val and 200 test images): bounded memory, progress lines, a final render that fits.

drums is not available here; its layout is lego's, so the scene is lego_200 upscaled 4x
into a temporary folder (never committed). CI trains the default method; set
CHEAPER_NERF_FULLSIZE=1 to run every method with the final views make train renders by
default (the README's figures).
"""

import json
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import FERN, ROOT, SHARED_DATA, shared_scene

LEGO_200 = os.path.join(SHARED_DATA, "nerf_synthetic", "lego_200")
ALL = os.environ.get("CHEAPER_NERF_FULLSIZE") == "1"
# make train SCENE=drums's own method (its flagfile names none: the Makefile's
# cheaper_hash); vanilla's 8x256 network at 800x800 took 19 minutes of the AVX2 EPYC here
METHODS = ["vanilla", "cheaper", "cheaper_occ", "cheaper_hash"] if ALL else ["cheaper_hash"]
PEAK_LIMIT_GB = 3.0


def upscale_blender(src: str, dst: str, factor: int) -> str:
    """A copy of a Blender-layout scene with every image upscaled by factor (pixel
    repetition; fast PNG compression)."""
    from PIL import Image

    os.makedirs(dst, exist_ok=True)
    for split in ("train", "val", "test"):
        with open(os.path.join(src, f"transforms_{split}.json")) as f:
            meta = json.load(f)
        for frame in meta["frames"]:
            rel = frame["file_path"] + ("" if frame["file_path"].endswith(".png") else ".png")
            img = np.asarray(Image.open(os.path.join(src, rel)))
            big = np.repeat(np.repeat(img, factor, 0), factor, 1)
            out = os.path.join(dst, rel)
            os.makedirs(os.path.dirname(out), exist_ok=True)
            Image.fromarray(big).save(out, compress_level=1)
        with open(os.path.join(dst, f"transforms_{split}.json"), "w") as f:
            json.dump(meta, f)
    return dst


@pytest.fixture(scope="module")
def drums_800(tmp_path_factory):
    src = shared_scene(LEGO_200)
    return upscale_blender(src, str(tmp_path_factory.mktemp("drums800")), 4)


# runs a command and reports the peak RSS of the largest process under it (a fresh
# process: no earlier child counts)
PEAK = ("import resource, subprocess, sys; rc = subprocess.run(sys.argv[1:]).returncode; "
        "print('peak_kb', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
        "file=sys.stderr); sys.exit(rc)")


def run_measured(cmd, **kw):
    """Run cmd to the end: (completed process, wall seconds, peak RSS in GB)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", PEAK, *cmd], capture_output=True,
                          text=True, **kw)
    wall = time.perf_counter() - t0
    peak = re.findall(r"peak_kb (\d+)", proc.stderr)
    return proc, wall, int(peak[-1]) / 1e6 if peak else float("nan")


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.parametrize("method", METHODS)
def test_make_train_drums_at_800(drums_800, tmp_path, method):
    run_dir = tmp_path / "run"
    args = f"--max_steps=20 --run_dir={run_dir}" + ("" if ALL else " --eval_max_images=1")
    proc, wall, peak = run_measured(
        ["make", "-s", "train", "SCENE=drums", f"METHOD={method}", f"DATA_DIR={drums_800}",
         f"ARGS={args}"], cwd=ROOT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "800x800" in out and "step 20/20" in out
    from PIL import Image

    views = sorted(os.listdir(run_dir / "final_views"))
    assert "000_rgb.png" in views
    if method == "cheaper_hash" and not ALL:
        # one 800x800 view in well under make train's 120-s allowance (29 s on the AVX2
        # EPYC): scored at full size, make eval's figure
        assert re.search(r"held-out test views: PSNR [\d.]+ dB, SSIM [\d.]+ over 1 views "
                         r"at full size \(800x800\)", out), out[-2000:]
        assert Image.open(run_dir / "final_views" / "000_rgb.png").size == (800, 800)
    else:
        # scoring at full size would take too long here: the views for a person are a
        # preview at 200x200 on a CPU, a line per view and no PSNR (a preview is not a
        # score)
        assert re.search(r"rendering \d+ test views \(a preview, not a score\) at 200x200 "
                         r"\(\d+ rays", out), out[-2000:]
        assert re.search(r"test preview 1/\d+: ", out), out[-2000:]
        assert "held-out test views: PSNR" not in out and "make eval prints the PSNR" in out
        assert Image.open(run_dir / "final_views" / "000_rgb.png").size == (200, 200)
    print(f"\n{method}: make train at 800x800, 20 steps: {wall:.0f} s wall, peak RSS "
          f"{peak:.2f} GB")
    assert peak < PEAK_LIMIT_GB, f"peak RSS {peak:.2f} GB"


@pytest.mark.slow
@pytest.mark.skipif(not ALL, reason="set CHEAPER_NERF_FULLSIZE=1 (writes 20 photos of "
                    "4032x3024 and trains on them)")
def test_make_train_fern_at_its_photos_full_size(tmp_path):
    """LLFF at the photos' own size (--llff_factor=1): fern's images_8 upscaled to the
    4032x3024 its poses_bounds.npy describes."""
    from PIL import Image

    fern = shared_scene(FERN)
    root = tmp_path / "fern_full"
    (root / "images").mkdir(parents=True)
    shutil.copy(os.path.join(fern, "poses_bounds.npy"), root / "poses_bounds.npy")
    for name in sorted(os.listdir(os.path.join(fern, "images_8"))):
        img = Image.open(os.path.join(fern, "images_8", name)).convert("RGB")
        img.resize((4032, 3024), Image.BICUBIC).save(
            root / "images" / (os.path.splitext(name)[0] + ".png"), compress_level=1)
    run_dir = tmp_path / "run"
    proc, wall, peak = run_measured(
        ["make", "-s", "train", "SCENE=fern", f"DATA_DIR={root}",
         f"ARGS=--llff_factor=1 --max_steps=20 --run_dir={run_dir}"], cwd=ROOT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "3024x4032" in out and "step 20/20" in out
    assert re.search(r"rendering \d+ test views \(a preview, not a score\) at 144x192 "
                     r"\(\d+ rays", out), out[-2000:]
    print(f"\nfern at 4032x3024 (--llff_factor=1), 20 steps: {wall:.0f} s wall, peak RSS "
          f"{peak:.2f} GB")
    assert peak < PEAK_LIMIT_GB, f"peak RSS {peak:.2f} GB"
