"""tf.distribute: a mirrored step over two logical CPUs equals a single-device step."""

import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.parametrize("method", ["vanilla", "cheaper", "cheaper_occ", "cheaper_hash"])
def test_mirrored_step_equals_single_device_step(method):
    script = os.path.join(ROOT, "tests", "mirrored_check.py")
    proc = subprocess.run([sys.executable, script, method], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["replicas"] == 2
    assert res["init_diff"] == 0.0
    assert res["loss_mirrored"] == pytest.approx(res["loss_default"], rel=1e-6)
    assert res["update_size"] > 1e-5  # the step did change the weights
    assert res["weight_diff"] < 1e-6
    assert res["train_steps"] == 3 and res["train_loss"] > 0 and res["checkpoint"]
    assert res["grid_refreshes"] == (3 if method in ("cheaper_occ", "cheaper_hash") else None)
