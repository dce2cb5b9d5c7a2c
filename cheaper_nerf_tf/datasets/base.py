"""The one Scene type every loader returns, and small shared helpers."""

from __future__ import annotations

import dataclasses
import os
from typing import Dict, Optional

import numpy as np

from cheaper_nerf_tf.errors import DataError


@dataclasses.dataclass
class Scene:
    """A captured scene, ready for ray generation.

    Attributes:
      images: [N, H, W, 3] float32 in [0, 1], composited over `background` where the
        source had alpha.
      poses: [N, 4, 4] float32 camera-to-world, OpenGL convention (x right, y up, the
        camera looks along -z).
      height, width: image size in pixels.
      focal: focal length in pixels, for the images actually loaded.
      near, far: ray bounds in world units (in NDC space when `ndc` is true: 0 and 1).
      splits: {'train', 'val', 'test'} -> int64 index arrays into images.
      background: [3] float32, the colour composited behind the scene.
      name: the scene name, for logs.
      ndc: rays are mapped to normalized device coordinates (forward-facing LLFF).
      render_poses: [M, 4, 4] a camera path for videos (orbit or spiral), if known.
      aabb: [2, 3] a world-space box that holds the scene's content, if known.
    """

    images: np.ndarray
    poses: np.ndarray
    height: int
    width: int
    focal: float
    near: float
    far: float
    splits: Dict[str, np.ndarray]
    background: np.ndarray
    name: str = "scene"
    ndc: bool = False
    render_poses: Optional[np.ndarray] = None
    aabb: Optional[np.ndarray] = None

    def split_images(self, split: str) -> np.ndarray:
        return self.images[self.splits[split]]

    def split_poses(self, split: str) -> np.ndarray:
        return self.poses[self.splits[split]]

    def summary(self) -> str:
        counts = ", ".join(f"{k} {len(v)}" for k, v in self.splits.items())
        return (f"{self.name}: {self.height}x{self.width}, focal {self.focal:.2f}, "
                f"near {self.near:.3g} far {self.far:.3g}{' (NDC)' if self.ndc else ''}, {counts}")


def require_dir(path: str, what: str, fix: str) -> None:
    if not os.path.isdir(path):
        raise DataError(f"{what} not found: {path} ({fix})")


def require_file(path: str, what: str, fix: str) -> None:
    if not os.path.isfile(path):
        raise DataError(f"{what} not found: {path} ({fix})")


def read_image(path: str) -> np.ndarray:
    """Read an 8-bit PNG/JPG as float32 in [0, 1], [H, W, C]."""
    import imageio.v3 as iio

    try:
        img = iio.imread(path)
    except FileNotFoundError:
        raise DataError(f"image not found: {path} (check the frame's file_path)") from None
    except Exception as e:  # imageio raises many types for corrupt files
        raise DataError(f"cannot read image {path}: {e}") from None
    if img.ndim == 2:
        img = img[..., None]
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    return img.astype(np.float32) / scale


def area_downscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Block-mean downscale [H, W, C] by an integer factor (an area resize)."""
    if factor == 1:
        return img
    h, w, c = img.shape
    if h % factor or w % factor:
        raise DataError(f"image size {h}x{w} is not divisible by --downscale={factor}")
    return img.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))
