"""experiments/roofline.py at a toy size, so that the command docs/roofline.md gives keeps
running (it broke silently once: the step's StepStats read as a dict)."""
import json
import subprocess
import sys

import pytest

from conftest import ROOT


@pytest.mark.slow
@pytest.mark.heavy
def test_the_roofline_runs_end_to_end_and_writes_its_tables(tmp_path):
    out = tmp_path / "roofline"
    cmd = [sys.executable, "-m", "experiments.roofline", "--scene=embedded",
           f"--data_dir={tmp_path / 'scene'}", "--warm=66", "--repeats=2", "--batch_size=64",
           "--kernels=tf", "--extra=procedural_size=16,hash_log2_size=10,hash_levels=4,hash_xla=false",
           f"--out={out}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "roofline.json").read_text())
    (result,) = report["results"]
    assert result["kernel"] == "tf" and result["points"] > 0
    parts = result["parts"]
    for part in ("march", "encoding_fwd", "encoding_bwd", "mlp_fwd_bwd", "adam", "train_step"):
        assert parts[part]["seconds"] > 0, part
    assert report["ceilings"]["copy_bytes_per_s"] > 0
    md = (out / "roofline.md").read_text()
    assert "| train_step |" in md and report["command"] in md
    assert str(tmp_path) not in report["command"]  # portable: $TMPDIR/...
