"""The fused MLP (mlp.cc) and the hash field's head (field_head.cc) as TensorFlow ops
with their registered gradients, and which of the MLP's kernels this CPU runs; the
library is built and loaded by native/library.py; native/__init__.py re-exports these."""

from __future__ import annotations

import functools
import platform
from typing import Sequence

import tensorflow as tf

from cheaper_nerf_tf.native import library as native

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
    y, _ = native._ops().fused_mlp(x, weights, biases, keep=bool(keep), isa=isa,
                                   bf16=bool(bf16))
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
        flags = native._cpu_flags()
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
    needs = dict(X86_ISA_FLAGS)["avx512"] | {"avx512_bf16"}
    return native.available() and needs <= native._cpu_flags()


@tf.RegisterGradient("FusedMLP")
def _fused_mlp_grad(op, dy, _d_hidden):
    layers = op.get_attr("L")
    x, weights, biases = op.inputs[0], op.inputs[1:1 + layers], op.inputs[1 + layers:]
    dy = tf.zeros_like(op.outputs[0]) if dy is None else dy
    grads = native._ops().fused_mlp_grad(x, list(weights), list(biases), dy, op.outputs[1],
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
    raw, color_in = native._ops().field_head(out, viewdirs)
    return raw, color_in


@tf.RegisterGradient("FieldHead")
def _field_head_grad(op, d_raw, d_color_in):
    d_raw = tf.zeros_like(op.outputs[0]) if d_raw is None else d_raw
    d_color_in = tf.zeros_like(op.outputs[1]) if d_color_in is None else d_color_in
    return [native._ops().field_head_grad(op.inputs[0], d_raw, d_color_in), None]
