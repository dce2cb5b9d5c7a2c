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

import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from typing import Optional, Sequence

import tensorflow as tf

from cheaper_nerf_tf.config import KERNELS

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = [os.path.join(HERE, name) for name in ("hash_encoding.cc", "marching.cc",
                                                 "compositing.cc", "mlp.cc",
                                                 "field_head.cc")]
HEADERS = [os.path.join(HERE, name) for name in ("tf_op.h", "mlp_isa.h", "mlp_kernels.h",
                                                 "mlp_bf16.h", "hash_kernels.h",
                                                 "march_pool.h", "march_walk.h")]
PREFIX = "_cpu_ops-"
SANITIZE_PREFIX = "_cpu_ops_asan-"
# the null checks are left out: under them GCC 12 rejects constant expressions in the
# absl headers TensorFlow ships (a null dereference still stops ASan with a SEGV report)
SANITIZE_FLAGS = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                  "-fno-sanitize=null,nonnull-attribute,returns-nonnull-attribute",
                  "-fno-omit-frame-pointer", "-g"]
_why_not: Optional[str] = None


def sanitized() -> bool:
    """Whether this process builds and loads the sanitizer build (CHEAPER_NERF_SANITIZE=1)."""
    return os.environ.get("CHEAPER_NERF_SANITIZE", "0") == "1"


def compiler() -> list:
    """The C++ compiler as an argument list: $CXX where set, else g++."""
    return shlex.split(os.environ.get("CXX", "").strip() or "g++")


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            return set(next((line.split(":", 1)[1].split() for line in f
                             if line.startswith("flags")), []))
    except OSError:
        return set()


def compile_command(out: str) -> list:
    """The compiler's argument list that builds the library into out."""
    arch = []
    if platform.machine() in ("x86_64", "AMD64") and {"avx2", "fma", "bmi2"} <= _cpu_flags():
        arch = ["-march=x86-64-v3"]
    return ([*compiler(), "-std=c++17", "-shared", "-fPIC", "-O3", "-ffp-contract=off", "-w",
             *arch, *(SANITIZE_FLAGS if sanitized() else []), *SOURCES, "-o", out]
            + tf.sysconfig.get_compile_flags() + tf.sysconfig.get_link_flags())


def build_dir() -> str:
    """The folder of the libraries and remembered failures."""
    return os.environ.get("CHEAPER_NERF_NATIVE_DIR") or HERE


def library_path() -> str:
    """Where the library for these sources, flags and TensorFlow lives."""
    digest = hashlib.sha1()
    for source in SOURCES + HEADERS:
        with open(source, "rb") as f:
            digest.update(f.read())
    digest.update(" ".join(compile_command("")).encode())
    digest.update(tf.__version__.encode())
    return os.path.join(build_dir(), f"{_prefix()}{digest.hexdigest()[:12]}.so")


def _prefix() -> str:
    return SANITIZE_PREFIX if sanitized() else PREFIX


def failure_of(path: str) -> str:
    """Where a failed build of the library at path is remembered."""
    return path[:-len(".so")] + ".failed"


def build(log=None, retry: bool = False) -> str:
    """Compile the library unless it is there already; its path. Raises RuntimeError with
    the compiler's last lines when the build fails, or failed before for these sources,
    flags and TensorFlow (unless retry), and remembers the failure."""
    path = library_path()
    failed = failure_of(path)
    if os.path.exists(path):
        return path
    if os.path.exists(failed) and not retry:
        with open(failed) as f:
            why = f.read().strip()
        raise RuntimeError(f"{why} (remembered from an earlier try; make install retries)")
    try:
        return _compile(path, log)
    except RuntimeError as e:
        try:
            with open(failed, "w") as f:
                f.write(str(e))
        except OSError:  # a read-only install: every process tries again
            pass
        raise


def _compile(path: str, log) -> str:
    cxx = compiler()[0]
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler ({cxx}) on PATH")
    if log:
        log(f"building the C++ ops into {os.path.relpath(path)} (about 10 s)")
    folder = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    try:
        done = subprocess.run(compile_command(tmp), capture_output=True, text=True)
        if done.returncode != 0:
            tail = " | ".join(done.stderr.strip().splitlines()[-3:]) or f"exit {done.returncode}"
            raise RuntimeError(f"{cxx} failed: {tail}")
        os.replace(tmp, path)  # atomic: a concurrent build or load never sees half a file
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    prefix = _prefix()
    for old in os.listdir(folder):  # libraries and failures of earlier sources
        if (old.startswith(prefix) and old.endswith((".so", ".failed"))
                and os.path.join(folder, old) != path):
            os.remove(os.path.join(folder, old))
    return path


@functools.lru_cache(maxsize=None)
def _ops():
    global _why_not
    if os.environ.get("CHEAPER_NERF_NATIVE", "1") == "0":
        _why_not = "CHEAPER_NERF_NATIVE=0"
        return None
    if tf.config.list_physical_devices("GPU"):
        _why_not = "a GPU is visible (the ops are CPU-only; TF's own run there)"
        return None
    try:
        return tf.load_op_library(build())
    except (RuntimeError, OSError, tf.errors.NotFoundError) as e:
        _why_not = f"the C++ ops could not be built or loaded: {e}"
        return None


def available() -> bool:
    """Whether the C++ ops can be used here (see the module docstring)."""
    return _ops() is not None


def why_not() -> Optional[str]:
    """Why available() is False (None when it is True)."""
    _ops()
    return _why_not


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


# --- the fused MLP --------------------------------------------------------------------------

MLP_ISAS = ("auto", "avx512", "avx2", "portable")


def mlp(x, weights: Sequence, biases: Sequence, keep: bool = False, isa: str = "auto",
        bf16: bool = False):
    """relu(... relu(x W_0 + b_0) ...) W_L-1 + b_L-1 for float32 x [N, D_0], weights
    [D_i, D_i+1] and biases [D_i+1] -> [N, D_L], one op (mlp.cc); differentiable in x
    and every weight and bias (the registered gradient). keep: the forward pass keeps
    the hidden activations for the backward pass (training) instead of the backward
    computing them again; isa: mlp.cc's instruction set ("auto": the CPU's widest)."""
    if isa not in MLP_ISAS:
        raise ValueError(f"isa={isa!r} is not one of {', '.join(MLP_ISAS)}")
    x = tf.convert_to_tensor(x)
    weights = [tf.convert_to_tensor(w) for w in weights]
    biases = [tf.convert_to_tensor(b) for b in biases]
    for t in [x, *weights, *biases]:
        if t.dtype != tf.float32:
            raise TypeError(f"mlp: every input must be float32, got {t.dtype.name} (the "
                            "Keras layers run other precisions)")
    y, _ = _ops().fused_mlp(x, weights, biases, keep=bool(keep), isa=isa, bf16=bool(bf16))
    return y


X86_ISA_FLAGS = (("avx512", {"avx512f", "avx512vl", "avx512dq", "avx512bw"}),
                 ("avx2", {"avx2", "fma"}))
# keep=True where it was measured to pay, by the instruction set mlp's "auto" runs: on
# AVX2 the recompute of the hidden layers costs more than writing and reading them (fern's
# two networks, experiments/results/mlp-kernels-avx2-fern), on AVX-512 less
# (docs/lab-notebook.md); the CPUs and figures: docs/cpus.md. Unmeasured: False.
MLP_KEEP_PAYS = {"avx2": True, "avx512": False}


@functools.lru_cache(maxsize=None)
def mlp_isa() -> str:
    """The instruction set mlp(isa="auto") runs on this CPU (mlp_isa.h's rule)."""
    if platform.machine() in ("x86_64", "AMD64"):
        flags = _cpu_flags()
        for isa, needs in X86_ISA_FLAGS:
            if needs <= flags:
                return isa
    return "portable"


def mlp_keep() -> bool:
    """Whether a training step's mlp calls should keep their hidden activations for the
    backward pass on this CPU (MLP_KEEP_PAYS, by mlp_isa)."""
    return MLP_KEEP_PAYS.get(mlp_isa(), False)


@functools.lru_cache(maxsize=None)
def mlp_bf16() -> bool:
    """Whether this CPU runs mlp(bf16=True) (AVX512-BF16); read once (HashField asks at
    every call)."""
    return available() and dict(X86_ISA_FLAGS)["avx512"] | {"avx512_bf16"} <= _cpu_flags()


@tf.RegisterGradient("FusedMLP")
def _fused_mlp_grad(op, dy, _d_hidden):
    layers = op.get_attr("L")
    x, weights, biases = op.inputs[0], op.inputs[1:1 + layers], op.inputs[1 + layers:]
    dy = tf.zeros_like(op.outputs[0]) if dy is None else dy
    grads = _ops().fused_mlp_grad(x, list(weights), list(biases), dy, op.outputs[1],
                                  isa=op.get_attr("isa"), bf16=op.get_attr("bf16"))
    return [grads[0], *grads[1], *grads[2]]


# --- the hash field's head ------------------------------------------------------------------

def field_head(out, viewdirs):
    """The density network's output out [N, 1 + G] and view directions [N, 3] (float32)
    -> the density logit raw [N] = out[:, 0] and the colour network's input color_in
    [N, G + 16] = [out[:, 1:], spherical_harmonics(viewdirs)], the same bits as those TF
    ops (field_head.cc); differentiable in out (the view directions are data)."""
    out = tf.convert_to_tensor(out)
    viewdirs = tf.convert_to_tensor(viewdirs)
    for name, t in (("out", out), ("viewdirs", viewdirs)):
        if t.dtype != tf.float32:
            raise TypeError(f"field_head: {name} must be float32, got {t.dtype.name}")
    raw, color_in = _ops().field_head(out, viewdirs)
    return raw, color_in


@tf.RegisterGradient("FieldHead")
def _field_head_grad(op, d_raw, d_color_in):
    d_raw = tf.zeros_like(op.outputs[0]) if d_raw is None else d_raw
    d_color_in = tf.zeros_like(op.outputs[1]) if d_color_in is None else d_color_in
    return [_ops().field_head_grad(op.inputs[0], d_raw, d_color_in), None]
