"""Device placement and tf.distribute strategies.

The same code runs on a GPU when TensorFlow sees one and on the CPU otherwise; nothing
below picks a device by hand.
"""

from __future__ import annotations

import json
import os
import platform
from typing import List, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.errors import ConfigError

_configured = False


def configure_gpus() -> None:
    """Let GPU memory grow on demand instead of TensorFlow taking it all at start."""
    global _configured
    if _configured:
        return
    for gpu in tf.config.list_physical_devices("GPU"):
        try:
            tf.config.experimental.set_memory_growth(gpu, True)
        except RuntimeError:  # already initialized: the setting cannot change any more
            pass
    _configured = True


def cpu_info() -> Tuple[str, List[str]]:
    """The CPU's model name and feature flags as lscpu shows them (Linux /proc/cpuinfo;
    elsewhere platform's processor name and no flags)."""
    model, flags = "", []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and not model:
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = value.split()
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), flags


def cpu_family() -> str:
    """'family F model M' as /proc/cpuinfo gives them ('' where it does not): two chips
    of different generations sold under one model name differ there."""
    family = model = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "cpu family" and not family:
                    family = value.strip()
                elif key == "model" and not model:
                    model = value.strip()
                if family and model:
                    break
    except OSError:
        pass
    return f"family {family} model {model}" if family and model else ""


def cpu_isa(flags: Optional[List[str]] = None) -> str:
    """The widest vector instruction set the CPU reports: 'AVX-512', 'AVX2+FMA', 'AVX2',
    'SSE' (x86) or 'NEON'/'ASIMD' (ARM); '' where there are no flags to read."""
    flags = set(cpu_info()[1] if flags is None else flags)
    if "avx512f" in flags:
        return "AVX-512"
    if "avx2" in flags:
        return "AVX2+FMA" if "fma" in flags else "AVX2"
    if "asimd" in flags or "neon" in flags:
        return "NEON"
    return "SSE" if "sse2" in flags else ""


def cpu_kind() -> str:
    """The CPU as a figure must name it: '<model name>, family F model M, <vector ISA>,
    <bfloat16 unit or 'no bfloat16 unit'>'."""
    model, flags = cpu_info()
    parts = [model, cpu_family(), cpu_isa(flags), cpu_bf16(flags) or "no bfloat16 unit"]
    return ", ".join(p for p in parts if p)


def cpu_bf16(flags: Optional[List[str]] = None) -> Optional[str]:
    """'AMX-BF16' or 'AVX512-BF16' when the CPU has it (flags: cpu_info's, read when not
    given), else None."""
    flags = cpu_info()[1] if flags is None else flags
    if "amx_bf16" in flags:
        return "AMX-BF16"
    return "AVX512-BF16" if "avx512_bf16" in flags else None


def describe() -> str:
    """A one-line description of the compute devices, for configs and benchmarks: on a
    CPU its model, cores and bfloat16 unit, since the same figure differs by several
    times between the CPU kinds the project runs on (docs/roofline.md)."""
    gpus = tf.config.list_physical_devices("GPU")
    if gpus:
        names = []
        for g in gpus:
            details = tf.config.experimental.get_device_details(g)
            names.append(details.get("device_name", g.name))
        return f"{len(gpus)} GPU: {', '.join(names)}"
    model, flags = cpu_info()
    unit = cpu_bf16(flags) or "no bfloat16 unit"
    known = ", ".join(p for p in (cpu_family(), cpu_isa(flags)) if p)
    return f"CPU ({model}, {known + ', ' if known else ''}{os.cpu_count()} cores, {unit})"


def make_strategy(name: str) -> tf.distribute.Strategy:
    """'default' (one device), 'mirrored' (all local GPUs, or the logical CPUs/GPUs set
    up beforehand), or 'multi_worker' (machines listed in the TF_CONFIG variable)."""
    configure_gpus()
    if name == "default":
        return tf.distribute.get_strategy()
    if name == "mirrored":
        gpus = tf.config.list_logical_devices("GPU")
        if gpus:
            return tf.distribute.MirroredStrategy()
        cpus = tf.config.list_logical_devices("CPU")
        return tf.distribute.MirroredStrategy([d.name for d in cpus])
    if name == "multi_worker":
        if "TF_CONFIG" not in os.environ:
            raise ConfigError("--strategy=multi_worker needs the TF_CONFIG environment "
                              "variable (cluster and task); see the README's Scaling out")
        return tf.distribute.MultiWorkerMirroredStrategy()
    raise ConfigError(f"--strategy={name!r} is not one of default, mirrored, multi_worker")


def task_id() -> int:
    try:
        return int(json.loads(os.environ.get("TF_CONFIG", "{}")).get("task", {}).get("index", 0))
    except (ValueError, AttributeError):
        return 0


def is_chief(strategy: tf.distribute.Strategy) -> bool:
    """Only the chief writes checkpoints, summaries and evaluations."""
    resolver = getattr(strategy, "cluster_resolver", None)
    if resolver is None or not isinstance(strategy, tf.distribute.MultiWorkerMirroredStrategy):
        return True
    task_type, index = resolver.task_type, resolver.task_id
    return task_type in (None, "chief") or (task_type == "worker" and index == 0)
