"""make benchmark-quick: the benchmark pipeline end to end, checked for files and schema."""

import json
import os
import re
import subprocess
import sys

import pytest

from conftest import ROOT


@pytest.mark.slow
@pytest.mark.heavy
def test_benchmark_quick_writes_results_with_the_schema(tmp_path):
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "experiments.benchmark", "--quick", f"--out_dir={out}",
           "--memory_probe_steps=2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("benchmark.json", "benchmark.md", "error_vs_time.png", "samples.png",
                 "render_error_vs_time.png"):
        assert (out / name).is_file() and os.path.getsize(out / name) > 0, name
    report = json.loads((out / "benchmark.json").read_text())
    assert {"scene", "device", "tensorflow", "command", "config", "runs", "ratios",
            "render_study"} <= set(report)
    assert [r["method"] for r in report["runs"]] == ["vanilla", "cheaper", "vanilla_equal_cost",
                                                     "cheaper_occ"]
    for run in report["runs"]:
        assert {"steps", "train_seconds", "seconds_per_step", "mlp_points_per_step",
                "composited_fraction", "peak_memory_mb", "final", "curve"} <= set(run)
        assert set(run["final"]) == {"psnr", "ssim", "lpips_vgg"}
        assert [p["step"] for p in run["curve"]] == [10, 20]
        for point in run["curve"]:
            assert set(point) == {"step", "seconds", "psnr", "ssim", "lpips_vgg", "mlp_points"}
        assert run["curve"][0]["seconds"] <= run["curve"][1]["seconds"] == run["train_seconds"]
        assert 0 < run["composited_fraction"] <= 1 and run["peak_memory_mb"] > 0
    v, c, e, o = report["runs"]
    assert c["mlp_points_per_step"] == v["mlp_points_per_step"] / 4 == e["mlp_points_per_step"]
    # the grid (refreshed from step 5 on) prunes pooled points before the MLP
    assert o["mlp_points_per_step"] < c["mlp_points_per_step"] and o["grid_points_per_step"] > 0
    assert 0 < o["occupied_fraction"] <= 1 and v["occupied_fraction"] is None
    assert set(report["ratios_by_method"]) == {"cheaper", "vanilla_equal_cost", "cheaper_occ"}
    assert report["ratios_by_method"]["cheaper"] == report["ratios"]
    assert set(report["ratios"]) == {"baseline", "seconds_per_step", "train_seconds", "psnr_delta_db",
                                     "seconds_to_vanilla_final_psnr"}
    assert report["ratios"]["psnr_delta_db"] == pytest.approx(
        c["final"]["psnr"] - v["final"]["psnr"])
    study = report["render_study"]["results"]
    assert {(r["n_samples"], r["pool_factor"]) for r in study} == {(16, 1), (16, 4), (32, 1),
                                                                  (32, 4)}
    # more samples, less quadrature error (vanilla path)
    err = {r["n_samples"]: r["rgb_mean_abs_error"] for r in study if r["pool_factor"] == 1}
    assert err[32] < err[16]
    assert "python -m experiments.benchmark" in report["command"]
    md = (out / "benchmark.md").read_text()
    assert "vanilla_equal_cost" in md and report["command"] in md
    assert "cheaper_occ against vanilla NeRF" in md


def test_a_recorded_command_names_no_folder_of_the_machine_that_ran_it(monkeypatch):
    import tempfile

    from experiments.bench.commands import command, portable_arg, portable_path

    # a temporary folder that holds no part of this checkout, wherever it was cloned
    monkeypatch.setattr(tempfile, "tempdir", "/scratch-tmp")
    parent = os.path.dirname(ROOT)
    line = command("experiments.benchmark", [
        f"--run_root={ROOT}/runs/x", f"--data_dir={parent}/shared/data/lego",
        "--out=/scratch-tmp/probe", f"--runs={parent}/runs/a,{parent}/runs/b",
        "--methods=a,b", "--note=two words", "--lib=/usr/lib"])
    assert line == ("python -m experiments.benchmark --run_root=runs/x "
                    "--data_dir=../shared/data/lego --out=$TMPDIR/probe "
                    "--runs=../runs/a,../runs/b --methods=a,b '--note=two words' "
                    "--lib=/usr/lib")
    # a clone inside the temporary folder: its own folders relative, the rest $TMPDIR
    clone = "/scratch-tmp/ci/main"
    assert portable_path(f"{clone}/runs/x", clone) == "runs/x"
    assert portable_path("/scratch-tmp/ci/shared/data", clone) == "../shared/data"
    assert portable_path("/scratch-tmp/other/x", clone) == "$TMPDIR/other/x"
    # a checkout whose path holds a space
    spaced = "/scratch-tmp/with space/main"
    assert portable_path(f"{spaced}/runs/x", spaced) == "runs/x"
    assert portable_arg(f"--data_dir={spaced}/../shared/d", spaced) == "--data_dir=../shared/d"


def test_no_committed_result_names_a_folder_of_the_machine_that_ran_it():
    """Every string of every results JSON file (commands, run and data folders, notes):
    no absolute path of a checkout, a home or a temporary folder."""
    machine = re.compile(r"(^|[\s=,:'\"(])/(work|root|home|tmp|Users|mnt|scratch)/")
    results = os.path.join(ROOT, "experiments", "results")
    found, strings = [], 0

    def walk(value, where):
        nonlocal strings
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{where}.{k}")
        elif isinstance(value, list):
            for i, v in enumerate(value):
                walk(v, f"{where}[{i}]")
        elif isinstance(value, str):
            strings += 1
            if machine.search(value):
                found.append(f"{where}: {value[:120]}")

    for folder, _, names in os.walk(results):
        for name in names:
            if name.endswith(".json"):
                with open(os.path.join(folder, name)) as f:
                    walk(json.load(f), os.path.relpath(os.path.join(folder, name), results))
    assert strings > 1000  # the walk reached the files' strings
    assert not found, found[:20]
