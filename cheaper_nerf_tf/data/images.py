"""A scene's images as uint8, each read from disk on its first use.

An 800x800 Blender scene holds 400 images: 3.1 GB as float32 arrays, 0.77 GB as uint8,
and a training run that never renders the test split needs only the 100 training
images (0.19 GB) and the held-out view it logs. ImageSet keeps uint8 and reads lazily;
indexing it gives float32 in [0, 1] as the rest of the pipeline expects.
"""

from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from cheaper_nerf_tf.errors import DataError, first_line
from cheaper_nerf_tf.rendering.images import to_uint8


def header_size(path: str) -> Tuple[int, int]:
    """(height, width) of an image file from its header, without decoding the pixels."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise DataError(f"image not found: {path} (check the frame's file_path)") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise DataError(f"cannot read image {path}: {first_line(e)}") from None
    return int(h), int(w)


def check_sizes(paths: Sequence[str], factor: int = 1) -> Tuple[int, int]:
    """The one (height, width) of every image in paths (headers only), or a DataError
    naming two that differ or a size the downscale factor does not divide."""
    first: Optional[Tuple[Tuple[int, int], str]] = None
    for p in paths:
        size = header_size(p)
        if first is None:
            first = (size, p)
        elif size != first[0]:
            (h0, w0), p0 = first
            raise DataError(f"{p} is {size[0]}x{size[1]} but {p0} is {h0}x{w0}: all images "
                            "of a scene must have one size")
    if first is None:
        raise DataError("a scene needs at least one image")
    h, w = first[0]
    if h % factor or w % factor:
        raise DataError(f"image size {h}x{w} is not divisible by --downscale={factor}")
    return h // factor, w // factor


class ImageSet:
    """N images of one size, indexed like a float32 array [N, H, W, 3] in [0, 1].

    Each image is held as uint8 [H, W, 3] once read (images.to_uint8: the nearest of 256
    levels; 8-bit sources are exact, composited or downscaled pixels move by at most
    1/510); `read(i)` makes image i (float in
    [0, 1], [H, W, 3]) the first time it is needed. `uint8(indices)` gives the stored
    form for the training batcher, which converts per batch.
    """

    def __init__(self, n: int, height: int, width: int,
                 read: Callable[[int], np.ndarray]):
        self._n, self._h, self._w = int(n), int(height), int(width)
        self._read = read
        self._cache: Dict[int, np.ndarray] = {}

    # --- array-like -----------------------------------------------------------------------
    @property
    def shape(self) -> Tuple[int, int, int, int]:
        return (self._n, self._h, self._w, 3)

    dtype = np.dtype(np.float32)
    ndim = 4

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, key):
        """float32 in [0, 1]: an int gives [H, W, 3]; a slice, list or array [K, H, W, 3];
        a tuple indexes the result further (images[0, :2] is images[0][:2])."""
        rest = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        if isinstance(key, (int, np.integer)):
            out = self._image(int(key)).astype(np.float32) / 255.0
            return out[rest] if rest else out
        out = self.uint8(self._indices(key)).astype(np.float32) / 255.0
        return out[(slice(None),) + rest] if rest else out

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    # --- stored form ----------------------------------------------------------------------
    def uint8(self, indices, cache: bool = True) -> np.ndarray:
        """The stored images at indices, uint8 [K, H, W, 3]. cache=False reads the ones
        not yet resident without keeping them (the batcher keeps its own copy)."""
        idx = self._indices(indices)
        out = np.empty((len(idx), self._h, self._w, 3), np.uint8)
        for k, i in enumerate(idx):
            out[k] = self._image(i, cache)
        return out

    def load(self, indices) -> None:
        """Read the images at indices into memory now (and check them)."""
        for i in self._indices(indices):
            self._image(i)

    def release(self, indices) -> None:
        """Forget the images at indices (read again from disk when next used): for a
        split that now lives elsewhere, such as the training images in the batcher."""
        for i in self._indices(indices):
            self._cache.pop(i, None)

    @property
    def resident_bytes(self) -> int:
        """Bytes of images held in memory now."""
        return sum(a.nbytes for a in self._cache.values())

    def _indices(self, key) -> List[int]:
        if isinstance(key, slice):
            return list(range(*key.indices(self._n)))
        idx = np.asarray(key)
        if idx.dtype == np.bool_:
            idx = np.nonzero(idx)[0]
        idx = idx.astype(np.int64).reshape(-1)
        idx = np.where(idx < 0, idx + self._n, idx)
        if len(idx) and (idx.min() < 0 or idx.max() >= self._n):
            raise IndexError(f"image index out of range for {self._n} images")
        return idx.tolist()

    def _image(self, i: int, cache: bool = True) -> np.ndarray:
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"image {i} out of range for {self._n} images")
        if i in self._cache:
            return self._cache[i]
        img = np.asarray(self._read(i))
        img = img if img.dtype == np.uint8 else to_uint8(img)
        if img.shape != (self._h, self._w, 3):
            raise DataError(f"image {i} reads as {img.shape}, expected "
                            f"{(self._h, self._w, 3)}: all images of a scene must have one size")
        if cache:
            self._cache[i] = img
        return img


class Split:
    """Some images of an ImageSet, handed over one at a time: take(k) gives the k-th as
    uint8 [H, W, 3] and forgets it in the ImageSet, so a copy made image by image (the
    batcher's) never holds the split twice."""

    def __init__(self, images: ImageSet, indices):
        self.images, self.indices = images, images._indices(indices)
        self.shape = (len(self.indices),) + images.shape[1:]
        self.dtype = np.dtype(np.uint8)

    def take(self, k: int) -> np.ndarray:
        i = self.indices[k]
        img = self.images._image(i, cache=False)
        self.images.release([i])
        return img

