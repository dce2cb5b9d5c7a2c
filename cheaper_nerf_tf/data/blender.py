"""NeRF synthetic (Blender) scenes: transforms_{train,val,test}.json and RGBA PNGs."""

from __future__ import annotations

import json
import math
import os
from typing import List, Tuple

import numpy as np

from cheaper_nerf_tf.data.base import (
    Scene,
    area_downscale,
    composite,
    finite_matrix,
    read_image,
    require_dir,
    require_file,
)
from cheaper_nerf_tf.data.images import ImageSet, check_sizes
from cheaper_nerf_tf.errors import DataError
from cheaper_nerf_tf.rendering import rays

SPLITS = ("train", "val", "test")
# The synthetic scenes sit inside [-1.5, 1.5]^3; cameras are about 4 units away.
BLENDER_NEAR, BLENDER_FAR = 2.0, 6.0
BLENDER_AABB = np.array([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]], np.float32)


def _read_split(root: str, split: str) -> Tuple[dict, List[dict]]:
    path = os.path.join(root, f"transforms_{split}.json")
    require_file(path, f"split file for '{split}'",
                 "a NeRF synthetic scene has transforms_train.json, transforms_val.json "
                 "and transforms_test.json; see data/README.md")
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}): "
                        "re-download the scene") from None
    except (UnicodeDecodeError, RecursionError, OSError) as e:
        raise DataError(f"cannot read {path} as JSON ({type(e).__name__}): re-download "
                        "the scene") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{path} has no 'frames' list: it must hold a list of "
                        "{file_path, transform_matrix} entries")
    angle = meta.get("camera_angle_x")
    if isinstance(angle, bool) or not isinstance(angle, (int, float)) or \
            not 0 < angle < math.pi:
        raise DataError(f"{path} needs 'camera_angle_x', the horizontal field of view in "
                        f"radians, a number in (0, pi); it has {str(angle)[:40]!r}")
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str) \
                or "transform_matrix" not in frame:
            raise DataError(f"frame {i} of {path} must be an object with a 'file_path' "
                            "string and a 'transform_matrix'")
    return meta, frames


def load_blender(root: str, *, white_bkgd: bool = True, downscale: int = 1,
                 testskip: int = 1, name: str = "") -> Scene:
    """Load a Blender-layout scene.

    Args:
      root: folder with transforms_{train,val,test}.json and the image folders.
      white_bkgd: composite RGBA over white (else black), as the NeRF reference does.
      downscale: integer area-averaging factor (2 is the reference's half_res).
      testskip: keep every testskip-th frame of val and test (train keeps all).

    Returns:
      A Scene with near=2, far=6 (the reference's bounds for these scenes); its images
      are an ImageSet: the training split is read now, val and test when first used.
    """
    require_dir(root, "scene folder",
                "download it as data/README.md says, or point --data_dir / DATA_DIR at it")
    paths, poses, splits = [], [], {}
    camera_angle_x = None
    for split in SPLITS:
        meta, frames = _read_split(root, split)
        camera_angle_x = float(meta["camera_angle_x"])
        skip = 1 if split == "train" else testskip
        start = len(paths)
        for frame in frames[::skip]:
            rel = frame["file_path"]
            path = os.path.normpath(os.path.join(root, rel))
            if not os.path.splitext(path)[1]:
                path += ".png"
            pose = finite_matrix(frame["transform_matrix"], (4, 4),
                                 f"the transform_matrix of {rel} in transforms_{split}.json")
            paths.append(path)
            poses.append(pose.astype(np.float32))
        splits[split] = np.arange(start, len(paths))
    h, w = check_sizes(paths, downscale)  # headers only: the pixels are read on first use
    bg = 1.0 if white_bkgd else 0.0

    def read(i: int) -> np.ndarray:
        return composite(area_downscale(read_image(paths[i]), downscale), bg, paths[i])

    images = ImageSet(len(paths), h, w, read)
    images.load(splits["train"])  # every run trains: read (and check) those now
    focal = 0.5 * w / np.tan(0.5 * camera_angle_x)
    background = np.full(3, bg, np.float32)
    render_poses = np.stack([rays.orbit_pose(theta, -30.0, 4.0)
                             for theta in np.linspace(-180, 180, 40, endpoint=False)])
    return Scene(images=images, poses=np.stack(poses), height=int(h), width=int(w),
                 focal=float(focal), near=BLENDER_NEAR, far=BLENDER_FAR, splits=splits,
                 background=background, name=name or os.path.basename(os.path.normpath(root)),
                 render_poses=render_poses.astype(np.float32), aabb=BLENDER_AABB)
