"""Camera models of real captures: a pinhole with its own principal point and focal
lengths, and the lens distortion capture tools estimate (COLMAP's and OpenCV's models),
as pure numpy. A pixel's ray goes through the model's inverse:

    pixel (u, v) -> distorted normalised (x_d, y_d) = ((u - cx) / fx, (v - cy) / fy)
                 -> undistorted (x, y): the root of distort(x, y) = (x_d, y_d)
                 -> camera-space direction (x, -y, -1)      (OpenGL axes, as the poses')

OPENCV (k1, k2, k3 radial, p1, p2 tangential), with r^2 = x^2 + y^2:
    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
OPENCV_FISHEYE (k1..k4 on the angle theta = atan(r)):
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    (x_d, y_d) = theta_d / r (x, y)

Both inverses are Newton's method in float64 from the distorted point (OpenCV's own
undistortPoints iterates the same fixed point); a pixel whose iteration does not settle
(far outside the calibrated image) is a DataError rather than a wrong ray. The tables
are computed once per camera and image size: a [H, W, 3] float32 array of camera-space
directions that the ray batcher and the image renderer look up.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Tuple

import numpy as np

from cheaper_nerf_tf.errors import DataError

MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE")
NEWTON_STEPS = 20
SETTLED = 1e-9  # the residual, in normalised image units, a root must reach


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """A camera's intrinsics in pixels of an image `width` x `height`.

    dist: (k1, k2, k3, k4, p1, p2); a model uses the ones it has (OPENCV: k1, k2, k3,
    p1, p2; OPENCV_FISHEYE: k1..k4; RADIAL: k1, k2; SIMPLE_RADIAL: k1), the rest are 0.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "PINHOLE"
    dist: Tuple[float, ...] = (0.0,) * 6

    def __post_init__(self):
        if self.model not in MODELS:
            raise DataError(f"camera model {self.model!r} is not one this project reads: "
                            f"use one of {', '.join(MODELS)}")
        vals = (self.fx, self.fy, self.cx, self.cy) + tuple(self.dist)
        if len(self.dist) != 6 or not np.all(np.isfinite(vals)) or self.fx <= 0 or \
                self.fy <= 0 or self.width < 1 or self.height < 1:
            raise DataError(f"camera intrinsics {self} are not finite, positive focal "
                            "lengths over a non-empty image")

    @property
    def fisheye(self) -> bool:
        return self.model == "OPENCV_FISHEYE"

    @property
    def distorted(self) -> bool:
        return any(self.dist)

    def is_centred_pinhole(self) -> bool:
        """No distortion, one focal length, the principal point at the image centre: the
        rays NeRF's own formula gives (rays.camera_directions)."""
        return (not self.distorted and abs(self.fx - self.fy) <= 1e-6 * self.fx
                and abs(self.cx - 0.5 * self.width) <= 1e-6 * self.width
                and abs(self.cy - 0.5 * self.height) <= 1e-6 * self.height)

    def resized(self, width: int, height: int) -> "Intrinsics":
        """The same lens for the image resized to width x height (pixel units scale; the
        distortion lives in normalised units and does not)."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(self, width=int(width), height=int(height),
                                   fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx,
                                   cy=self.cy * sy)

    # --- the model, forward and inverse --------------------------------------------------
    def distort(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates (OpenCV axes) -> distorted ones."""
        k1, k2, k3, k4, p1, p2 = self.dist
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if self.fisheye:
            r = np.hypot(x, y)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
            return x * scale, y * scale
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)

    def undistort(self, xd: np.ndarray, yd: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """The inverse of distort: Newton's method with a numerical Jacobian, float64."""
        xd, yd = np.asarray(xd, np.float64), np.asarray(yd, np.float64)
        if not self.distorted:
            return xd.copy(), yd.copy()
        x, y, h = xd.copy(), yd.copy(), 1e-7
        for _ in range(NEWTON_STEPS):
            fx, fy = self.distort(x, y)
            ex, ey = fx - xd, fy - yd
            ax, ay = self.distort(x + h, y)
            bx, by = self.distort(x, y + h)
            j00, j10, j01, j11 = (ax - fx) / h, (ay - fy) / h, (bx - fx) / h, (by - fy) / h
            det = j00 * j11 - j01 * j10
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            x = x - (j11 * ex - j01 * ey) / det
            y = y - (-j10 * ex + j00 * ey) / det
        fx, fy = self.distort(x, y)
        residual = np.max(np.hypot(fx - xd, fy - yd), initial=0.0)
        if not np.isfinite(residual) or residual > SETTLED:
            raise DataError(f"the {self.model} distortion {self.dist} cannot be inverted over "
                            f"the image (residual {residual:.2g}): check the capture's "
                            "k1, k2, p1, p2 (they hold for the image size they were "
                            "calibrated at)")
        return x, y

    def directions(self) -> np.ndarray:
        """[height, width, 3] float32 camera-space directions (OpenGL axes, z = -1, not
        normalised) through every pixel centre (computed once per camera: read-only)."""
        return _directions(self)

    def _directions(self) -> np.ndarray:
        v, u = np.meshgrid(np.arange(self.height, dtype=np.float64) + 0.5,
                           np.arange(self.width, dtype=np.float64) + 0.5, indexing="ij")
        x, y = self.undistort((u - self.cx) / self.fx, (v - self.cy) / self.fy)
        return np.stack([x, -y, -np.ones_like(x)], -1).astype(np.float32)

    def project(self, dirs: np.ndarray) -> np.ndarray:
        """Camera-space directions [..., 3] (OpenGL axes, in front: z < 0) -> pixel
        coordinates [..., 2] (u, v), through the distortion: the forward model."""
        dirs = np.asarray(dirs, np.float64)
        x, y = dirs[..., 0] / -dirs[..., 2], -dirs[..., 1] / -dirs[..., 2]
        xd, yd = self.distort(x, y)
        return np.stack([xd * self.fx + self.cx, yd * self.fy + self.cy], -1)


@functools.lru_cache(maxsize=8)
def _directions(intr: Intrinsics) -> np.ndarray:
    table = intr._directions()
    table.flags.writeable = False
    return table


def pinhole(width: int, height: int, focal: float) -> Intrinsics:
    """NeRF's camera: one focal length, the principal point at the centre."""
    return Intrinsics(int(width), int(height), float(focal), float(focal), 0.5 * width,
                      0.5 * height)


def from_colmap(model: str, width: int, height: int, params) -> Intrinsics:
    """COLMAP's camera parameters (its cameras.txt order) as Intrinsics."""
    p = [float(v) for v in params]
    need = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
            "OPENCV_FISHEYE": 8}
    if model not in need:
        raise DataError(f"COLMAP camera model {model} is not one this project reads: "
                        f"undistort the images first (colmap image_undistorter) or use one "
                        f"of {', '.join(need)}")
    if len(p) != need[model]:
        raise DataError(f"COLMAP camera model {model} has {len(p)} parameters; expected "
                        f"{need[model]}")
    zero = [0.0] * 6
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        return Intrinsics(width, height, f, f, cx, cy, "PINHOLE")
    if model == "PINHOLE":
        return Intrinsics(width, height, *p, model="PINHOLE")
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy, *k = p
        dist = (k + [0.0, 0.0])[:2] + zero[2:]
        return Intrinsics(width, height, f, f, cx, cy, "OPENCV", tuple(dist))
    fx, fy, cx, cy, a, b, c, d = p
    if model == "OPENCV":  # k1, k2, p1, p2
        return Intrinsics(width, height, fx, fy, cx, cy, "OPENCV", (a, b, 0.0, 0.0, c, d))
    return Intrinsics(width, height, fx, fy, cx, cy, "OPENCV_FISHEYE", (a, b, c, d, 0.0, 0.0))
