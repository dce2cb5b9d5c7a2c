"""Score a split: render each of its views with a run's renderer, compare with the
photographs (PSNR, SSIM, LPIPS), write metrics.json and the rendered PNGs; or render a
preview for a person, unscored."""

from __future__ import annotations

import json
import os
import time
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from cheaper_nerf_tf.data import Scene
from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.evaluation import metrics
from cheaper_nerf_tf.progress import Eta, fmt_seconds
from cheaper_nerf_tf.rendering.images import depth_image, to_uint8

# the fewest views a figure is quoted on (every 8th of a synthetic scene's 200 test views)
MIN_QUOTED_VIEWS = 25


def quoted_positions(n: int, stride: int) -> List[int]:
    """Positions in a split of n views that a figure is quoted on: every stride-th (all of
    them where that leaves fewer than MIN_QUOTED_VIEWS, or stride <= 1)."""
    every = list(range(0, n, max(int(stride), 1)))
    return every if len(every) >= MIN_QUOTED_VIEWS else list(range(n))


def _split_views(scene: Scene, split: str, indices: Optional[Sequence[int]],
                 max_images: int) -> np.ndarray:
    """The scene indices of a split's views: at positions `indices`, else the first
    max_images, else all."""
    if split not in scene.splits or not len(scene.splits[split]):
        raise UserError(f"the scene has no '{split}' split: use one of "
                        f"{', '.join(k for k, v in scene.splits.items() if len(v))}")
    idx = scene.splits[split]
    if indices is not None:
        return idx[np.asarray(indices, int)]
    return idx[:max_images] if max_images else idx


def _announce(log, n: int, what: str, scene: Scene, rays_per_second: Optional[float]) -> None:
    rays = n * scene.height * scene.width
    pace = (f"; at most about {fmt_seconds(rays / rays_per_second)} at training's "
            f"{rays_per_second:.0f} rays/s" if rays_per_second else "")
    log(f"rendering {n} {what} at {scene.height}x{scene.width} ({rays} rays{pace})")


def _write_view(out_dir: str, n: int, rgb: np.ndarray, depth: np.ndarray,
                scene: Scene) -> None:
    import imageio.v3 as iio

    iio.imwrite(os.path.join(out_dir, f"{n:03d}_rgb.png"), to_uint8(rgb))
    iio.imwrite(os.path.join(out_dir, f"{n:03d}_depth.png"),
                to_uint8(depth_image(depth, scene.near, scene.far, scene.kind == "360")))


def preview(render: Callable[[np.ndarray], Dict], scene: Scene, out_dir: str,
            split: str = "test", indices: Optional[Sequence[int]] = None,
            max_images: int = 0, log: Optional[Callable[[str], None]] = None,
            rays_per_second: Optional[float] = None) -> int:
    """Render a split's views for a person to look at into out_dir (PNGs), unscored: a
    downscaled render is a preview, not a score (its PSNR reads several dB above the
    full-size one). Returns the number of views."""
    idx = _split_views(scene, split, indices, max_images)
    os.makedirs(out_dir, exist_ok=True)
    log = log or (lambda line: None)
    _announce(log, len(idx), f"{split} views (a preview, not a score)", scene, rays_per_second)
    eta = Eta(len(idx), f"{split} preview", log)
    for n, i in enumerate(idx):
        out = render(scene.poses[i])
        _write_view(out_dir, n, np.clip(out["rgb"], 0.0, 1.0), out["depth"], scene)
        eta.advance()
    return len(idx)


def evaluate(render: Callable[[np.ndarray], Dict], scene: Scene, run_dir: str, step: int,
             split: str = "test", out_dir: Optional[str] = None, max_images: int = 0,
             with_lpips: bool = True, write: bool = True,
             indices: Optional[Sequence[int]] = None, nets=("vgg", "alex"),
             log: Optional[Callable[[str], None]] = None,
             rays_per_second: Optional[float] = None) -> Dict:
    """Render a split with render(c2w), score it, write metrics.json and PNGs.

    indices: positions within the split to score (default: the first max_images, or
    all). Writes into out_dir (default <run_dir>/eval_<split>) and <run_dir>/metrics.json.
    log: where the up-front cost (rays; seconds at rays_per_second, the run's training
    pace, where known) and one line per view with an ETA go (default: nowhere).
    Returns the metrics.json dict; "per_image" holds each image's scores and "images"
    (not written) the rendered rgb arrays.
    """
    idx = _split_views(scene, split, indices, max_images)
    out_dir = out_dir or os.path.join(run_dir, f"eval_{split}")
    if write:
        os.makedirs(out_dir, exist_ok=True)
    per_image, seconds, points, composited, images = [], 0.0, 0, 0, []
    eta = Eta(len(idx), f"{split} view", log or (lambda line: None))
    if log:
        _announce(log, len(idx), f"{split} views", scene, rays_per_second)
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
        points += out["mlp_points"]
        composited += out["composited"]
        eta.advance(f"PSNR {m['psnr']:.2f}, {out['mlp_points'] / out['rgb'].size * 3:.0f} "
                    "MLP points per ray")
        if write:
            _write_view(out_dir, n, pred, out["depth"], scene)
    keys = [k for k in per_image[0] if k != "index"]
    result = {"split": split, "num_images": len(idx), "step": step,
              "size": [scene.height, scene.width],
              **{k: float(np.mean([p[k] for p in per_image])) for k in keys},
              "seconds_per_image": seconds / len(idx),
              "mlp_points_per_image": points / len(idx),
              "composited_fraction": composited / max(points, 1),
              "per_image": per_image}
    if write:
        for path in (os.path.join(out_dir, "metrics.json"), os.path.join(run_dir, "metrics.json")):
            with open(path, "w") as f:
                json.dump(result, f, indent=2)
    result["images"] = images
    return result
