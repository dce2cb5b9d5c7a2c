"""The one Scene type every loader returns, and small shared helpers."""

from __future__ import annotations

import dataclasses
import os
from typing import Dict, Optional, Union

import numpy as np

from cheaper_nerf_tf.data.cameras import Intrinsics
from cheaper_nerf_tf.data.images import ImageSet
from cheaper_nerf_tf.errors import DataError, first_line


@dataclasses.dataclass
class Scene:
    """A captured scene, ready for ray generation.

    Attributes:
      images: [N, H, W, 3], composited over `background` where the source had alpha:
        an images.ImageSet (uint8, read on first use; indexing gives float32 in [0, 1])
        or any float32 array of that shape.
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
      aabb: [2, 3] a world-space box that holds the scene's content, if known (a 360
        scene's: the cube its cameras are in, which its contraction leaves as it is).
      kind: 'object', 'forward' or '360' (data/scene_kind.py).
      intrinsics: the camera's model (data/cameras.py) where it is not NeRF's centred
        pinhole of `focal` (a real capture's principal point, two focal lengths, lens
        distortion); None: the pinhole.
    """

    images: Union[ImageSet, np.ndarray]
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
    kind: str = "object"
    intrinsics: Optional[Intrinsics] = None

    def directions(self) -> Optional[np.ndarray]:
        """[H, W, 3] float32 camera-space ray directions (OpenGL axes, z = -1) through
        every pixel centre where the camera is not the centred pinhole; None where it is
        (rays.camera_directions computes those)."""
        intr = self.intrinsics
        if intr is None or intr.is_centred_pinhole():
            return None
        return intr.directions()

    def downscaled(self, factor: int) -> "Scene":
        """The same cameras at 1/factor of the size (focal scaled alike, as NeRF's half_res
        does), images area-averaged when first used; factor 1 is the scene itself."""
        if factor <= 1:
            return self
        h, w = max(self.height // factor, 1), max(self.width // factor, 1)
        src = self.images

        def read(i: int) -> np.ndarray:
            img = src[i]
            if img.shape[0] == h * factor and img.shape[1] == w * factor:
                return area_downscale(img, factor)
            from skimage.transform import resize  # a size the factor does not divide

            return resize(img, (h, w), anti_aliasing=True).astype(np.float32)

        intr = None if self.intrinsics is None else self.intrinsics.resized(w, h)
        return dataclasses.replace(self, images=ImageSet(len(src), h, w, read), height=h,
                                   width=w, focal=self.focal * w / self.width,
                                   intrinsics=intr)

    def summary(self) -> str:
        counts = ", ".join(f"{k} {len(v)}" for k, v in self.splits.items())
        return (f"{self.name}: {self.height}x{self.width}, focal {self.focal:.2f}, "
                f"near {self.near:.3g} far {self.far:.3g}{' (NDC)' if self.ndc else ''}, "
                f"{self.kind}, {counts}")


def require_dir(path: str, what: str, fix: str) -> None:
    if not os.path.isdir(path):
        raise DataError(f"{what} not found: {path} ({fix})")


def require_file(path: str, what: str, fix: str) -> None:
    if not os.path.isfile(path):
        raise DataError(f"{what} not found: {path} ({fix})")


def read_image(path: str) -> np.ndarray:
    """Read an image as float32 in [0, 1], [H, W, 3] (RGB) or [H, W, 4] (RGBA).

    8- and 16-bit integer images are scaled by their range; grayscale becomes RGB (and
    grayscale + alpha RGBA); anything else (animated files, more channels, float data
    outside [0, 1]) is a DataError naming the file.
    """
    import imageio.v3 as iio

    try:
        img = np.asarray(iio.imread(path))
    except FileNotFoundError:
        raise DataError(f"image not found: {path} (check the frame's file_path)") from None
    except Exception as e:  # imageio raises many types for corrupt files
        raise DataError(f"cannot read image {path}: {first_line(e)}") from None
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[-1] not in (1, 2, 3, 4) or min(img.shape[:2]) < 1:
        raise DataError(f"{path} has shape {img.shape}: expected one grayscale, RGB or RGBA "
                        "image (not an animation or a multi-channel stack)")
    if img.dtype == np.bool_:
        img = img.astype(np.float32)
    elif np.issubdtype(img.dtype, np.integer):
        img = img.astype(np.float32) / float(np.iinfo(img.dtype).max)
    elif np.issubdtype(img.dtype, np.floating):
        img = img.astype(np.float32)
        if not np.all(np.isfinite(img)) or img.min() < 0 or img.max() > 1:
            raise DataError(f"{path} holds floating-point values outside [0, 1]: save it as "
                            "an 8- or 16-bit PNG")
    else:
        raise DataError(f"{path} has pixel type {img.dtype}: expected 8- or 16-bit integers")
    if img.shape[-1] in (1, 2):  # grayscale (+ alpha)
        img = np.concatenate([np.repeat(img[..., :1], 3, -1), img[..., 1:]], -1)
    return img


def composite(img: np.ndarray, background: float, path: str) -> np.ndarray:
    """Straight (non-premultiplied) RGBA [H, W, 4] -> RGB over a grey level in [0, 1];
    RGB [H, W, 3] passes through."""
    if img.shape[-1] == 3:
        return img
    if img.shape[-1] != 4:
        raise DataError(f"{path} has {img.shape[-1]} channels; expected RGB or RGBA")
    rgb, alpha = img[..., :3], img[..., 3:]
    return rgb * alpha + background * (1.0 - alpha)


def finite_matrix(value, shape, what: str) -> np.ndarray:
    """value as a float64 array of `shape`, or a DataError saying what is wrong."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{what} is not a {'x'.join(map(str, shape))} matrix of numbers") from None
    if arr.size != int(np.prod(shape)):
        raise DataError(f"{what} has {arr.size} numbers; expected a "
                        f"{'x'.join(map(str, shape))} matrix")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{what} holds NaN or Inf")
    return arr


def area_downscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Block-mean downscale [H, W, C] by an integer factor (an area resize)."""
    if factor == 1:
        return img
    h, w, c = img.shape
    if h % factor or w % factor:
        raise DataError(f"image size {h}x{w} is not divisible by --downscale={factor}")
    return img.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))
