"""The browser's camera as the project's cameras, and back.

viser reports a camera as a rotation (wxyz quaternion) and position in OpenCV's
convention (x right, y down, the camera looks along +z), a vertical field of view and
the canvas size. The project's poses are OpenGL camera-to-world matrices (x right, y up,
looking along -z), as NeRF's datasets store them: the two differ by a flip of y and z.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
from viser.transforms import SO3

from cheaper_nerf_tf.rendering.images import Camera

# OpenCV camera axes -> OpenGL camera axes (and back: the flip is its own inverse)
FLIP_YZ = np.diag([1.0, -1.0, -1.0])


def c2w_from_viewer(wxyz, position) -> np.ndarray:
    """The browser camera's rotation (OpenCV axes) and position -> an OpenGL
    camera-to-world matrix [4, 4] float32."""
    c2w = np.eye(4)
    c2w[:3, :3] = SO3(np.asarray(wxyz, np.float64)).as_matrix() @ FLIP_YZ
    c2w[:3, 3] = np.asarray(position, np.float64)
    return c2w.astype(np.float32)


def viewer_from_c2w(c2w) -> Tuple[np.ndarray, np.ndarray]:
    """An OpenGL camera-to-world matrix [4, 4] -> (wxyz, position) in the browser's
    (OpenCV) axes, for drawing the training cameras or placing the browser camera."""
    c2w = np.asarray(c2w, np.float64)
    return SO3.from_matrix(c2w[:3, :3] @ FLIP_YZ).wxyz, c2w[:3, 3].copy()


def fov_y(height: int, focal: float) -> float:
    """The vertical field of view (radians) of an image height and focal in pixels."""
    return float(2.0 * np.arctan(0.5 * height / focal))


def view_camera(fov: float, aspect: float, height: int, scene) -> Camera:
    """The Camera of a browser view: vertical field of view fov (radians), aspect
    (width / height), rendered `height` pixels tall; for an NDC scene its rays go through
    the scene's own NDC mapping, as in training."""
    height = max(int(height), 1)
    width = max(int(round(height * aspect)), 1)
    focal = 0.5 * height / np.tan(0.5 * fov)
    return Camera(height=height, width=width, focal=float(focal), ndc=bool(scene.ndc),
                  ndc_intrinsics=(scene.height, scene.width, float(scene.focal)))
