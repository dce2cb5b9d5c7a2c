"""The budget benchmark: its schedule, convergence rule, analysis, resume bookkeeping, and
the whole pipeline killed between rounds and started again."""

import json
import signal
import subprocess
import sys

import pytest

from cheaper_nerf_tf.errors import UserError
from conftest import ROOT
from experiments.bench import bookkeeping, budget, curves, report_budget


@pytest.mark.parametrize("text,seconds", [("15m", 900), ("900s", 900), ("900", 900),
                                          ("1.5h", 5400), (" 2M ", 120)])
def test_budget_strings(text, seconds):
    assert budget.parse_budget(text) == seconds


@pytest.mark.parametrize("text", ["", "m", "fifteen", "-5m", "0", "nan", "inf"])
def test_bad_budget_is_one_user_error(text):
    with pytest.raises(UserError, match="--budget=.*is not a time"):
        budget.parse_budget(text)


def test_eval_times_are_log_spaced_from_the_first_minute_to_the_budget():
    t = budget.eval_times(900, 10)
    assert len(t) == 10 and t[0] == pytest.approx(60) and t[-1] == pytest.approx(900)
    ratios = [b / a for a, b in zip(t, t[1:])]
    assert max(ratios) == pytest.approx(min(ratios))
    short = budget.eval_times(40, 8)  # under 8 minutes: from budget / 8
    assert short[0] == pytest.approx(5) and short[-1] == pytest.approx(40)


def curve(points):
    return [{"step": 10 * i, "seconds": s, "psnr": p, "ssim": 0.5, "lpips_vgg": 0.5,
             "mlp_points": 100.0} for i, (s, p) in enumerate(points, 1)]


def test_convergence_needs_a_flat_last_quarter_and_enough_points():
    rising = curve([(10, 15), (20, 17), (40, 19), (80, 20.5)])
    assert not budget.has_converged(rising, 0.1)
    flat = curve([(10, 15), (20, 17), (40, 19), (60, 19.02), (80, 19.05)])
    assert budget.has_converged(flat, 0.1)
    assert not budget.has_converged(flat, 0.0)  # 0: never
    assert not budget.has_converged(flat[:3], 0.1)  # too early to say
    # one flat stretch is not convergence: the evaluation before must be flat too
    once = curve([(10, 15), (20, 17), (40, 19), (80, 19.05)])
    assert not budget.has_converged(once, 0.1)
    # the comparison is with the latest evaluation at or before 3/4 of the time
    late = curve([(10, 15), (20, 17), (40, 18.99), (55, 19), (80, 19.05)])
    assert budget.has_converged(late, 0.1)
    close = curve([(10, 15), (20, 17), (45, 18.0), (61, 19.0), (80, 19.05)])
    assert not budget.has_converged(close, 0.1)  # 61 > 60: compared with 18 dB at 45 s


def run(method, points, stop="budget"):
    c = curve(points)
    return {"method": method, "curve": c, "final": {k: c[-1][k] for k in
                                                    ("psnr", "ssim", "lpips_vgg")},
            "converged": stop == "converged", "train_seconds": c[-1]["seconds"]}


def test_analysis_time_to_quality_envelope_and_the_paper_comparison():
    runs = [run("vanilla", [(10, 12), (100, 20), (1000, 26)]),
            run("cheaper_occ", [(10, 16), (100, 23), (1000, 24)])]
    out = curves.analyse(runs, 1000, [10, 100, 1000], [20, 24, 26, 30])
    assert out["time_to_psnr"]["vanilla"] == {"20": 100, "24": 1000, "26": 1000, "30": None}
    assert out["time_to_psnr"]["cheaper_occ"] == {"20": 100, "24": 1000, "26": None,
                                                  "30": None}
    assert [(e["seconds"], e["method"], e["psnr"]) for e in out["envelope"]] == [
        (10, "cheaper_occ", 16), (100, "cheaper_occ", 23), (1000, "vanilla", 26)]
    q = out["paper_comparison"]["cheaper_occ"]
    assert q["equal_psnr_db"] == 24 and q["seconds"] == 1000 and q["vanilla_seconds"] == 1000
    assert q["psnr_delta_db"] == pytest.approx(-2.0) and q["equal_seconds"] == 1000
    # a run that stopped early (converged) is compared at its own end time
    runs[1] = run("cheaper_occ", [(10, 16), (100, 23)], stop="converged")
    q = curves.analyse(runs, 1000, [10, 100, 1000], [20])["paper_comparison"]["cheaper_occ"]
    assert q["equal_seconds"] == 100 and q["psnr_delta_db"] == pytest.approx(3.0)
    assert q["equal_psnr_db"] == 23 and q["seconds"] == 100 and q["vanilla_seconds"] == 1000
    assert q["time_ratio"] == pytest.approx(0.1)


def test_value_at_takes_a_round_that_overshot_its_time_by_one_step():
    c = curve([(10, 15), (20.1, 17)])
    assert curves.value_at(c, 20) == 17 and curves.value_at(c, 19) == 15
    assert curves.value_at(c, 5) is None


class FakeTrainer:
    def __init__(self, step):
        self.step = step

    def restore(self):
        return self.step


def recorded_run(step=300, seconds=30.0):
    r = {"method": "m", "step": step, "train_seconds": seconds, "seconds_estimated": 0.0,
         "curve": curve([(10, 15), (20, 16), (30, 17)]), "eval_rounds": [0, 1, 2],
         "done": [0, 1, 2], "rounds": [{"steps": 100, "seconds": 10.0, "mlp_points": 1e3}] * 3,
         "stop": None}
    for p, s in zip(r["curve"], (100, 200, 300)):
        p["step"] = s
    return r


def test_reconcile_charges_steps_the_progress_file_did_not_record():
    r = recorded_run()
    bookkeeping.reconcile(FakeTrainer(350), r, lambda s: None)  # Ctrl-C saved 50 steps more
    assert r["step"] == 350 and r["train_seconds"] == pytest.approx(35.0)
    assert r["seconds_estimated"] == pytest.approx(5.0) and len(r["curve"]) == 3
    # the charged stretch is a round of its own: the rounds add up to the time, and the
    # report's rates leave it out
    assert sum(x["seconds"] for x in r["rounds"]) == pytest.approx(35.0)
    assert r["rounds"][-1]["estimated"] and r["rounds"][-1]["steps"] == 50
    assert [t for t, _, _ in report_budget.round_rates(r)] == pytest.approx([10, 20, 30])
    r = recorded_run()
    bookkeeping.reconcile(FakeTrainer(200), r, lambda s: None)  # an older checkpoint survived
    assert r["step"] == 200 and r["train_seconds"] == pytest.approx(20.0)
    assert [p["step"] for p in r["curve"]] == [100, 200] and r["done"] == [0, 1]
    r = recorded_run()
    bookkeeping.reconcile(FakeTrainer(0), r, lambda s: None)  # no checkpoint left
    assert r["step"] == 0 and r["train_seconds"] == 0 and r["curve"] == []
    r = recorded_run()
    bookkeeping.reconcile(FakeTrainer(300), r, lambda s: None)
    assert r == recorded_run()


def test_progress_of_other_settings_is_refused_in_one_line(tmp_path):
    p = bookkeeping.Progress(str(tmp_path), {"budget_seconds": 60}, ["vanilla"], print)
    p.save()
    again = bookkeeping.Progress(str(tmp_path), {"budget_seconds": 60}, ["vanilla"], print)
    assert again.runs == p.runs
    with pytest.raises(UserError, match=r"other settings \(budget_seconds\).*--fresh"):
        bookkeeping.Progress(str(tmp_path), {"budget_seconds": 90}, ["vanilla"], print)
    (tmp_path / bookkeeping.PROGRESS).write_text("{not json")
    with pytest.raises(UserError, match="cannot be read.*--fresh"):
        bookkeeping.Progress(str(tmp_path), {"budget_seconds": 60}, ["vanilla"], print)


def test_a_larger_budget_extends_a_fixed_schedule_and_nothing_else_does(tmp_path):
    old = {"scene": "lego", "budget_seconds": 60.0, "eval_times": [7.5, 21.2, 60.0]}
    p = bookkeeping.Progress(str(tmp_path), old, ["a", "b"], print)
    p.runs["a"]["stop"], p.runs["b"]["stop"] = "budget", "converged"
    p.save()
    grown = {**old, "budget_seconds": 90.0, "eval_times": budget.eval_times(90.0, 3)}
    again = bookkeeping.Progress(str(tmp_path), grown, ["a", "b"], print)
    assert again.settings["eval_times"] == [7.5, 21.2, 60.0, 90.0]
    assert again.runs["a"]["stop"] is None and again.runs["b"]["stop"] == "converged"
    assert bookkeeping.extended_schedule(old, {**grown, "budget_seconds": 30.0}) is None
    assert bookkeeping.extended_schedule(old, {**grown, "scene": "fern"}) is None
    assert bookkeeping.extended_schedule({"budget_seconds": 60}, {"budget_seconds": 90}) is None


def bench_cmd(out, runs):
    return [sys.executable, "-m", "experiments.benchmark", "--quick", "--budget=12s",
            f"--out_dir={out}", f"--run_root={runs}", "--memory_probe_steps=0"]


@pytest.mark.slow
@pytest.mark.heavy
def test_budget_benchmark_killed_between_rounds_resumes_and_reports(tmp_path):
    out, runs = tmp_path / "bench", tmp_path / "runs"
    # kill -9 once five evaluations are written (the progress file is saved after each)
    proc = subprocess.Popen(bench_cmd(out, runs), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    evals = 0
    for line in proc.stdout:
        evals += "test PSNR" in line
        if evals == 5:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert evals == 5 and not (out / "benchmark.json").exists()
    before = json.loads((runs / bookkeeping.PROGRESS).read_text())["runs"]
    kept = {m: r["curve"] for m, r in before.items()}
    assert sum(len(c) for c in kept.values()) >= 4

    done = subprocess.run(bench_cmd(out, runs), cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "resuming the benchmark" in done.stdout
    report = json.loads((out / "benchmark.json").read_text())
    assert {"budget_seconds", "time_to_psnr", "envelope", "paper_comparison", "runs",
            "ratios"} <= set(report) and report["budget_seconds"] == 12
    assert [r["method"] for r in report["runs"]] == ["vanilla", "cheaper", "cheaper_occ",
                                                     "cheaper_hash"]
    for r in report["runs"]:
        c = r["curve"]
        # the evaluations made before the kill are kept as they were
        assert c[:len(kept[r["method"]])] == kept[r["method"]]
        # a loaded machine may spend the first rounds in the step's tracing
        assert len(c) >= 2 and all(a["seconds"] < b["seconds"] and a["step"] < b["step"]
                                   for a, b in zip(c, c[1:]))
        for p in c:
            assert set(p) == {"step", "seconds", "psnr", "ssim", "lpips_vgg", "mlp_points"}
        assert r["converged"] in (True, False) and r["stop"] in ("converged", "budget")
        if not r["converged"]:
            assert r["train_seconds"] >= 12
        assert set(report["time_to_psnr"][r["method"]]) == {
            "18", "20", "22", "24", "26", "28", "30", "32"}
    assert sum(len(r["curve"]) for r in report["runs"]) >= 10
    md = (out / "benchmark.md").read_text()
    for part in ("error_vs_time.png", "Time to quality", "Best method at each time",
                 "The paper's comparison", "Final quality", report["command"]):
        assert part in md
    for name in ("error_vs_time.png", "samples.png"):
        assert (out / name).stat().st_size > 0
    # everything is done: the same command only writes the report again
    again = subprocess.run(bench_cmd(out, runs), cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0 and "test PSNR" not in again.stdout
    rewritten = json.loads((out / "benchmark.json").read_text())["runs"]
    for a, b in zip(rewritten, report["runs"]):
        a.pop("peak_memory_mb"), b.pop("peak_memory_mb")  # NaN: not probed
        assert a == b
    # a stop is derived from the curve: one recorded by an older, looser rule is undone
    progress = json.loads((runs / bookkeeping.PROGRESS).read_text())
    name = next(m for m, r in progress["runs"].items()
                if not budget.has_converged(r["curve"], 0.1))
    progress["runs"][name]["stop"] = "converged"
    (runs / bookkeeping.PROGRESS).write_text(json.dumps(progress))
    undone = subprocess.run(bench_cmd(out, runs), cwd=ROOT, capture_output=True, text=True,
                            timeout=300)
    assert undone.returncode == 0 and f"[{name}] was stopped as converged" in undone.stdout
    after = {r["method"]: r for r in json.loads((out / "benchmark.json").read_text())["runs"]}
    assert not after[name]["converged"]


def test_variants_are_further_runs_with_their_own_flags():
    from experiments.bench.configs import Settings, parse_variant, run_overrides

    v = parse_variant("occ_march:cheaper_occ:render_step=-1:--points_per_ray=8")
    assert v == ("occ_march", "cheaper_occ", ("--render_step=-1", "--points_per_ray=8"))
    s = Settings(scene="embedded", data_dir="", budget_seconds=60, variants=(v,))
    flags = run_overrides(s, "/tmp/x", "occ_march")
    assert "--method=cheaper_occ" in flags and flags[-2:] == list(v[2])
    assert "--run_dir=/tmp/x/occ_march" in flags
    assert "--render_step=-1" not in run_overrides(s, "/tmp/x", "cheaper_occ")
    for bad in ("nolabel", "x:nomethod", "vanilla:cheaper", "x:cheaper:flag"):
        with pytest.raises(UserError, match="--variant="):
            parse_variant(bad)



def test_the_budget_schedule_is_make_trains_and_its_budget_cannot_grow():
    from experiments.bench.configs import Settings, run_overrides

    s = Settings(scene="embedded", data_dir="", budget_seconds=90.0, schedule="budget")
    assert "--max_seconds=90.0" in run_overrides(s, "/tmp/x", "cheaper_hash")
    constant = Settings(scene="embedded", data_dir="", budget_seconds=90.0)
    assert not any(f.startswith("--max_seconds") for f in run_overrides(constant, "/tmp/x",
                                                                         "cheaper_hash"))
    old = {"scene": "lego", "budget_seconds": 60.0, "eval_times": [7.5, 60.0],
           "schedule": "budget"}
    grown = {**old, "budget_seconds": 90.0, "eval_times": [7.5, 90.0]}
    assert bookkeeping.extended_schedule(old, grown) is None
