"""--parallel: the budget mode's runs in their own processes, each on its own core."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cheaper_nerf_tf.errors import UserError
from conftest import ROOT
from experiments.bench import bookkeeping, parallel


def test_cores_are_assigned_in_order_and_shared_round_robin():
    assert parallel.assign_cores(["a", "b"], [3, 5]) == {"a": 3, "b": 5}
    assert parallel.assign_cores(["a", "b", "c"], [0, 1]) == {"a": 0, "b": 1, "c": 0}
    with pytest.raises(UserError, match="no core"):
        parallel.assign_cores(["a"], [])


def test_a_child_runs_the_same_benchmark_for_its_run_alone():
    argv = ["--converge", "--parallel", "--extra=batch_size=256", "--shard=x", "--fresh"]
    assert parallel.child_argv(argv, "h_vanilla_occ") == [
        "--converge", "--extra=batch_size=256", "--shard=h_vanilla_occ"]


def test_processes_that_own_one_run_each_keep_each_others_records(tmp_path):
    settings = {"scene": "lego"}
    log = lambda s: None  # noqa: E731
    first = bookkeeping.Progress(str(tmp_path), settings, ["a", "b"], log, owned=["a"])
    second = bookkeeping.Progress(str(tmp_path), settings, ["a", "b"], log, owned=["b"])
    first.runs["a"]["step"] = 10
    first.save()
    second.runs["b"]["step"] = 20  # its copy of "a" is stale (step 0): not written back
    second.save()
    first.runs["a"]["step"] = 30
    first.runs["b"]["step"] = -1  # not first's to write
    first.save()
    saved = json.loads((tmp_path / bookkeeping.PROGRESS).read_text())
    assert {m: r["step"] for m, r in saved["runs"].items()} == {"a": 30, "b": 20}
    assert saved["settings"] == settings
    # a process that owns every run (no --parallel) writes what it holds
    whole = bookkeeping.Progress(str(tmp_path), settings, ["a", "b"], log)
    whole.runs["b"]["step"] = 21
    whole.save()
    saved = json.loads((tmp_path / bookkeeping.PROGRESS).read_text())
    assert {m: r["step"] for m, r in saved["runs"].items()} == {"a": 30, "b": 21}


def bench(out, runs, *more):
    return [sys.executable, "-m", "experiments.benchmark", "--quick", "--budget=8s",
            "--methods=vanilla,cheaper", f"--out_dir={out}", f"--run_root={runs}",
            "--memory_probe_steps=0", *more]


def test_parallel_outside_the_budget_mode_is_one_user_error(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.benchmark", "--quick", "--parallel",
         f"--out_dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("error: --parallel runs the budget")


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.alone
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_runs_side_by_side_stop_together_resume_and_report_as_one_process_does(tmp_path):
    out, runs = tmp_path / "bench", tmp_path / "runs"
    proc = subprocess.Popen(bench(out, runs, "--parallel"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    pids, evals = {}, set()
    for line in proc.stdout:
        if line.startswith("--parallel:") and " is pid " in line:
            run, pid = line.split()[1], int(line.split()[-1])
            pids[run] = pid
        if "test PSNR" in line:
            evals.add(line.split("]")[0].strip("["))
        if evals == {"vanilla", "cheaper"}:
            proc.send_signal(signal.SIGTERM)  # a scheduler's stop, to the parent alone
            break
    rest = proc.communicate(timeout=120)[0]
    assert proc.returncode == 130, rest[-2000:]
    assert "interrupted" in rest
    # each child was on a core of its own, and each saved its run
    assert set(pids) == {"vanilla", "cheaper"}
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    saved = json.loads((runs / bookkeeping.PROGRESS).read_text())["runs"]
    assert all(saved[m]["curve"] for m in ("vanilla", "cheaper"))
    assert not (out / "benchmark.json").exists()

    t0 = time.perf_counter()
    done = subprocess.run(bench(out, runs, "--parallel"), cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "resuming the benchmark" in done.stdout
    report = json.loads((out / "benchmark.json").read_text())
    assert report["wall_seconds"] <= time.perf_counter() - t0
    after = json.loads((runs / bookkeeping.PROGRESS).read_text())["runs"]
    for r in report["runs"]:
        m = r["method"]
        # the evaluations before the stop are kept; the children's records are the report's
        assert r["curve"][:len(saved[m]["curve"])] == saved[m]["curve"]
        assert r["curve"] == after[m]["curve"] and r["stop"] in ("converged", "budget")
        assert r["train_seconds"] >= 8 or r["converged"]
    # everything done: one process (no --parallel) reads the same runs and trains nothing
    again = subprocess.run(bench(out, runs), cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0 and "test PSNR" not in again.stdout
