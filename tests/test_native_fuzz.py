"""The C++ ops fuzzed (tests/native_fuzz.py), each op in its own process: a crash fails
the test with the case that caused it. Also: one thread and every thread give identical
results."""
import os
import subprocess
import sys

import numpy as np
import pytest

from cheaper_nerf_tf import native

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "native_fuzz.py")
needs_native = pytest.mark.skipif(not native.available(),
                                  reason=f"C++ ops unavailable: {native.why_not()}")


def run_worker(*args, env=None, timeout=600):
    done = subprocess.run([sys.executable, WORKER, *args], capture_output=True, text=True,
                          cwd=ROOT, env={**os.environ, **(env or {})}, timeout=timeout)
    cases = [line for line in done.stdout.splitlines() if line.startswith("case:")]
    return done, cases[-1] if cases else "(before the first case)"


@needs_native
# march's fuzz (its TF reference marches every candidate) is over 20 s on one core of
# the slowest CPU kind met: the heavy tier runs it
@pytest.mark.parametrize("op", ["encode", "encode_grad",
                                pytest.param("march", marks=pytest.mark.heavy), "composite",
                                "mlp", "field_head", "edges"])
def test_the_op_refuses_bad_input_or_equals_its_reference(op):
    done, last = run_worker(op)
    assert done.returncode == 0, (
        f"{op} fuzz exited {done.returncode} at {last}\n{done.stdout[-3000:]}"
        f"\n{done.stderr[-3000:]}")
    assert "all cases held" in done.stdout


@needs_native
def test_one_thread_and_every_thread_give_identical_results(tmp_path):
    outs = []
    for threads in ("1", "0"):  # 0: TensorFlow's default, every core
        path = str(tmp_path / f"t{threads}.npz")
        done, last = run_worker("threads", path, threads)
        assert done.returncode == 0, f"exited {done.returncode} at {last}: {done.stderr[-2000:]}"
        outs.append(np.load(path))
    for name in outs[0].files:
        np.testing.assert_array_equal(outs[0][name], outs[1][name], err_msg=name)
