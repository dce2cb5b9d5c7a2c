"""The CPU's own ceilings, and a cheaper_hash training step's parts placed against them.

    python -m experiments.roofline [--data_dir=.../lego_100] [--out=experiments/results/roofline]

Ceilings, measured here (no datasheet figure): random gathers of 8-byte table rows from
tables of the sizes in use (numpy's take, a plain C loop), matmul FLOP/s at the MLPs'
shapes (XLA, float32 and bfloat16) and of a large square matmul, and memory bandwidth
(a 256 MiB copy). The step: a cheaper_hash run on lego_100 trained past its grid's
warm-up, then each part timed alone on that step's own inputs (median of --repeats):
the marcher, the encoding forward and backward (each --kernels choice), the MLPs forward
and backward, compositing forward and backward, Adam, the grid refresh (per step), and
the whole compiled step. Each part's "ceiling" is the time the measured ceiling allows
for its work (gathers for the encoding, FLOPs for the MLPs, bytes for the rest).
Writes roofline.json and roofline.md into --out, with the CPU model (/proc/cpuinfo, as
lscpu shows it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import time
from typing import Any, Callable, Dict, List, NamedTuple

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402

flags.DEFINE_string("scene", "lego", "The scene's flagfile (experiments/configs/<scene>.flags).")
flags.DEFINE_string("data_dir", os.path.join(os.path.dirname(__file__), "..", "..", "shared",
                                             "data", "nerf_synthetic", "lego_100"),
                    "The scene's folder ('': the scene's default; the embedded scene is "
                    "generated there).")
flags.DEFINE_integer("warm", 300, "Steps trained before timing (past the grid's warm-up).")
flags.DEFINE_integer("repeats", 30, "Timed calls per part (median).")
flags.DEFINE_integer("batch_size", 1024, "Rays per step.")
flags.DEFINE_list("kernels", ["tf", "native"], "Hash encodings to time (fields/native.py).")
flags.DEFINE_string("precision", "float32", "The MLPs' policy (auto: what a run picks).")
flags.DEFINE_list("extra", [], "Further --flag=value settings of the run.")
flags.DEFINE_string("out", "", "Output folder (default: print only).")
FLAGS = flags.FLAGS


def median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # trace / compile / warm the caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


# --- ceilings --------------------------------------------------------------------------------

def ceilings(repeats: int) -> Dict[str, float]:
    """This machine's gather rate (rows/s), bandwidth (bytes/s) and matmul FLOP/s."""
    import tensorflow as tf

    rng = np.random.default_rng(0)
    out: Dict[str, float] = {}
    n = 1 << 20
    for log2 in (15, 19):
        table = rng.standard_normal((1 << log2, 2)).astype(np.float32)
        idx = rng.integers(0, 1 << log2, n)
        dst = np.empty((n, 2), np.float32)
        out[f"gather_rows_per_s_2^{log2}"] = n / median_time(
            lambda t=table, i=idx, o=dst: np.take(t, i, axis=0, out=o), max(repeats // 3, 3))
    a = np.ones(1 << 26, np.float32)  # 256 MiB
    b = np.empty_like(a)
    out["copy_bytes_per_s"] = 2 * a.nbytes / median_time(lambda: np.copyto(b, a), 5)
    for dtype in ("float32", "bfloat16"):
        x = tf.ones([2048, 2048], dtype)
        for xla in (True, False):
            mm = tf.function(lambda a: tf.matmul(a, a), jit_compile=xla)
            out[f"matmul_flops_{dtype}{'_xla' if xla else ''}"] = 2 * 2048 ** 3 / median_time(
                lambda mm=mm, x=x: mm(x).numpy(), max(repeats // 3, 3))
    return out


# --- the step's parts ------------------------------------------------------------------------

def trained(kernel: str, root: str):
    from cheaper_nerf_tf.cli.flags import config_from_flagfile
    from cheaper_nerf_tf.training.trainer import Trainer

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = config_from_flagfile(os.path.join(here, "experiments", "configs", f"{FLAGS.scene}.flags"), [
        "--method=cheaper_hash", *([f"--data_dir={FLAGS.data_dir}"] if FLAGS.data_dir else []),
        f"--batch_size={FLAGS.batch_size}", f"--run_dir={os.path.join(root, kernel)}",
        "--image_every=0", "--ckpt_every=0", f"--precision={FLAGS.precision}",
        "--log_every=100000", f"--kernels={kernel}", f"--max_steps={10 ** 8}",
        *[f"--{x.lstrip('-')}" for x in FLAGS.extra]])
    trainer = Trainer(cfg, log=lambda s: None)
    trainer.train(until=FLAGS.warm)
    return trainer


def parts(trainer, repeats: int) -> Dict[str, Dict[str, float]]:
    """Seconds of each part of one step (alone, on the step's own inputs) and its work."""
    inputs = step_inputs(trainer, repeats)
    out: Dict[str, Dict[str, float]] = {"march": inputs.march}
    feats = time_encoding(trainer.coarse, inputs, repeats, out)
    time_mlps(trainer.coarse, feats, inputs, repeats, out)
    time_composite(trainer, inputs, repeats, out)
    time_update(trainer, inputs, repeats, out)
    return out


class StepInputs(NamedTuple):
    """One training batch and the samples its step evaluates: batch (the ray batch),
    r (rays), d [R, 3], samples (the pooled marching.Packed), pts [K, 3] and views
    [K, 3] (the field's inputs), march (the marcher's row: seconds and work)."""

    batch: dict
    r: Any
    d: Any
    samples: Any
    pts: Any
    views: Any
    march: Dict[str, float]


def step_inputs(trainer, repeats: int) -> StepInputs:
    """The next training batch of the run, marched over its grid as the step marches it
    (timed: the march row, the median of repeats calls)."""
    import tensorflow as tf

    from cheaper_nerf_tf.data import batching
    from cheaper_nerf_tf.rendering import marching, rays

    cfg, grid, ctx = trainer.cfg, trainer.grid, trainer.context
    batch = next(iter(batching.train_dataset(trainer._batcher_for, trainer.strategy,
                                             cfg.train.batch_size, trainer.step_value,
                                             trainer.step_value + 1)))
    o, d, v = batch["origins"], batch["directions"], batch["viewdirs"]
    r = tf.shape(o)[0]
    near, far = rays.clip_to_box(o, d, tf.fill([r], ctx.near), tf.fill([r], ctx.far),
                                 ctx.aabb)
    step = marching.step_for(cfg.render, ctx.aabb)
    per_ray = marching.max_per_ray(ctx.aabb, step)
    seed = tf.constant([0, 7], tf.int64)

    def fields_of(packed):
        return {f.name: getattr(packed, f.name) for f in dataclasses.fields(packed)}

    march = tf.function(lambda: fields_of(
        marching.march(o, d, near, far, grid, step, per_ray, seed=seed,
                       kernel=cfg.render.kernels)))
    samples = marching.Packed(**march())
    kept = int(samples.size)
    # the step's own pooling: while the kept samples exceed --points_per_ray per ray, a
    # larger factor (estimators.MarchingSampler)
    budget = cfg.train.batch_size * cfg.render.budget_per_ray(True)
    factor = max(1, -(-kept // budget)) if budget else 1
    samples = marching.pool(samples, factor)
    candidates = int(tf.reduce_sum(tf.minimum(tf.cast(tf.math.ceil(
        tf.maximum(far - near, 0) / (step / tf.norm(d, axis=-1))), tf.int32), per_ray)))
    row = {"seconds": median_time(lambda: march()["points"].numpy(), repeats),
           "candidates": candidates, "samples": kept, "pool": factor}
    return StepInputs(batch, r, d, samples, samples.points, tf.gather(v, samples.ray_ids),
                      row)


def time_encoding(field, inputs: StepInputs, repeats: int, out: Dict) -> Any:
    """The encoding's rows (forward, backward) as the step runs it; its features."""
    import tensorflow as tf

    enc, k = field.encoding, int(inputs.samples.size)
    u = tf.clip_by_value(field._unit(inputs.pts), 0.0, 1.0)
    g_feat = tf.random.stateless_normal([k, enc.output_dim], [1, 2])
    if enc.kernel == "native":
        fwd = tf.function(lambda: enc.lookup(u))
        bwd = tf.function(lambda: enc.lookup_grad(u, g_feat))
    else:
        fwd = tf.function(lambda: enc.lookup_tf(u), jit_compile=True)

        @tf.function(jit_compile=True)
        def bwd():
            with tf.GradientTape() as tape:
                total = tf.reduce_sum(enc.lookup_tf(u) * g_feat)
            return tf.convert_to_tensor(tape.gradient(total, enc.table))
    out["encoding_fwd"] = {"seconds": median_time(lambda: fwd().numpy(), repeats), "points": k}
    out["encoding_bwd"] = {"seconds": median_time(lambda: bwd().numpy(), repeats), "points": k}
    return fwd()


def time_mlps(field, feats, inputs: StepInputs, repeats: int, out: Dict) -> None:
    """The MLPs' rows: forward, forward with every gradient, and with the C++ encoding
    the other ways to run them (the Keras layers, bfloat16 products) in this process."""
    import tensorflow as tf

    k, views = int(inputs.samples.size), inputs.views
    d_rgb, d_raw = tf.ones([k, 3]), tf.ones([k])
    mlp_variables = [w for layer in field.density_net + field.color_net
                     for w in layer.trainable_variables]

    def mlp_vjp():
        with tf.GradientTape() as tape:
            tape.watch(feats)
            rgb_, raw_ = field._mlp(feats, views)
            total = tf.reduce_sum(rgb_ * d_rgb) + tf.reduce_sum(raw_ * d_raw)
        # every gradient is used: a tf.function prunes the ops of those it does not
        # return (the weights' gradients, when only the input's was returned)
        return tf.add_n([tf.reduce_sum(g) for g in tape.gradient(total, mlp_variables + [feats])])

    # as the step runs them: under XLA beside the TF lookup, the fused op (or TF's own
    # ops: layers_only) beside the C++ one
    mlp_fwd = tf.function(lambda: field._mlp(feats, views)[0], jit_compile=field.uses_xla)
    vjp = tf.function(mlp_vjp, jit_compile=field.uses_xla)
    out["mlp_fwd"] = {"seconds": median_time(lambda: mlp_fwd().numpy(), repeats), "points": k,
                      "kernel": field.mlp_kernel}
    out["mlp_fwd_bwd"] = {"seconds": median_time(lambda: vjp().numpy(), repeats),
                          "points": k}
    if field.encoding.kernel != "native":
        return
    for name, policy, layers_only in [("mlp_fwd_bwd_layers", "float32", True),
                                      ("mlp_fwd_bwd_bf16", "mixed_bfloat16", False),
                                      ("mlp_fwd_bwd_layers_bf16", "mixed_bfloat16", True)]:
        before = field.dtype_policy.name
        field.set_mlp_policy(policy)
        field.layers_only = layers_only
        kind = field.mlp_kernel
        other = tf.function(mlp_vjp)  # traced under this policy and kernel
        out[name] = {"seconds": median_time(lambda o=other: o().numpy(), repeats),
                     "points": k, "kernel": kind}
        field.set_mlp_policy(before)
        field.layers_only = False


def time_composite(trainer, inputs: StepInputs, repeats: int, out: Dict) -> None:
    """Packed compositing forward and backward on the step's samples."""
    import tensorflow as tf

    from cheaper_nerf_tf.rendering import compositing

    samples, k = inputs.samples, int(inputs.samples.size)
    rgb = tf.random.stateless_uniform([k, 3], [3, 4])
    sigma = tf.random.stateless_uniform([k], [5, 6]) * 50
    deltas = (samples.t_ends - samples.t_starts) * tf.gather(tf.norm(inputs.d, axis=-1),
                                                             samples.ray_ids)

    @tf.function
    def composite():
        with tf.GradientTape() as tape:
            tape.watch([rgb, sigma])
            res = compositing.render_packed(rgb, sigma, samples.t_points, deltas,
                                            samples.ray_ids, inputs.r,
                                            trainer.context.background,
                                            kernel=trainer.cfg.render.kernels)
            total = tf.reduce_sum(res["rgb"])
        return tape.gradient(total, [rgb, sigma])
    out["composite_fwd_bwd"] = {"seconds": median_time(lambda: composite()[0].numpy(),
                                                       repeats), "samples": k}


def time_update(trainer, inputs: StepInputs, repeats: int, out: Dict) -> None:
    """Adam's update of every variable, the grid refresh's share of a step, and the
    compiled step itself."""
    import tensorflow as tf

    opt, variables = trainer.optimizer, trainer.trainable_variables
    grads = [tf.random.stateless_normal(var.shape, [7, i]) * 1e-6
             for i, var in enumerate(variables)]
    apply = tf.function(lambda: opt.apply(grads, variables))
    params = int(sum(np.prod(var.shape) for var in variables))
    # the call returns when the update is done: reading a variable back to wait for it
    # would copy the 3.7-MB table too
    t_adam = median_time(lambda: (apply(), opt.iterations.numpy()), repeats)
    out["adam"] = {"seconds": t_adam, "params": params}
    sched = trainer.sampler
    t_grid = median_time(lambda: sched.refresh(trainer.step_value, trainer.grid_density),
                         max(repeats // 3, 3))
    out["grid_refresh_per_step"] = {"seconds": t_grid / trainer.cfg.render.occ_update_every,
                                    "points": sched.fraction * 2 * trainer.grid.num_cells}
    step_fn = trainer._train_step
    out["train_step"] = {"seconds": median_time(lambda: step_fn(inputs.batch).loss.numpy(),
                                                repeats)}


# --- the table -------------------------------------------------------------------------------

def place(p: Dict[str, Dict[str, float]], c: Dict[str, float], field) -> Dict[str, float]:
    """The time each part's work takes at the measured ceiling (seconds)."""
    enc = field.encoding
    hashed_rows = 8 * enc.num_levels  # table rows read (or written) per point
    gather = c["gather_rows_per_s_2^15"]
    mlp_flops = 2 * sum(int(np.prod(w.shape)) for layer in field.density_net + field.color_net
                        for w in layer.trainable_variables
                        if len(w.shape) == 2)  # forward FLOPs per point
    flops = c["matmul_flops_float32_xla"]
    bw = c["copy_bytes_per_s"]
    return {
        # per candidate: its t, point, cell index and bit read, and the kept sample's
        # seven packed fields written (about 40 bytes)
        "march": 40 * p["march"]["candidates"] / bw,
        "encoding_fwd": p["encoding_fwd"]["points"] * hashed_rows / gather,
        "encoding_bwd": p["encoding_bwd"]["points"] * hashed_rows / gather,
        "mlp_fwd": p["mlp_fwd"]["points"] * mlp_flops / flops,
        "mlp_fwd_bwd": 3 * p["mlp_fwd_bwd"]["points"] * mlp_flops / flops,
        "mlp_fwd_bwd_layers": 3 * p["mlp_fwd_bwd"]["points"] * mlp_flops / flops,
        "mlp_fwd_bwd_bf16": 3 * p["mlp_fwd_bwd"]["points"] * mlp_flops
        / c["matmul_flops_bfloat16"],
        "mlp_fwd_bwd_layers_bf16": 3 * p["mlp_fwd_bwd"]["points"] * mlp_flops
        / c["matmul_flops_bfloat16"],
        # about 12 float arrays of K read or written, forward and backward
        "composite_fwd_bwd": 12 * 8 * p["composite_fwd_bwd"]["samples"] / bw,
        # variable, gradient, m, v read; variable, m, v written (float32)
        "adam": 7 * 4 * p["adam"]["params"] / bw,
    }


def markdown(results: List[Dict], c: Dict[str, float], cmd: str, model: str) -> List[str]:
    g = 1e9
    lines = ["# A cheaper_hash step against this CPU's ceilings", "", "Command:", "",
             f"    {cmd}", "", f"CPU: {model}, {len(os.sched_getaffinity(0))} of "
             f"{os.cpu_count()} cores usable by this process, "
             f"TensorFlow {__import__('tensorflow').__version__}.", "",
             "## Ceilings (measured here)", "", "| ceiling | value |", "|---|---|",
             f"| random 8-byte row gathers, 2^15-row table | "
             f"{c['gather_rows_per_s_2^15'] / 1e6:.0f} M rows/s |",
             f"| random 8-byte row gathers, 2^19-row table | "
             f"{c['gather_rows_per_s_2^19'] / 1e6:.0f} M rows/s |",
             f"| memory bandwidth (256 MiB copy, read + write) | "
             f"{c['copy_bytes_per_s'] / g:.1f} GB/s |",
             *[f"| matmul 2048^3 {dt}{', XLA' if x else ' (oneDNN)'} | "
               f"{c['matmul_flops_' + dt + ('_xla' if x else '')] / g:.0f} GFLOP/s |"
               for dt in ("float32", "bfloat16") for x in (True, False)],
             ""]
    for res in results:
        p, ceil = res["parts"], res["ceiling"]
        step = p["train_step"]["seconds"]
        lines += [f"## Encoding kernel `{res['kernel']}`: {res['points']} MLP points per "
                  f"step, {res['points'] / step / 1e3:.0f}k points/s through the step", "",
                  "| part | ms per step | share of the step | at the ceiling, ms | "
                  "x above the ceiling | work |", "|---|---|---|---|---|---|"]
        for name, row in p.items():
            work = ", ".join(f"{k} {v:.0f}" if not isinstance(v, str) else f"{k} {v}"
                             for k, v in row.items() if k != "seconds")
            at = ceil.get(name)
            lines.append(f"| {name} | {1e3 * row['seconds']:.2f} | "
                         f"{100 * row['seconds'] / step:.0f}% | "
                         f"{'-' if at is None else f'{1e3 * at:.2f}'} | "
                         f"{'-' if not at else round(row['seconds'] / at)} | "
                         f"{work} |")
        lines.append("")
    return lines


def main(argv):
    from cheaper_nerf_tf.training import devices

    model = devices.cpu_kind()
    print(f"CPU: {model}", flush=True)
    c = ceilings(FLAGS.repeats)
    print(json.dumps(c), flush=True)
    results = []
    with tempfile.TemporaryDirectory(prefix="roofline-") as root:
        for kernel in FLAGS.kernels:
            trainer = trained(kernel, root)
            p = parts(trainer, FLAGS.repeats)
            points = int(p["encoding_fwd"]["points"])
            results.append({"kernel": kernel, "points": points, "parts": p,
                            "ceiling": place(p, c, trainer.coarse)})
            print(json.dumps(results[-1]), flush=True)
    cmd = commands.command("experiments.roofline", sys.argv[1:])
    lines = markdown(results, c, cmd, model)
    print("\n".join(lines))
    if FLAGS.out:
        os.makedirs(FLAGS.out, exist_ok=True)
        commands.write_json(os.path.join(FLAGS.out, "roofline.json"),
                            {"command": cmd, "cpu": model, "ceilings": c, "results": results})
        with open(os.path.join(FLAGS.out, "roofline.md"), "w") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    app.run(main)
