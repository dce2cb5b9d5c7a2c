"""C++ ops for the CPU's hot loops, built and loaded once; TF's own ops where they can't be.

    encode(points [N, 3] in [0, 1]^3, table [rows, F], levels) -> features [N, L F]
    encode_grad(points [N, 3], d_features [N, L F], levels, rows) -> d_table [rows, F]
    march(rays, bounds, dt, count, grid, seed, pool, budget) -> pooled packed samples

hash_encoding.cc serves fields/hash_encoding.py, marching.cc rendering/marching.py; each
caller keeps its pure-TF path as the reference these ops are tested against
(tests/test_native.py) and as the fallback. The library is compiled with the flags
tf.sysconfig gives (`make install` does it; so does the first use, where it is missing
or stale) into this folder, under a name that holds a digest of the sources, the flags
and the TensorFlow version, so a changed source or another TensorFlow builds anew. On
x86-64 it targets x86-64-v3 (AVX2, FMA), which both of the project's CPU kinds have,
never -march=native: a machine's venv can outlive its CPU. -ffp-contract=off keeps each
float operation as the TF path rounds it. Where there is no compiler, the build fails,
a GPU is visible, or CHEAPER_NERF_NATIVE=0 is set, available() is False.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from typing import Optional, Sequence

import tensorflow as tf

from cheaper_nerf_tf.config import KERNELS

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = [os.path.join(HERE, name) for name in ("hash_encoding.cc", "marching.cc")]
PREFIX = "_cpu_ops-"
_why_not: Optional[str] = None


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
    return (["g++", "-std=c++17", "-shared", "-fPIC", "-O3", "-ffp-contract=off", "-w", *arch,
             *SOURCES, "-o", out]
            + tf.sysconfig.get_compile_flags() + tf.sysconfig.get_link_flags())


def library_path() -> str:
    """Where the library for these sources, flags and TensorFlow lives."""
    digest = hashlib.sha1()
    for source in SOURCES + [os.path.join(HERE, "tf_op.h")]:
        with open(source, "rb") as f:
            digest.update(f.read())
    digest.update(" ".join(compile_command("")).encode())
    digest.update(tf.__version__.encode())
    return os.path.join(HERE, f"{PREFIX}{digest.hexdigest()[:12]}.so")


def build(log=None) -> str:
    """Compile the library unless it is there already; its path. Raises RuntimeError with
    the compiler's last lines when the build fails."""
    path = library_path()
    if os.path.exists(path):
        return path
    if shutil.which("g++") is None:
        raise RuntimeError("no C++ compiler (g++) on PATH")
    if log:
        log(f"building the C++ ops into {os.path.relpath(path)} (about 10 s)")
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=HERE)
    os.close(fd)
    try:
        done = subprocess.run(compile_command(tmp), capture_output=True, text=True)
        if done.returncode != 0:
            tail = " | ".join(done.stderr.strip().splitlines()[-3:])
            raise RuntimeError(f"g++ failed: {tail}")
        os.replace(tmp, path)  # atomic: a concurrent build or load never sees half a file
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    for old in os.listdir(HERE):  # libraries of earlier sources
        if old.startswith(PREFIX) and old.endswith(".so") and os.path.join(HERE, old) != path:
            os.remove(os.path.join(HERE, old))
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
    seed = tf.zeros([2], tf.int64) if seed is None else tf.cast(seed, tf.int64)
    return _ops().march(origins, directions, near, far, dt, count, occupied, lower, upper,
                        cell_size, seed, tf.cast(pool, tf.int32), tf.cast(budget, tf.int32),
                        resolution=int(resolution), jitter=jitter)
