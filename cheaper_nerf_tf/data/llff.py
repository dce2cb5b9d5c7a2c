"""LLFF forward-facing scenes: poses_bounds.npy and images_<factor>/."""

from __future__ import annotations

import os

import numpy as np

from cheaper_nerf_tf.data import scene_kind
from cheaper_nerf_tf.data.base import (
    Scene,
    composite,
    read_image,
    require_dir,
    require_file,
)
from cheaper_nerf_tf.data.images import ImageSet, check_sizes
from cheaper_nerf_tf.errors import DataError, first_line

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
NDC_AABB = np.array([[-1.5, -1.5, -1.0], [1.5, 1.5, 1.0]], np.float32)


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def view_matrix(z: np.ndarray, up: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """[3, 4] camera-to-world whose back axis is z, roughly aligned to up, at pos."""
    z = _normalize(z)
    x = _normalize(np.cross(up, z))
    y = _normalize(np.cross(z, x))
    return np.stack([x, y, z, pos], axis=1)


def average_pose(poses: np.ndarray) -> np.ndarray:
    """[3, 4] mean camera of poses [N, 3, 4]: mean centre, summed back and up axes."""
    return view_matrix(poses[:, :3, 2].sum(0), poses[:, :3, 1].sum(0), poses[:, :3, 3].mean(0))


def _to_44(p34: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), p34.shape[:-2] + (1, 1))
    out[..., :3, :4] = p34
    return out


def recenter(poses: np.ndarray) -> np.ndarray:
    """Express poses [N, 3, 4] relative to their average camera."""
    return (np.linalg.inv(_to_44(average_pose(poses))) @ _to_44(poses))[:, :3, :4]


def spherify(poses: np.ndarray, bounds: np.ndarray):
    """Centre 360-degree captures on the point closest to all optical axes, radius 1.

    Returns (poses [N, 3, 4], bounds [N, 2], render_poses [M, 4, 4]).
    """
    d, o = poses[:, :3, 2:3], poses[:, :3, 3:4]
    a = np.eye(3) - d * np.transpose(d, [0, 2, 1])  # projectors orthogonal to each axis
    b = -a @ o
    center = np.squeeze(-np.linalg.inv((np.transpose(a, [0, 2, 1]) @ a).mean(0)) @ b.mean(0))
    up = _normalize((poses[:, :3, 3] - center).mean(0))
    x = _normalize(np.cross([0.1, 0.2, 0.3], up))
    y = _normalize(np.cross(up, x))
    c2w = np.stack([x, y, up, center], 1)
    reset = (np.linalg.inv(_to_44(c2w)) @ _to_44(poses))[:, :3, :4]
    radius = np.sqrt(np.mean(np.sum(reset[:, :3, 3] ** 2, -1)))
    reset[:, :3, 3] /= radius
    bounds = bounds / radius
    height = np.mean(reset[:, 2, 3])
    ring = np.sqrt(max(1.0 - height ** 2, 1e-6))
    render = []
    for th in np.linspace(0.0, 2.0 * np.pi, 120, endpoint=False):
        cam = np.array([ring * np.cos(th), ring * np.sin(th), height])
        render.append(_to_44(view_matrix(cam - np.array([0, 0, height]), [0, 0, -1.0], cam)))
    return reset, bounds, np.stack(render)


def spiral_path(poses: np.ndarray, bounds: np.ndarray, n_frames: int = 120, n_rots: int = 2,
                z_rate: float = 0.5) -> np.ndarray:
    """A spiral of [n_frames, 4, 4] cameras around the average pose, focused on the scene."""
    c2w = average_pose(poses)
    up = _normalize(poses[:, :3, 1].sum(0))
    close, far = bounds.min() * 0.9, bounds.max() * 5.0
    focus = 1.0 / ((1.0 - 0.75) / close + 0.75 / far)
    radii = np.percentile(np.abs(poses[:, :3, 3]), 90, 0)
    out = []
    for th in np.linspace(0.0, 2.0 * np.pi * n_rots, n_frames, endpoint=False):
        c = c2w @ (np.array([np.cos(th), -np.sin(th), -np.sin(th * z_rate), 1.0])
                   * np.append(radii, 1.0))
        z = _normalize(c - c2w @ np.array([0, 0, -focus, 1.0]))
        out.append(_to_44(view_matrix(z, up, c)))
    return np.stack(out)


def load_llff(root: str, *, factor: int = 8, llffhold: int = 8, do_spherify: bool = False,
              ndc: bool = True, bd_factor: float = 0.75, name: str = "", kind: str = "auto",
              log=print) -> Scene:
    """Load an LLFF scene.

    Steps, as in the NeRF reference: LLFF's [down, right, back] rotation columns become
    [right, up, back]; the scene is scaled so the nearest bound is 1 / bd_factor;
    poses are recentred on their average (or spherified); every llffhold-th image is the
    test (and val) split. The focal length in poses_bounds.npy is for the full-size
    images; it is scaled by the width of the images actually read.

    kind (data/scene_kind.py; 'auto': from the cameras): a forward-facing scene is
    recentred (NDC with ndc, or spherified with do_spherify, the reference's options);
    a 360 one (or an object) is normalised as scene_kind.normalise says, without NDC,
    and the depth bounds are not used.

    Returns:
      A Scene; with ndc, near/far are 0/1 in NDC (rays are mapped by rays.ndc_rays with
      near plane 1).
    """
    require_dir(root, "scene folder",
                "download it as data/README.md says, or point --data_dir / DATA_DIR at it")
    pb_path = os.path.join(root, "poses_bounds.npy")
    arr = read_poses_bounds(pb_path)
    images = _image_set(root, factor, arr.shape[0], pb_path)
    _, h, w, _ = images.shape
    poses, bounds, focal = _llff_cameras(arr, w, pb_path, bd_factor)
    found, why = scene_kind.classify(poses)
    chosen = found if kind == "auto" else kind
    if not do_spherify:  # the reference's spherify keeps its own meaning: a box to give
        log(scene_kind.describe(kind, found, why))
    if chosen != "forward" and not do_spherify:
        return _normalised_scene(root, images, poses, focal, llffhold, name, chosen)
    if do_spherify:
        poses34, bounds, render_poses = spherify(poses, bounds)
    else:
        poses34 = recenter(poses)
        render_poses = spiral_path(poses34, bounds)
    if not (np.all(np.isfinite(poses34)) and np.all(np.isfinite(bounds))
            and np.all(np.isfinite(render_poses))):
        raise DataError(f"{pb_path} gives degenerate camera poses (zero or parallel axes): "
                        "the rotations must be proper 3x3 rotations")
    train, test = held_out(len(images), llffhold)
    images.load(train)  # every run trains: read (and check) those now
    use_ndc = ndc and not do_spherify
    near, far = (0.0, 1.0) if use_ndc else (float(bounds.min() * 0.9), float(bounds.max()))
    # In NDC the reference camera's frustum is [-1, 1]^3; the other training cameras' rays
    # reach a little past its sides, hence the margin in x and y. Without NDC (spherify)
    # the content's extent is not known: cheaper_occ then asks for --aabb.
    aabb = NDC_AABB if use_ndc else None
    return Scene(images=images, poses=_to_44(poses34).astype(np.float32), height=int(h),
                 width=int(w), focal=focal, near=near, far=far,
                 splits={"train": train, "val": test, "test": test},
                 background=np.zeros(3, np.float32),
                 name=name or os.path.basename(os.path.normpath(root)), ndc=use_ndc,
                 render_poses=render_poses.astype(np.float32), aabb=aabb,
                 kind="forward" if use_ndc else "object")


def held_out(n: int, llffhold: int):
    """(train, test) indices of n images: every llffhold-th is held out."""
    if llffhold <= 0:
        raise DataError(f"--llffhold={llffhold} must be >= 1 (every llffhold-th image is "
                        "held out)")
    test = np.arange(n)[::llffhold]
    return np.setdiff1d(np.arange(n), test), test


def _normalised_scene(root, images, poses, focal, llffhold, name, kind) -> Scene:
    """An LLFF-layout capture that is not forward-facing (a walk around something, as
    make poses writes it): normalised cameras (scene_kind.normalise), no NDC."""
    norm = scene_kind.normalise(poses, kind)
    train, test = held_out(len(images), llffhold)
    images.load(train)
    return Scene(images=images, poses=norm.poses, height=images.shape[1],
                 width=images.shape[2], focal=focal, near=norm.near, far=norm.far,
                 splits={"train": train, "val": test, "test": test},
                 background=np.zeros(3, np.float32),
                 name=name or os.path.basename(os.path.normpath(root)),
                 render_poses=norm.render_poses, aabb=norm.aabb, kind=kind)


def read_poses_bounds(pb_path: str) -> np.ndarray:
    """poses_bounds.npy as float64 [N, 17], checked: one line naming the file and the
    fix where it is missing, not numeric, of another shape or not finite."""
    require_file(pb_path, "poses_bounds.npy", "an LLFF scene folder holds poses_bounds.npy "
                 "and images_<factor>/")
    try:
        # never pickle: an object array in a downloaded file could run code on load
        arr = np.load(pb_path, allow_pickle=False)
    except Exception as e:
        raise DataError(f"cannot read {pb_path} as a numeric .npy array "
                        f"({first_line(e)}): re-create it (imgs2poses) or re-download") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise DataError(f"{pb_path} holds {getattr(arr, 'dtype', type(arr))} values; "
                        "expected real numbers (float32/float64)")
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] < 1:
        raise DataError(f"{pb_path} has shape {arr.shape}; expected [N, 17] (a 3x5 pose "
                        "matrix and 2 depth bounds per image)")
    arr = arr.astype(np.float64)
    bad = np.where(~np.all(np.isfinite(arr), axis=1))[0]
    if len(bad):
        raise DataError(f"{pb_path} holds NaN or Inf in row(s) {bad[:5].tolist()}: every "
                        "pose and bound must be finite")
    return arr


def _image_set(root: str, factor: int, count: int, pb_path: str) -> ImageSet:
    """The scene's images_<factor>/ (images/ at factor 1), one per pose, their sizes read
    from the headers (the pixels on first use, composited over black)."""
    img_dir = os.path.join(root, f"images_{factor}" if factor > 1 else "images")
    require_dir(img_dir, "image folder", f"this scene needs {os.path.basename(img_dir)}/ "
                "(set --llff_factor to a folder that exists)")
    files = sorted(f for f in os.listdir(img_dir) if f.lower().endswith(IMAGE_EXTS))
    if len(files) != count:
        raise DataError(f"{img_dir} has {len(files)} images but {pb_path} has {count} "
                        "poses: they must match one to one")
    paths = [os.path.join(img_dir, f) for f in files]
    h, w = check_sizes(paths)  # headers only: the pixels are read on first use

    def read(i: int) -> np.ndarray:
        # LLFF scenes composite over black; an opaque alpha channel changes nothing
        return composite(read_image(paths[i]), 0.0, paths[i])

    return ImageSet(len(paths), h, w, read)


def _llff_cameras(arr: np.ndarray, width: int, pb_path: str, bd_factor: float):
    """The cameras of poses_bounds rows [N, 17] for images `width` pixels wide: poses
    [N, 3, 4] with [right, up, back] rotation columns (LLFF's are [down, right, back]),
    scaled with the bounds [N, 2] so the nearest bound is 1 / bd_factor, and the focal
    length at that width."""
    poses = arr[:, :15].reshape(-1, 3, 5).astype(np.float64)
    bounds = arr[:, 15:].astype(np.float64)
    if not np.all(np.isfinite(bounds)) or bounds.min() <= 0:
        raise DataError(f"{pb_path} has non-positive or non-finite depth bounds "
                        f"(min {bounds.min():.3g}): bounds must be > 0")
    full_w, full_focal = poses[0, 1, 4], poses[0, 2, 4]
    if not (full_w > 0 and full_focal > 0):
        raise DataError(f"{pb_path} gives image width {full_w:.4g} and focal {full_focal:.4g} "
                        "(column 5 of the first pose, rows 2 and 3): both must be > 0")
    focal = float(full_focal * width / full_w)
    rot = np.concatenate([poses[:, :, 1:2], -poses[:, :, 0:1], poses[:, :, 2:4]], axis=2)
    scale = 1.0 / (bounds.min() * bd_factor)
    rot[:, :, 3] *= scale
    return rot, bounds * scale, focal
