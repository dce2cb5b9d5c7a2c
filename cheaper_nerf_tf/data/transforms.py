"""Captures as Instant-NGP and nerfstudio write them: one transforms.json beside the photos.

    {"fl_x", "fl_y", "cx", "cy", "w", "h" (or "camera_angle_x"), "camera_model",
     "k1".."k4", "p1", "p2", "aabb_scale",
     "frames": [{"file_path": "images/0001.jpg", "transform_matrix": 4x4, ...}, ...],
     "train_filenames" / "val_filenames" / "test_filenames" (nerfstudio, optional)}

Any intrinsic may instead be given per frame (nerfstudio's per-frame cameras); frames
that share intrinsics share one camera. transform_matrix is camera-to-world in OpenGL's
convention (the project's own). Frames are ordered by file name; without split lists
every 8th frame (--llffhold) is held out for test, LLFF's convention. What kind of scene
the cameras see (a 360-degree walk, a forward-facing one, an object) and how its
coordinates are normalised is data/scene_kind.py's.
"""

from __future__ import annotations

import json
import os
from typing import Dict, List, Tuple

import numpy as np

from cheaper_nerf_tf.data import cameras, scene_kind
from cheaper_nerf_tf.data.base import Scene, composite, finite_matrix, read_image, require_file
from cheaper_nerf_tf.data.images import ImageSet, header_size
from cheaper_nerf_tf.data.llff import held_out
from cheaper_nerf_tf.errors import DataError, first_line

FILE = "transforms.json"
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".PNG", ".JPEG", ".exr", ".tif", ".tiff")
DIST_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
CAMERA_MODELS = {"OPENCV": "OPENCV", "OPENCV_FISHEYE": "OPENCV_FISHEYE",
                 "SIMPLE_PINHOLE": "PINHOLE", "PINHOLE": "PINHOLE"}


def is_transforms_dir(root: str) -> bool:
    return bool(root) and os.path.isfile(os.path.join(root, FILE)) and not os.path.isfile(
        os.path.join(root, "transforms_train.json"))


def read_frames(root: str) -> Tuple[dict, List[dict]]:
    """The file's top level and its frames sorted by file_path, checked."""
    path = os.path.join(root, FILE)
    require_file(path, FILE, "a capture folder exported by Instant-NGP's colmap2nerf or "
                 "nerfstudio's ns-process-data holds transforms.json")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read {path} as JSON ({first_line(e)}): re-export it") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or \
            not meta["frames"]:
        raise DataError(f"{path} has no 'frames' list: expected Instant-NGP's or nerfstudio's "
                        "transforms.json")
    frames = []
    for i, fr in enumerate(meta["frames"]):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DataError(f"{path}: frame {i} needs 'file_path' and 'transform_matrix'")
        frames.append(fr)
    return meta, sorted(frames, key=lambda fr: str(fr["file_path"]))


def image_path(root: str, file_path: str) -> str:
    """A frame's image: file_path relative to the file (with or without its extension;
    nerfstudio's downscaled images_<n>/ are not read here)."""
    p = os.path.normpath(os.path.join(root, str(file_path)))
    if os.path.isfile(p):
        return p
    for ext in IMAGE_EXTS:
        if os.path.isfile(p + ext):
            return p + ext
    raise DataError(f"image not found: {p} (frame file_path {file_path!r} in "
                    f"{os.path.join(root, FILE)}; paths are relative to that file)")


def _value(frame: dict, meta: dict, key: str, default=None):
    return frame[key] if key in frame else meta.get(key, default)


def frame_intrinsics(frame: dict, meta: dict, size: Tuple[int, int], where: str
                     ) -> cameras.Intrinsics:
    """The camera of one frame: its own keys over the file's, for the image size
    (height, width) read from the file (w, h in the file scale the pixel units)."""
    h_img, w_img = size
    w = float(_value(frame, meta, "w", w_img))
    h = float(_value(frame, meta, "h", h_img))
    fx = _value(frame, meta, "fl_x")
    fy = _value(frame, meta, "fl_y")
    if fx is None and _value(frame, meta, "camera_angle_x") is not None:
        fx = 0.5 * w / np.tan(0.5 * float(_value(frame, meta, "camera_angle_x")))
    if fy is None and _value(frame, meta, "camera_angle_y") is not None:
        fy = 0.5 * h / np.tan(0.5 * float(_value(frame, meta, "camera_angle_y")))
    if fx is None and fy is None:
        raise DataError(f"{where} gives no focal length: add fl_x (and fl_y) or "
                        "camera_angle_x")
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    model = str(_value(frame, meta, "camera_model", "OPENCV_FISHEYE"
                       if _value(frame, meta, "is_fisheye", False) else "OPENCV"))
    if model not in CAMERA_MODELS:
        raise DataError(f"{where} has camera_model {model!r}: this project reads "
                        f"{', '.join(CAMERA_MODELS)} (undistort the images first for others)")
    try:
        dist = tuple(float(_value(frame, meta, k, 0.0) or 0.0) for k in DIST_KEYS)
        cx = float(_value(frame, meta, "cx", 0.5 * w))
        cy = float(_value(frame, meta, "cy", 0.5 * h))
    except (TypeError, ValueError):
        raise DataError(f"{where}: cx, cy and k1..p2 must be numbers") from None
    if CAMERA_MODELS[model] == "PINHOLE" and any(dist):
        raise DataError(f"{where}: camera_model {model} takes no distortion but k1..p2 are "
                        "set: use OPENCV")
    intr = cameras.Intrinsics(int(round(w)), int(round(h)), fx, fy, cx, cy,
                              CAMERA_MODELS[model], dist)
    return intr if (intr.width, intr.height) == (w_img, h_img) else intr.resized(w_img, h_img)


def load_transforms(root: str, *, kind: str = "auto", llffhold: int = 8,
                    white_bkgd: bool = False, name: str = "", log=print) -> Scene:
    """Load a capture folder with one transforms.json (the module docstring).

    kind: scene_kind.KINDS; 'auto' reads it from the cameras (scene_kind.classify).
    """
    meta, frames = read_frames(root)
    where = os.path.join(root, FILE)
    paths = [image_path(root, fr["file_path"]) for fr in frames]
    size = header_size(paths[0])
    poses = np.stack([finite_matrix(fr["transform_matrix"], (4, 4),
                                    f"{where}: frame {fr['file_path']!r}'s transform_matrix")
                      for fr in frames])
    if not np.allclose(poses[:, 3], [0, 0, 0, 1], atol=1e-6):
        raise DataError(f"{where}: a transform_matrix's last row is not 0 0 0 1")
    intr = [frame_intrinsics(fr, meta, size, f"{where}: frame {fr['file_path']!r}")
            for fr in frames]
    if any(i != intr[0] for i in intr[1:]):
        raise DataError(f"{where}: the frames have different intrinsics; this project "
                        "trains one camera per capture (export it with a shared camera)")
    for p in paths[1:]:
        if header_size(p) != size:
            raise DataError(f"{p} is {header_size(p)[0]}x{header_size(p)[1]} but {paths[0]} "
                            f"is {size[0]}x{size[1]}: all images of a capture must have one "
                            "size")
    splits = _splits(meta, frames, llffhold, where)
    background = np.full(3, 1.0 if white_bkgd else 0.0, np.float32)
    alpha = _has_alpha(paths[0])
    found, why = scene_kind.classify(poses, has_alpha=alpha)
    log(scene_kind.describe(kind, found, why))
    chosen = scene_kind.without_bounds(found if kind == "auto" else kind, log)

    def read(i: int) -> np.ndarray:
        return composite(read_image(paths[i]), float(background[0]), paths[i])

    images = ImageSet(len(paths), size[0], size[1], read)
    images.load(splits["train"])
    norm = scene_kind.normalise(poses[:, :3, :4], chosen)
    return Scene(images=images, poses=norm.poses, height=size[0], width=size[1],
                 focal=float(intr[0].fx), near=norm.near, far=norm.far, splits=splits,
                 background=background,
                 name=name or os.path.basename(os.path.normpath(root)),
                 render_poses=norm.render_poses, aabb=norm.aabb, kind=chosen,
                 intrinsics=intr[0])


def _splits(meta: dict, frames: List[dict], llffhold: int, where: str) -> Dict[str, np.ndarray]:
    """nerfstudio's *_filenames lists where the file has them, else every llffhold-th
    frame for test (and val)."""
    names = [os.path.normpath(str(fr["file_path"])) for fr in frames]
    if "train_filenames" in meta:
        index = {n: i for i, n in enumerate(names)}
        out = {}
        for split in ("train", "val", "test"):
            listed = meta.get(f"{split}_filenames", meta.get("test_filenames", []) if split
                              == "val" else [])
            missing = [f for f in listed if os.path.normpath(f) not in index]
            if missing:
                raise DataError(f"{where}: {split}_filenames names {missing[0]!r}, which no "
                                "frame's file_path is")
            out[split] = np.array(sorted(index[os.path.normpath(f)] for f in listed), np.int64)
        if not len(out["train"]) or not len(out["test"]):
            raise DataError(f"{where}: train_filenames and test_filenames must each name at "
                            "least one frame")
        return out
    if len(frames) < 2:
        raise DataError(f"{where} has {len(frames)} frame: a capture needs at least 2 (one "
                        "to train on, one to test)")
    train, test = held_out(len(frames), llffhold)
    return {"train": train, "val": test, "test": test}


def _has_alpha(path: str) -> bool:
    """Whether an image has a transparent pixel (an object rendered over nothing)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.mode not in ("RGBA", "LA", "PA"):
                return False
            return im.getchannel("A").getextrema()[0] < 255
    except OSError:
        return False

