"""Scene contraction: all of an unbounded scene in a bounded box (pure tensor functions).

mip-NeRF 360 (Barron et al., CVPR 2022, eq. 10) keeps the unit ball and squeezes the
rest of space into the shell between radius 1 and 2:

    contract(x) = x                          where ||x|| <= 1
                  (2 - 1 / ||x||) x / ||x||  elsewhere

It is continuous (both sides are x at ||x|| = 1), and so is its Jacobian, the identity at
the unit norm; contract(x) has norm below 2 for every finite x, and a point at distance
d lands at 2 - 1/d: a thing 10 units away and one 1000 away differ by 0.1 in
contracted space, which is what disparity-spaced samples (proposal.py's spacing)
put evenly. nerfacto uses the L-infinity norm for a hash grid ("linf"): the unit cube,
not the ball, stays as it is, and the contracted scene fills the cube [-2, 2]^3 the
grid spans instead of a ball inside it; "l2" is mip-NeRF 360's. A normalised 360 capture
(data/scene_kind.py) has its cameras inside the unit cube.
"""

from __future__ import annotations

import numpy as np
import tensorflow as tf

CONTRACTIONS = ("none", "linf", "l2")
# the box every contracted point lies in
CONTRACTED_BOX = np.array([[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]], np.float32)


def norm(x: tf.Tensor, kind: str) -> tf.Tensor:
    """[...] the norm of x [..., 3] that `kind` contracts by."""
    if kind == "linf":
        return tf.reduce_max(tf.abs(x), -1)
    if kind == "l2":
        return tf.norm(x, axis=-1)
    raise ValueError(f"no norm for contraction {kind!r}: one of {CONTRACTIONS[1:]}")


def contract(x: tf.Tensor, kind: str) -> tf.Tensor:
    """x [..., 3] contracted (the module docstring); kind 'none' gives x itself.

    The outer branch is computed at max(||x||, 1), so neither branch's gradient is
    NaN or Inf anywhere (tf.where passes both branches' gradients through).
    """
    if kind == "none":
        return x
    n = norm(x, kind)[..., None]
    safe = tf.maximum(n, 1.0)
    return tf.where(n <= 1.0, x, (2.0 - 1.0 / safe) * x / safe)


def contract_np(x: np.ndarray, kind: str) -> np.ndarray:
    """contract in float64 numpy: the reference the tests hold the tensor version to."""
    x = np.asarray(x, np.float64)
    if kind == "none":
        return x
    n = (np.abs(x).max(-1) if kind == "linf" else np.linalg.norm(x, axis=-1))[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n <= 1.0, x, (2.0 - 1.0 / n) * x / n)
