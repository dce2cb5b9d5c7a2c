"""What a capture's cameras see, and the coordinates each kind of scene is trained in.

    forward   every camera looks within FORWARD_DEGREES of their mean direction (LLFF):
              NDC where the layout gives depth bounds (poses_bounds.npy), else as 360
    360       the cameras walk around something with the room behind it: the scene is
              unbounded, and the fields see it through a contraction (fields/contraction.py)
    object    an object in a known box, the rest empty (Blender's scenes, transparent
              backgrounds): rays clipped to the box

normalise() puts a 360 capture (or an object's) where its contraction expects it, as
nerfstudio and mip-NeRF 360 do: the point nearest every camera's optical axis (the thing
walked around) at the origin, the cameras' mean up as +z, and the cameras inside the
cube [-1, 1]^3 (scaled by their largest coordinate), which an L-infinity contraction
leaves as it is; beyond it space is squeezed, so far content still has a place in the
field. Rays then run from NEAR_360 to FAR (mip-NeRF 360's near of 0.2 and nerfacto's
far of 1000 in these units; nerfacto's own near, 0.05, left a white fog within a fifth
of the cameras that held-out views look through: on the fruit capture, 5 minutes of one
core each, 23.76 dB at 0.05 against 25.50 at 0.2 on the held-out patches); an object's
from NEAR (nerfacto's 0.05) or its box's nearest face.
"""

from __future__ import annotations

from typing import NamedTuple, Tuple

import numpy as np

from cheaper_nerf_tf.errors import DataError

KINDS = ("auto", "forward", "360", "object")
FORWARD_DEGREES = 45.0
NEAR, NEAR_360, FAR = 0.05, 0.2, 1000.0
UNIT_BOX = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], np.float32)


def view_directions(poses: np.ndarray) -> np.ndarray:
    """[N, 3] unit directions the cameras look along (-z of OpenGL camera-to-world)."""
    d = -np.asarray(poses, np.float64)[:, :3, 2]
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


def classify(poses: np.ndarray, has_alpha: bool = False) -> Tuple[str, str]:
    """(kind, why) of camera-to-world poses [N, 3 or 4, 4]: 'object' for transparent
    images, else 'forward' where every camera looks within FORWARD_DEGREES of the mean
    direction, else '360'."""
    if has_alpha:
        return "object", "the images have transparent pixels: an object over nothing"
    d = view_directions(poses)
    mean = d.mean(0)
    if np.linalg.norm(mean) < 1e-3:
        return "360", "the cameras look every way around"
    cos = np.clip(d @ (mean / np.linalg.norm(mean)), -1.0, 1.0)
    spread = float(np.degrees(np.arccos(cos)).max())
    if spread <= FORWARD_DEGREES:
        return "forward", (f"every camera looks within {spread:.0f} degrees of their mean "
                           f"direction (forward-facing: <= {FORWARD_DEGREES:.0f})")
    return "360", (f"the cameras' directions spread {spread:.0f} degrees from their mean "
                   f"(forward-facing is <= {FORWARD_DEGREES:.0f})")


def describe(given: str, found: str, why: str) -> str:
    """The line a loader prints about the kind it uses."""
    if given == "auto":
        return f"scene kind: {found} (from the cameras: {why}; --scene_kind= overrides)"
    return f"scene kind: {given} (--scene_kind; the cameras alone say {found}: {why})"


def without_bounds(kind: str, log) -> str:
    """The kind a layout without depth bounds (transforms.json, COLMAP) models: a
    forward-facing capture has no NDC there, so it trains unbounded, as a 360 one."""
    if kind == "forward":
        log("forward-facing, but this layout has no depth bounds for NDC: trained as an "
            "unbounded (360) scene, in contracted space")
        return "360"
    return kind


def focus_point(poses: np.ndarray) -> np.ndarray:
    """[3] the point nearest every camera's optical axis in the least-squares sense
    (what a walk around an object looks at); the cameras' mean where the axes are too
    close to parallel to meet."""
    poses = np.asarray(poses, np.float64)
    d, o = view_directions(poses), poses[:, :3, 3]
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # onto each axis's normal plane
    a, b = proj.sum(0), np.einsum("nij,nj->i", proj, o)
    mean = o.mean(0)
    if np.linalg.cond(a) > 1e6:
        return mean
    p = np.linalg.solve(a, b)
    spread = np.linalg.norm(o - mean, axis=-1).max()
    return p if np.linalg.norm(p - mean) <= 3.0 * max(spread, 1e-9) else mean


class Normalised(NamedTuple):
    """A capture's cameras in the coordinates it is trained in: poses [N, 4, 4] float32;
    near, far of every ray; aabb [2, 3] (the box of the object or of the cameras);
    render_poses [M, 4, 4] an orbit for make render; transform [4, 4] world -> these
    coordinates (a similarity: scale times rotation, then translation)."""

    poses: np.ndarray
    near: float
    far: float
    aabb: np.ndarray
    render_poses: np.ndarray
    transform: np.ndarray


def normalise(poses: np.ndarray, kind: str) -> Normalised:
    """poses [N, 3 or 4, 4] camera-to-world (OpenGL) of a 360 capture, a forward one (as
    360: no depth bounds here) or an object: see the module docstring."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)) or \
            not np.all(np.isfinite(poses)):
        raise DataError(f"camera poses of shape {poses.shape}: expected finite [N, 4, 4]")
    centre = focus_point(poses) if kind != "forward" else poses[:, :3, 3].mean(0)
    up = poses[:, :3, 1].sum(0)
    if np.linalg.norm(up) < 1e-9:
        raise DataError("the cameras' up vectors cancel out: the capture has no up "
                        "direction to orbit about")
    z = up / np.linalg.norm(up)
    right = poses[0, :3, 0] - z * (poses[0, :3, 0] @ z)
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = right / np.linalg.norm(right)
    rot = np.stack([x, np.cross(z, x), z])  # rows: the new axes in world coordinates
    positions = (poses[:, :3, 3] - centre) @ rot.T
    scale = 1.0 / max(float(np.abs(positions).max()), 1e-9)
    transform = np.eye(4)
    transform[:3, :3] = scale * rot
    transform[:3, 3] = -scale * rot @ centre
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    out[:, :3, :3] = rot @ poses[:, :3, :3]
    out[:, :3, 3] = scale * positions
    if kind == "object":
        dist = np.linalg.norm(out[:, :3, 3], axis=-1)
        near, far = max(NEAR, float(dist.min()) - 3 ** 0.5), float(dist.max()) + 3 ** 0.5
    else:
        near, far = NEAR_360, FAR
    return Normalised(out.astype(np.float32), near, far, UNIT_BOX.copy(),
                      orbit(out).astype(np.float32), transform)


def orbit(poses: np.ndarray, frames: int = 120) -> np.ndarray:
    """[frames, 4, 4] cameras on a circle about +z through the origin, at the cameras'
    mean height and mean distance from the axis, each looking at the origin."""
    from cheaper_nerf_tf.rendering.rays import look_at

    pos = np.asarray(poses, np.float64)[:, :3, 3]
    height = float(pos[:, 2].mean())
    radius = max(float(np.hypot(pos[:, 0], pos[:, 1]).mean()), 1e-3)
    out = []
    for th in np.linspace(0.0, 2.0 * np.pi, frames, endpoint=False):
        eye = np.array([radius * np.cos(th), radius * np.sin(th), height])
        out.append(look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0])))
    return np.stack(out)
