"""The hash field's MLPs each way they can run, timed interleaved in one process.

    python -m experiments.mlp_kernels [--points=12860] [--repeats=40] [--out=experiments/results/mlp-kernels]

The density and colour MLPs of HashField (fields/hash_field.py) on random features and
view directions, forward alone and forward with every gradient (the input's and every
weight's and bias's, all used, so that no part is pruned from the compiled function),
five ways: the Keras layers (TensorFlow's oneDNN ops) and the fused op (native.mlp),
each under float32 and mixed_bfloat16 (the op's bfloat16 products where the CPU has
AVX512-BF16; elsewhere that row is the Keras layers again), and the fused op in float32
keeping its hidden activations for the backward pass instead of computing them again
(native.mlp_keep). One intra-op thread; the variants take turns call by call (--repeats
rounds), so a noisy machine slows them alike; min and median per variant. Writes
mlp_kernels.json and mlp_kernels.md into --out, with the CPU model.
"""

from __future__ import annotations

import gc
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402

flags.DEFINE_integer("points", 12860, "MLP points a call (a lego_100 cheaper_hash step's).")
flags.DEFINE_integer("repeats", 40, "Rounds of calls (each variant once a round).")
flags.DEFINE_string("out", "", "Output folder (default: print only).")
FLAGS = flags.FLAGS
# (name, policy, the Keras layers alone, the fused op keeps its activations for the backward)
VARIANTS = (("layers, float32", "float32", True, False),
            ("fused, float32", "float32", False, False),
            ("fused, float32, activations kept", "float32", False, True),
            ("layers, mixed_bfloat16", "mixed_bfloat16", True, False),
            ("fused, mixed_bfloat16", "mixed_bfloat16", False, False))


def variant(field, feats, views, policy: str, layers_only: bool, keep: bool):
    """(what mlp_kernel says, forward fn, forward-and-backward fn) under policy; keep: the
    fused op's forward keeps the hidden activations for the backward (for_backward)."""
    import tensorflow as tf

    from cheaper_nerf_tf.fields.hash_field import for_backward

    field.set_mlp_policy(policy)
    field.layers_only = layers_only
    kind = field.mlp_kernel
    variables = [w for layer in field.density_net + field.color_net
                 for w in layer.trainable_variables]

    @tf.function
    def forward():
        return field._mlp(feats, views)[0]

    @tf.function
    def both():
        with tf.GradientTape() as tape, for_backward(keep):
            tape.watch(feats)
            rgb, raw = field._mlp(feats, views)
            total = tf.reduce_sum(rgb) + tf.reduce_sum(raw)
        return tf.add_n([tf.reduce_sum(g) for g in tape.gradient(total, variables + [feats])])

    forward(), both()  # traced under this policy and kernel
    field.set_mlp_policy("float32")
    field.layers_only = False
    return kind, forward, both


def main(argv):
    import tensorflow as tf

    tf.config.threading.set_intra_op_parallelism_threads(1)
    tf.config.threading.set_inter_op_parallelism_threads(1)
    from cheaper_nerf_tf.fields.hash_field import HashField
    from cheaper_nerf_tf.training import devices

    field = HashField().build_for(4)
    rng = np.random.default_rng(0)
    n = FLAGS.points
    feats = tf.constant(rng.uniform(-0.1, 0.1, (n, 32)).astype(np.float32))
    views = tf.math.l2_normalize(tf.constant(rng.normal(size=(n, 3)).astype(np.float32)), -1)
    runs = {name: variant(field, feats, views, *how) for name, *how in VARIANTS}
    times = {name: ([], []) for name in runs}
    gc.disable()  # a collection inside one call would land on one variant
    for _ in range(FLAGS.repeats):
        for name, (_, *fns) in runs.items():
            for fn, out in zip(fns, times[name]):
                t0 = time.perf_counter()
                fn().numpy()
                out.append(time.perf_counter() - t0)
    gc.enable()
    model = devices.cpu_kind()
    cmd = commands.command("experiments.mlp_kernels", sys.argv[1:])
    rows = {name: {"kernel": runs[name][0],
                   "forward_ms": [1e3 * min(times[name][0]), 1e3 * float(np.median(times[name][0]))],
                   "forward_backward_ms": [1e3 * min(times[name][1]),
                                           1e3 * float(np.median(times[name][1]))]}
            for name in runs}
    base = rows["layers, float32"]["forward_backward_ms"][0]
    lines = ["# The hash field's MLPs, each way", "", "Command:", "", f"    {cmd}", "",
             f"CPU: {model}; one thread; {n} points a call; {FLAGS.repeats} interleaved rounds; "
             f"TensorFlow {tf.__version__}.", "",
             "| MLPs | runs as | forward, ms (min / median) | forward + every gradient, ms "
             "(min / median) | layers float32 / this (min) |", "|---|---|---|---|---|"]
    for name, row in rows.items():
        f, b = row["forward_ms"], row["forward_backward_ms"]
        lines.append(f"| {name} | {row['kernel']} | {f[0]:.2f} / {f[1]:.2f} | "
                     f"{b[0]:.2f} / {b[1]:.2f} | {base / b[0]:.2f} |")
    if FLAGS.out:
        commands.write_result(FLAGS.out, "mlp_kernels",
                              {"command": cmd, "cpu": model, "points": n, "rows": rows}, lines)
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    app.run(main)
