"""C++ ops for the CPU's hot loops, built and loaded once; TF's own ops where they can't be.

    encode(points [N, 3] in [0, 1]^3, table [rows, F], levels) -> features [N, L F]
    encode_grad(points [N, 3], d_features [N, L F], levels, rows) -> d_table [rows, F]
    march(rays, bounds, dt, count, grid, seed, pool, budget) -> pooled packed samples
    composite(rgb [K, 3], sigma, t, deltas [K], ray_ids [K], num_rays) -> per-ray sums
        color [R, 3], depth [R], acc [R] and weights [K] (differentiable in all four)
    mlp(x [N, D0], weights, biases) -> [N, D_L], ReLU'd hidden layers (differentiable in
        all; float32, or bfloat16 products where the CPU has AVX512-BF16)
    field_head(out [N, 1 + G], viewdirs [N, 3]) -> raw [N], color_in [N, G + 16]
        (differentiable in out)

hash_encoding.cc serves fields/hash_encoding.py, marching.cc rendering/marching.py,
compositing.cc rendering/compositing.py's render_packed, mlp.cc the hash field's and
the proposal network's MLPs, field_head.cc the hash field's step between its two; each
caller keeps its pure-TF path (for the MLPs, the Keras layers) as the reference these
ops are tested against (tests/test_native*.py) and as the fallback. mlp.cc's inner loops are compiled for AVX-512, AVX2 and a portable path
and chosen when it runs, so that its x86 intrinsics never decide the build. The library is compiled with the flags
tf.sysconfig gives (`make install` does it; so does the first use, where it is missing
or stale) into this folder, under a name that holds a digest of the sources, the flags
and the TensorFlow version, so a changed source or another TensorFlow builds anew. The
compiler is $CXX (a command with its arguments), else g++. On x86-64 it targets
x86-64-v3 (AVX2, FMA), which every CPU kind the project has met has, never
-march=native: a machine's venv can outlive its CPU. -ffp-contract=off keeps each float
operation as the TF path rounds it. Where there is no compiler, the build fails, a GPU
is visible, or CHEAPER_NERF_NATIVE=0 is set, available() is False.

A failed build is remembered for its digest (a .failed file beside the library, holding
the compiler's message): later processes fall back at once with that message instead of
compiling again; `python -m cheaper_nerf_tf.native` (make install) retries. With
CHEAPER_NERF_SANITIZE=1 the library is built with -fsanitize=address,undefined under
its own name, for `make test-sanitize` (which preloads the ASan runtime).
$CHEAPER_NERF_NATIVE_DIR, where set, holds the libraries instead of this folder (a
read-only install; the tests' forced failures).

Each op checks the rank, shape and dtype of its inputs and the range of its attributes
(counts that size an output among them) before it reads them, with InvalidArgument
naming the input; the wrappers check int64 inputs before narrowing them to int32, and
every registered gradient its upstream gradients' shapes (fuzzed by
tests/test_native_fuzz.py, tests/fuzz_edges.py among its cases).
"""

from __future__ import annotations

from typing import Optional, Sequence

import tensorflow as tf

from cheaper_nerf_tf.config import KERNELS
from cheaper_nerf_tf.native.library import (  # noqa: F401  (re-exported)
    HEADERS,
    SOURCES,
    _cpu_flags,
    _ops,
    available,
    build,
    build_dir,
    compile_command,
    compiler,
    failure_of,
    library_path,
    sanitized,
    why_not,
)


def resolve(choice: str) -> str:
    """"native" or "tf" for a --kernels choice: auto is native where available; native
    where it is not raises ValueError saying why."""
    if choice not in KERNELS:
        raise ValueError(f"kernels={choice!r} is not one of {', '.join(KERNELS)}")
    if choice == "auto":
        return "native" if available() else "tf"
    if choice == "native" and not available():
        raise ValueError(f"the C++ ops are not available: {why_not()}")
    return choice


INT32 = (-2 ** 31, 2 ** 31 - 1)


def int32_input(x, name: str) -> tf.Tensor:
    """x as the int32 tensor an op takes, checked before the cast narrows it: an integer
    dtype past int32's range is refused (InvalidArgumentError naming the input, also
    inside a tf.function), never wrapped onto other values; a non-integer dtype is a
    TypeError (a cast would truncate it)."""
    x = tf.convert_to_tensor(x)
    if x.dtype == tf.int32:
        return x
    if not x.dtype.is_integer:
        raise TypeError(f"{name} must be an integer tensor, got {x.dtype.name}")
    lo, hi = (tf.constant(v, x.dtype) if x.dtype.min <= v <= x.dtype.max else None
              for v in INT32)
    checks = [tf.debugging.assert_greater_equal(x, lo, message=f"{name} is below int32's "
                                                "range")] if lo is not None else []
    if hi is not None:
        checks.append(tf.debugging.assert_less_equal(
            x, hi, message=f"{name} is past int32's range (2^31 - 1)"))
    with tf.control_dependencies(checks):
        return tf.cast(x, tf.int32)


# --- the hash encoding ----------------------------------------------------------------------

def encode(points: tf.Tensor, table: tf.Tensor, resolutions: Sequence[int],
           offsets: Sequence[int], sizes: Sequence[int]) -> tf.Tensor:
    """HashEncoding's lookup: points [N, 3] in [0, 1]^3, table [rows, F] -> [N, L F]
    float32 (differentiable in the table through the registered gradient)."""
    return _ops().hash_encode(points, table, resolutions=list(resolutions),
                              offsets=[int(o) for o in offsets], sizes=list(sizes))


def encode_grad(points: tf.Tensor, d_features: tf.Tensor, resolutions: Sequence[int],
                offsets: Sequence[int], sizes: Sequence[int], rows: int) -> tf.Tensor:
    """The table's gradient [rows, F] of sum(encode(points) * d_features)."""
    return _ops().hash_encode_grad(points, d_features, resolutions=list(resolutions),
                                   offsets=[int(o) for o in offsets], sizes=list(sizes),
                                   rows=int(rows))


@tf.RegisterGradient("HashEncode")
def _hash_encode_grad(op, d_features):
    attrs = {a: op.get_attr(a) for a in ("resolutions", "offsets", "sizes")}
    rows = op.inputs[1].shape[0]
    if rows is None:
        raise ValueError("HashEncode's gradient needs the table's row count")
    # HashEncodeGrad checks d_features' rows against the points, but it sees no table: a
    # width L F' of another F' would give a gradient [rows, F'] that does not fit it. The
    # width is static wherever the table is (the train step's included), so the check
    # costs the step nothing; only an unknown width is checked when the step runs
    want, got = op.outputs[0].shape[-1], d_features.shape[-1]
    checks = []
    if want is not None and got is not None:
        if want != got:
            raise ValueError(f"HashEncode's gradient: d_features has shape {d_features.shape}"
                             f", the features {op.outputs[0].shape}")
    else:
        checks = [tf.debugging.assert_equal(
            tf.shape(d_features)[-1], tf.shape(op.outputs[0])[-1],
            message="HashEncode's gradient: d_features must have the features' width")]
    with tf.control_dependencies(checks):
        return [None, encode_grad(op.inputs[0], d_features, rows=rows, **attrs)]


# --- marching -------------------------------------------------------------------------------

def march(origins, directions, near, far, dt, count, occupied, lower, upper, cell_size,
          resolution: int, seed: Optional[tf.Tensor], pool=1, budget=0):
    """marching.march_pooled's groups (its docstring), as a tuple of ray_ids [G] int32,
    t_starts, t_ends, t_points [G], points [G, 3], order [G], candidate [G] int32, then
    samples [] int32 (kept before pooling) and factor [] int32. dt [R] and count [R]
    int32 are each ray's step and candidate count; seed None puts every point at its
    interval's middle; pool 1 with budget 0 gives the kept samples unpooled."""
    jitter = seed is not None
    seed = tf.zeros([2], tf.int64) if seed is None else tf.cast(seed, tf.int64)  # widened
    return _ops().march(origins, directions, near, far, dt, int32_input(count, "count"),
                        occupied, lower, upper, cell_size, seed, int32_input(pool, "pool"),
                        int32_input(budget, "budget"), resolution=int(resolution),
                        jitter=jitter)


# --- compositing ----------------------------------------------------------------------------

def composite(rgb, sigma, t, deltas, ray_ids, num_rays):
    """render_packed's per-ray sums of packed float32 samples (each ray's contiguous,
    ray_ids sorted): color [R, 3] = sum w c, depth [R] = sum w t, acc [R] = sum w, and
    weights [K]; differentiable in rgb, sigma, t and deltas (the registered gradient)."""
    floats = dict(rgb=rgb, sigma=sigma, t=t, deltas=deltas)
    for name, x in floats.items():
        x = floats[name] = tf.convert_to_tensor(x)
        if x.dtype != tf.float32:
            raise TypeError(f"composite: {name} must be float32, got {x.dtype.name} (the "
                            "TF path, compositing.render_packed, takes float64)")
    return _ops().composite_packed(*floats.values(), int32_input(ray_ids, "ray_ids"),
                                   int32_input(num_rays, "num_rays"))


@tf.RegisterGradient("CompositePacked")
def _composite_packed_grad(op, *d_outputs):
    d_outputs = [tf.zeros_like(out) if d is None else d  # an output nothing used
                 for out, d in zip(op.outputs, d_outputs)]
    grads = _ops().composite_packed_grad(*op.inputs, *d_outputs)
    return list(grads) + [None, None]


# the fused MLP and the hash field's head: mlp_ops.py (their wrappers and gradients)
from cheaper_nerf_tf.native.mlp_ops import (  # noqa: E402,F401  (re-exported)
    MLP_ISAS,
    MLP_KEEP_PAYS,
    X86_ISA_FLAGS,
    field_head,
    mlp,
    mlp_bf16,
    mlp_isa,
    mlp_keep,
)
