"""experiments/bench/interim.py: an unfinished study's curves from its progress.json."""
import json
import subprocess
import sys

from conftest import ROOT


def test_interim_writes_the_curves_so_far(tmp_path):
    curve = [{"step": s, "seconds": t, "psnr": p, "ssim": 0.5, "lpips_vgg": 0.3,
              "mlp_points": 100.0} for s, t, p in ((10, 60.0, 18.0), (30, 120.0, 21.5))]
    runs = {m: {"method": m, "step": 30, "train_seconds": 125.0, "stop": None, "curve": curve}
            for m in ("a", "b")}
    root = tmp_path / "study"
    root.mkdir()
    (root / "progress.json").write_text(json.dumps({"settings": {"seed": 0}, "runs": runs}))
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "experiments.bench.interim",
                           f"--run_root={root}", f"--out={out}", "--resume=make again"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    md = (out / "interim.md").read_text()
    assert "## a: step 30, 125 s of training" in md and "| 30 | 120 | 21.50 |" in md
    assert "make again" in md and (out / "curves.png").stat().st_size > 1000
    report = json.loads((out / "interim.json").read_text())
    assert report["runs"]["b"]["curve"][-1]["psnr"] == 21.5
    assert str(tmp_path) not in report["command"]
