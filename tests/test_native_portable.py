"""The C++ ops' sources build for ARM (Apple silicon, ARM servers): no x86 intrinsics
outside a load-time-chosen path. Compiled for aarch64 with Debian's cross compiler
(g++-aarch64-linux-gnu, which .ci/run installs) against this TensorFlow's headers, syntax
only (there is no aarch64 TensorFlow library here to link against)."""
import platform
import shutil
import subprocess

import pytest

from cheaper_nerf_tf import native

CROSS = shutil.which("aarch64-linux-gnu-g++")


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.skipif(CROSS is None, reason="no aarch64 cross compiler "
                    "(Debian: apt-get install g++-aarch64-linux-gnu)")
@pytest.mark.parametrize("source", native.SOURCES, ids=lambda p: p.rsplit("/", 1)[-1])
def test_the_ops_compile_for_aarch64(source):
    import tensorflow as tf

    flags = [f for f in tf.sysconfig.get_compile_flags() if not f.startswith("-march")]
    done = subprocess.run([CROSS, "-std=c++17", "-fsyntax-only", "-fPIC", *flags, source],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]


def test_the_build_targets_x86_64_v3_only_on_x86(monkeypatch):
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")  # what the build reads
    assert not any(a.startswith("-march") for a in native.compile_command("out.so"))
