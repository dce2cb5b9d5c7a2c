"""NeRF's two passes under Cheaper-NeRF: --pool_coarse / --pool_fine pool the pass they
name, and only that one, with the explicit mean of 4 consecutive samples."""

import glob
import os

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.config import Config, ModelConfig, RenderConfig
from cheaper_nerf_tf.rendering import pipeline

S, N_IMP, R = 16, 32, 6


class Recorder:
    """A field that remembers the (unpooled) points each call hands it."""

    def __init__(self, field):
        self.field, self.calls = field, []

    @property
    def pool_factor(self):
        return self.field.pool_factor

    def __call__(self, points, viewdirs, **kw):
        self.calls.append(points.numpy())
        return self.field(points, viewdirs, **kw)


def fields(pool_coarse, pool_fine, method="cheaper"):
    model = ModelConfig(netdepth=2, netwidth=16, netdepth_fine=2, netwidth_fine=16, skips=(),
                        multires=4, multires_views=2)
    cfg = methods.resolve(Config(model=model, render=RenderConfig(
        method=method, n_samples=S, n_importance=N_IMP, pool_coarse=pool_coarse,
        pool_fine=pool_fine, perturb=False)))
    build = methods.get(method).build_field
    return cfg, Recorder(build(cfg, "coarse", "float32")), Recorder(
        build(cfg, "fine", "float32"))


def explicit_mean(points, k):
    r, s, _ = points.shape
    return points.reshape(r, s // k, k, 3).mean(2)


@pytest.mark.parametrize("pool_coarse, pool_fine", [(True, True), (True, False),
                                                    (False, True), (False, False)])
def test_each_flag_pools_the_pass_it_names_with_the_explicit_mean(pool_coarse, pool_fine):
    cfg, coarse, fine = fields(pool_coarse, pool_fine)
    kc, kf = 4 if pool_coarse else 1, 4 if pool_fine else 1
    assert (coarse.pool_factor, fine.pool_factor) == (kc, kf)
    assert (cfg.render.stage_pool_factor("coarse"), cfg.render.stage_pool_factor("fine")) == (
        kc, kf)
    rng = np.random.default_rng(0)
    o = (rng.normal(size=(R, 3)) * 0.1 + [0, 0, 3]).astype(np.float32)
    d = (rng.normal(size=(R, 3)) * 0.05 + [0, 0, -1]).astype(np.float32)
    rays = {"origins": tf.constant(o), "directions": tf.constant(d),
            "viewdirs": tf.constant(d / np.linalg.norm(d, axis=-1, keepdims=True))}
    out = pipeline.render_rays(coarse, fine, rays, 2.0, 4.0, tf.ones(3), cfg.render,
                               seed=tf.constant([3, 4]))
    (pc,), (pf,) = coarse.calls, fine.calls
    assert pc.shape == (R, S, 3) and pf.shape == (R, S + N_IMP, 3)
    # the fine pass sees all coarse samples plus the importance ones, sorted along the ray
    t = lambda p: ((p - o[:, None]) / d[:, None])[..., 2]  # noqa: E731
    tf_, tc = t(pf), t(pc)
    assert np.all(np.diff(tf_, axis=1) >= -1e-5)
    for i in range(R):
        assert np.all(np.min(np.abs(tf_[i][:, None] - tc[i][None]), 0) < 1e-4)
    for stage, p, k in (("coarse", pc, kc), ("fine", pf, kf)):
        z = getattr(out, stage).z_vals.numpy()
        assert z.shape == (R, p.shape[1] // k)
        # the composited sample p = o + d mean(z) is the explicit mean of k points ...
        np.testing.assert_allclose(o[:, None] + d[:, None] * z[..., None],
                                   explicit_mean(p, k), rtol=1e-5, atol=1e-5)
        # ... and so is the point the field's MLP is evaluated at
        field = coarse.field if stage == "coarse" else fine.field
        pooled = field.embedding(tf.constant(p), rays["viewdirs"])[0].numpy()
        np.testing.assert_allclose(pooled, explicit_mean(p, k), rtol=1e-5, atol=1e-5)
    # the importance samples follow the (pooled) coarse pass's weights: one weight per
    # coarse MLP point
    assert out.coarse.weights.shape == (R, S // kc)


def test_vanilla_pools_neither_pass_whatever_the_flags():
    cfg, coarse, fine = fields(True, True, method="vanilla")
    assert (coarse.pool_factor, fine.pool_factor) == (1, 1)


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_the_study_resumes_its_runs_and_extends_to_more_steps(tmp_path):
    from experiments.bench import steps
    from experiments.bench.configs import HIERARCHICAL, Settings

    s = Settings(scene="embedded", data_dir="", steps=2, eval_every=2, eval_images=1,
                 quick=True, variants=HIERARCHICAL[:2])
    methods = [label for label, _, _ in HIERARCHICAL[:2]]
    first = steps.compare(s, str(tmp_path), methods, lambda line: None, resumable=True)
    logs = []
    again = steps.compare(Settings(**{**s.__dict__, "steps": 4}), str(tmp_path), methods,
                          logs.append, resumable=True)
    for a, b in zip(first["runs"], again["runs"]):
        # the first round is restored, not trained again; the second trains on from it
        assert b["curve"][0] == a["curve"][0] and [p["step"] for p in b["curve"]] == [2, 4]
        assert b["steps"] == 4 and b["train_seconds"] > a["train_seconds"]
    assert sum("resumed from" in line for line in logs) == 2
    assert {os.path.basename(p) for p in glob.glob(str(tmp_path / "views" / "*.npy"))} == {
        f"{m}-{k}.npy" for m in methods for k in (2, 4)}


@pytest.mark.slow
@pytest.mark.heavy
def test_the_gpu_command_runs_end_to_end_at_a_toy_size(tmp_path):
    """make benchmark-hierarchical-gpu's own command line (lego_200, 1000 steps of 1024
    rays, 25 views), with a toy network, 2 steps and no final scoring appended (absl keeps
    a flag's last value): the study's whole pipeline at its real scene, on a CPU."""
    import json
    import shlex
    import subprocess
    import sys

    from conftest import ROOT, SHARED_DATA, shared_scene
    from experiments.bench.configs import HIERARCHICAL

    lego200 = shared_scene(os.path.join(SHARED_DATA, "nerf_synthetic", "lego_200"))
    plan = subprocess.run(["make", "-n", "benchmark-hierarchical-gpu", f"LEGO200={lego200}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60).stdout
    line = next(x for x in plan.splitlines() if "experiments.benchmark --hierarchical" in x)
    args = shlex.split(line)[3:]  # after '<python> -m experiments.benchmark'
    assert {"--steps=1000", "--extra=batch_size=1024", f"--data_dir={lego200}"} <= set(args)
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.benchmark", *args, "--quick", "--steps=2",
         "--eval_every=2", "--final_stride=0", "--memory_probe_steps=0",
         f"--run_root={tmp_path / 'runs'}", f"--out_dir={out}"],
        cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "benchmark.json").read_text())
    assert [r["method"] for r in report["runs"]] == [label for label, _, _ in HIERARCHICAL]
    assert all(r["steps"] == 2 for r in report["runs"])
    assert (out / "progression.png").is_file()


@pytest.mark.slow
@pytest.mark.heavy
def test_the_two_pass_convergence_study_runs_and_scores_a_run_still_unpruned(tmp_path):
    """--hierarchical --converge: pool 1 against pool 4 on both passes on the grid, at a
    toy size. A warm-up longer than the budget keeps both unpruned throughout: the
    open-ended schedule skips evaluations until the grid prunes, but the budget's last
    one is made all the same (a run had no state to report and the report crashed)."""
    import json
    import subprocess
    import sys

    from conftest import ROOT
    from experiments.bench.configs import HIERARCHICAL_CONVERGE

    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.benchmark", "--hierarchical", "--converge",
         "--quick", "--budget=3s", "--extra=occ_warmup=100000", "--memory_probe_steps=0",
         f"--run_root={tmp_path / 'runs'}", f"--out_dir={out}"],
        cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "benchmark.json").read_text())
    labels = [label for label, _, _ in HIERARCHICAL_CONVERGE]
    assert [r["method"] for r in report["runs"]] == labels
    for r in report["runs"]:
        cfg = report["config"]["runs"][r["method"]]
        assert cfg["render"]["n_importance"] == 128 and cfg["render"]["method"] == "cheaper_occ"
        assert len(r["curve"]) == 1 and r["curve"][0]["seconds"] >= 3
    assert [report["config"]["runs"][m]["render"]["pool_factor"] for m in labels] == [1, 4]
    assert set(report["converge"]["runs"]) == set(labels) and "paper" in report["converge"]
    assert "At convergence" in (out / "benchmark.md").read_text()
