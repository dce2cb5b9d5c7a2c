"""Whole images from a trained run: render a pose in chunks of rays, score a split.

These functions see the run only through a compiled chunk renderer
`render_fn(origins [C, 3], directions [C, 3], viewdirs [C, 3]) -> {rgb [C, 3], depth,
disp, acc [C], points [], kept []}` and the Scene, so they work for any method.
"""

from __future__ import annotations

import json
import os
import time
from typing import Callable, Dict, Optional, Sequence

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf import metrics, rays, summaries
from cheaper_nerf_tf.datasets import Scene
from cheaper_nerf_tf.errors import UserError

RenderFn = Callable[..., Dict[str, tf.Tensor]]


def to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_image(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """Depth mapped to [0, 1] between the scene's near and far bounds, for viewing."""
    return np.clip((depth - near) / max(far - near, 1e-6), 0.0, 1.0)


def render_pose(render_fn: RenderFn, scene: Scene, chunk: int,
                c2w: np.ndarray) -> Dict[str, np.ndarray]:
    """Render one whole image from a camera-to-world pose [4, 4], in chunks of rays.

    Returns rgb [H, W, 3], depth, disp, acc [H, W], and points / kept (totals).
    """
    s = scene
    o, d = rays.image_rays(s.height, s.width, s.focal, c2w)
    o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
    v = tf.math.l2_normalize(d, -1)
    if s.ndc:
        o, d = rays.ndc_rays(s.height, s.width, s.focal, 1.0, o, d)
    parts: Dict[str, list] = {}
    for i in range(0, int(o.shape[0]), chunk):
        res = render_fn(o[i:i + chunk], d[i:i + chunk], v[i:i + chunk])
        for k, val in res.items():
            parts.setdefault(k, []).append(val.numpy())
    out = {k: np.concatenate(parts[k]).reshape(s.height, s.width, -1).squeeze(-1)
           for k in ("depth", "disp", "acc")}
    out["rgb"] = np.concatenate(parts["rgb"]).reshape(s.height, s.width, 3)
    out["points"] = int(sum(parts["points"]))
    out["kept"] = int(sum(parts["kept"]))
    return out


def log_heldout_view(writer, step: int, render: Callable[[np.ndarray], Dict], scene: Scene,
                     depth01: Callable[[np.ndarray], np.ndarray]) -> None:
    """TensorBoard's held-out image: the first val view (test where there is none),
    rendered by render(c2w), beside its target, with depth01(depth) and the PSNR."""
    split = "val" if len(scene.splits.get("val", [])) else "test"
    idx = scene.splits[split][0]
    out = render(scene.poses[idx])
    target = scene.images[idx]
    summaries.write_images(writer, step, out, target, depth01(out["depth"]),
                           metrics.psnr(np.clip(out["rgb"], 0, 1), target))


def evaluate(render: Callable[[np.ndarray], Dict], scene: Scene, run_dir: str, step: int,
             split: str = "test", out_dir: Optional[str] = None, max_images: int = 0,
             with_lpips: bool = True, write: bool = True,
             indices: Optional[Sequence[int]] = None, nets=("vgg", "alex")) -> Dict:
    """Render a split with render(c2w), score it, write metrics.json and PNGs.

    indices: positions within the split to score (default: the first max_images, or
    all). Writes into out_dir (default <run_dir>/eval_<split>) and <run_dir>/metrics.json.
    Returns the metrics.json dict; "per_image" holds each image's scores and "images"
    (not written) the rendered rgb arrays.
    """
    import imageio.v3 as iio

    if split not in scene.splits or not len(scene.splits[split]):
        raise UserError(f"the scene has no '{split}' split: use one of "
                        f"{', '.join(k for k, v in scene.splits.items() if len(v))}")
    idx = scene.splits[split]
    if indices is not None:
        idx = idx[np.asarray(indices, int)]
    elif max_images:
        idx = idx[:max_images]
    out_dir = out_dir or os.path.join(run_dir, f"eval_{split}")
    if write:
        os.makedirs(out_dir, exist_ok=True)
    per_image, seconds, points, kept, images = [], 0.0, 0, 0, []
    for n, i in enumerate(idx):
        t0 = time.perf_counter()
        out = render(scene.poses[i])
        seconds += time.perf_counter() - t0
        pred = np.clip(out["rgb"], 0.0, 1.0)
        target = scene.images[i]
        images.append(pred)
        m = metrics.image_metrics(pred, target, with_lpips=with_lpips, nets=nets)
        m["index"] = int(i)
        per_image.append(m)
        points += out["points"]
        kept += out["kept"]
        if write:
            iio.imwrite(os.path.join(out_dir, f"{n:03d}_rgb.png"), to_uint8(pred))
            iio.imwrite(os.path.join(out_dir, f"{n:03d}_depth.png"),
                        to_uint8(depth_image(out["depth"], scene.near, scene.far)))
    keys = [k for k in per_image[0] if k != "index"]
    result = {"split": split, "num_images": len(idx), "step": step,
              **{k: float(np.mean([p[k] for p in per_image])) for k in keys},
              "seconds_per_image": seconds / len(idx),
              "mlp_points_per_image": points / len(idx),
              "kept_fraction": kept / max(points, 1),
              "per_image": per_image}
    if write:
        for path in (os.path.join(out_dir, "metrics.json"), os.path.join(run_dir, "metrics.json")):
            with open(path, "w") as f:
                json.dump(result, f, indent=2)
    result["images"] = images
    return result
