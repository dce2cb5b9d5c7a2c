"""Whole images from a chunk renderer: every pixel's ray of one camera pose, in chunks.

These functions see a run only through its compiled chunk renderer
`render_fn(origins [C, 3], directions [C, 3], viewdirs [C, 3]) -> ChunkOutput` (rgb
[C, 3], depth, disp, acc [C], mlp_points [], composited []) and a camera (anything with height, width, focal and
ndc, such as a data.Scene), so they work for every method.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, Optional, Tuple

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.rendering import rays
from cheaper_nerf_tf.rendering.outputs import ChunkOutput
from cheaper_nerf_tf.rendering.proposal import piecewise_s

RenderFn = Callable[..., ChunkOutput]


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera's image size and focal length in pixels (the principal point at
    the centre). ndc: its rays are mapped to the NDC space of ndc_intrinsics (height,
    width, focal of the scene's own cameras, which define that space; default its own)."""

    height: int
    width: int
    focal: float
    ndc: bool = False
    ndc_intrinsics: Optional[Tuple[int, int, float]] = None


def to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_image(depth: np.ndarray, near: float, far: float,
                unbounded: bool = False) -> np.ndarray:
    """Depth mapped to [0, 1] between the scene's near and far bounds, for viewing:
    linearly, or for an unbounded scene as its samples are spaced (proposal.py's
    piecewise g: linear to 1, then in disparity), so that the room is not all black."""
    if not unbounded:
        return np.clip((depth - near) / max(far - near, 1e-6), 0.0, 1.0)
    s = piecewise_s(np.asarray(depth, np.float64), near, far).numpy()
    return np.clip(s, 0.0, 1.0).astype(np.float32)


def render_image(render_fn: RenderFn, scene, chunk: int,
                c2w: np.ndarray) -> Dict[str, np.ndarray]:
    """Render one whole image from a camera-to-world pose [4, 4], in chunks of rays.

    scene: the camera (a data.Scene or a Camera: height, width, focal, ndc).
    Returns rgb [H, W, 3], depth, disp, acc [H, W], and mlp_points / composited (the
    image's totals).
    """
    s = scene
    table = s.directions() if hasattr(s, "directions") else None
    o, d = rays.image_rays(s.height, s.width, s.focal, c2w, table)
    o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
    v = tf.math.l2_normalize(d, -1)
    if s.ndc:
        nh, nw, nf = getattr(s, "ndc_intrinsics", None) or (s.height, s.width, s.focal)
        o, d = rays.ndc_rays(nh, nw, nf, 1.0, o, d)
    parts: Dict[str, list] = {}
    for i in range(0, int(o.shape[0]), chunk):
        res = render_fn(o[i:i + chunk], d[i:i + chunk], v[i:i + chunk])
        for k, val in res._asdict().items():
            parts.setdefault(k, []).append(val.numpy())
    out = {k: np.concatenate(parts[k]).reshape(s.height, s.width, -1).squeeze(-1)
           for k in ("depth", "disp", "acc")}
    out["rgb"] = np.concatenate(parts["rgb"]).reshape(s.height, s.width, 3)
    out["mlp_points"] = int(sum(parts["mlp_points"]))
    out["composited"] = int(sum(parts["composited"]))
    return out
