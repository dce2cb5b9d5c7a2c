"""Building and loading the C++ ops' library (the package docstring says how and where);
native/__init__.py re-exports what its callers use."""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from typing import Optional

import tensorflow as tf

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
