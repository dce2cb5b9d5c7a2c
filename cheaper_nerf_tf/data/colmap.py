"""Captures as COLMAP leaves them: a model in sparse/0/ (cameras, images, points3D as
.bin or .txt) beside the photos in images/, read with pycolmap (no parser of our own).

    <root>/images/<name>          the photos each registered image names
    <root>/sparse/0/cameras.bin   (or sparse/ itself, or .txt files)

Every registered image is a frame, ordered by name; COLMAP's cam_from_world (OpenCV
axes: x right, y down, looking along +z) becomes the project's OpenGL camera-to-world.
The camera keeps its principal point and distortion (data/cameras.py); one camera per
capture. The scene kind and the normalised coordinates are data/scene_kind.py's, as for
transforms.json, and the split is every --llffhold-th frame.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from cheaper_nerf_tf.data import cameras, scene_kind
from cheaper_nerf_tf.data.base import Scene, composite, read_image
from cheaper_nerf_tf.data.images import ImageSet, check_sizes
from cheaper_nerf_tf.data.llff import held_out
from cheaper_nerf_tf.errors import DataError, first_line

MODEL_FILES = ("cameras.bin", "cameras.txt")
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])


def model_dir(root: str) -> Optional[str]:
    """The folder of root's COLMAP model (sparse/0, else sparse), None where there is none."""
    for sub in (os.path.join("sparse", "0"), "sparse"):
        d = os.path.join(root, sub)
        if any(os.path.isfile(os.path.join(d, f)) for f in MODEL_FILES):
            return d
    return None


def load_colmap(root: str, *, kind: str = "auto", llffhold: int = 8, name: str = "",
                log=print) -> Scene:
    """Load a COLMAP capture folder (the module docstring)."""
    import pycolmap

    model = model_dir(root)
    if model is None:
        raise DataError(f"no COLMAP model in {root}: expected sparse/0/cameras.bin (or .txt) "
                        "beside images/ (run make poses, or COLMAP's mapper)")
    try:
        rec = pycolmap.Reconstruction(model)
    except Exception as e:  # pycolmap raises its own runtime errors on a bad model
        raise DataError(f"cannot read the COLMAP model in {model}: {first_line(e)}") from None
    images = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
    if len(images) < 2:
        raise DataError(f"the COLMAP model in {model} has {len(images)} registered image(s): "
                        "a capture needs at least 2")
    cams = {im.camera_id for im in images}
    if len(cams) != 1:
        raise DataError(f"the COLMAP model in {model} has {len(cams)} cameras: this project "
                        "trains one camera per capture (map with a single shared camera)")
    cam = rec.camera(next(iter(cams)))
    intr = cameras.from_colmap(cam.model.name, int(cam.width), int(cam.height), cam.params)
    img_dir = os.path.join(root, "images")
    paths = [os.path.join(img_dir, im.name) for im in images]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        raise DataError(f"{missing[0]} not found ({len(missing)} of the model's {len(paths)} "
                        f"images missing): put the photos the model was made from in "
                        f"{img_dir}")
    h, w = check_sizes(paths)
    if (w, h) != (intr.width, intr.height):
        intr = intr.resized(w, h)
    poses = np.stack([_c2w(im) for im in images])
    if not np.all(np.isfinite(poses)):
        raise DataError(f"the COLMAP model in {model} has non-finite camera poses")
    found, why = scene_kind.classify(poses)
    log(scene_kind.describe(kind, found, why))
    chosen = scene_kind.without_bounds(found if kind == "auto" else kind, log)
    train, test = held_out(len(paths), llffhold)

    def read(i: int) -> np.ndarray:
        return composite(read_image(paths[i]), 0.0, paths[i])

    image_set = ImageSet(len(paths), h, w, read)
    image_set.load(train)
    norm = scene_kind.normalise(poses, chosen)
    return Scene(images=image_set, poses=norm.poses, height=h, width=w, focal=float(intr.fx),
                 near=norm.near, far=norm.far,
                 splits={"train": train, "val": test, "test": test},
                 background=np.zeros(3, np.float32),
                 name=name or os.path.basename(os.path.normpath(root)),
                 render_poses=norm.render_poses, aabb=norm.aabb, kind=chosen,
                 intrinsics=intr)


def world_to_camera(image) -> np.ndarray:
    """[4, 4] COLMAP world-to-camera (OpenCV axes) of a pycolmap Image (cam_from_world is
    a method in newer releases, an attribute in older ones)."""
    rigid = image.cam_from_world
    rigid = rigid() if callable(rigid) else rigid
    w2c = np.eye(4)
    w2c[:3, :4] = np.asarray(rigid.matrix(), np.float64)
    return w2c


def _c2w(image) -> np.ndarray:
    """[4, 4] OpenGL camera-to-world of a pycolmap Image."""
    c2w = np.linalg.inv(world_to_camera(image))
    c2w[:3, :3] = c2w[:3, :3] @ OPENCV_TO_OPENGL
    return c2w
