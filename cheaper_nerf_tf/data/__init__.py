"""Scene loading: load_scene(DataConfig) -> Scene, whatever the layout."""

from __future__ import annotations

import os

from cheaper_nerf_tf.config import DataConfig
from cheaper_nerf_tf.data import colmap
from cheaper_nerf_tf.data.base import Scene
from cheaper_nerf_tf.data.blender import load_blender
from cheaper_nerf_tf.data.llff import load_llff
from cheaper_nerf_tf.data.transforms import is_transforms_dir, load_transforms
from cheaper_nerf_tf.errors import DataError

BLENDER_SCENES = ("chair", "drums", "ficus", "hotdog", "lego", "materials", "mic", "ship")
LLFF_SCENES = ("fern", "flower", "fortress", "horns", "leaves", "orchids", "room", "trex")
EMBEDDED = "embedded"

__all__ = ["Scene", "load_scene", "load_blender", "load_llff", "load_transforms",
           "default_data_dir",
           "resolve_dataset_type", "BLENDER_SCENES", "LLFF_SCENES", "EMBEDDED"]


def resolve_dataset_type(cfg: DataConfig) -> str:
    """'blender', 'llff', 'transforms', 'colmap' or 'procedural': from --dataset_type, else
    from the scene name, else from the files in --data_dir."""
    if cfg.dataset_type != "auto":
        return cfg.dataset_type
    if cfg.scene == EMBEDDED:
        return "procedural"
    if cfg.scene in BLENDER_SCENES:
        return "blender"
    if cfg.scene in LLFF_SCENES:
        return "llff"
    if cfg.data_dir:
        if os.path.isfile(os.path.join(cfg.data_dir, "transforms_train.json")):
            return "blender"
        if os.path.isfile(os.path.join(cfg.data_dir, "poses_bounds.npy")):
            return "llff"
        if is_transforms_dir(cfg.data_dir):
            return "transforms"
        if colmap.model_dir(cfg.data_dir):
            return "colmap"
        if os.path.isdir(cfg.data_dir):
            raise DataError(f"{cfg.data_dir} holds none of transforms_train.json (Blender), "
                            "poses_bounds.npy (LLFF), transforms.json (Instant-NGP, "
                            "nerfstudio) or sparse/0/ (COLMAP): pose the photos first (make "
                            "poses IMAGES=...)")
    known = ", ".join((EMBEDDED,) + BLENDER_SCENES + LLFF_SCENES)
    raise DataError(f"unknown scene '{cfg.scene}': use one of {known}, or give --data_dir "
                    "of a scene folder (Blender, LLFF, transforms.json or COLMAP)")


def default_data_dir(cfg: DataConfig) -> str:
    """Where a scene lives when --data_dir is not given (relative to the working dir)."""
    kind = resolve_dataset_type(cfg)
    if kind == "procedural":
        return os.path.join("data", f"{EMBEDDED}_{cfg.procedural_size}")
    if kind in ("transforms", "colmap"):
        raise DataError(f"--dataset_type={kind} needs --data_dir (DATA_DIR=) of the "
                        "capture folder")
    layout = "nerf_synthetic" if kind == "blender" else "nerf_llff_data"
    return os.path.join("data", layout, cfg.scene)


def load_scene(cfg: DataConfig, log=print) -> Scene:
    """Load (or, for the embedded scene, generate and load) the configured scene, its rays
    from --near where given; log: where a loader says the scene kind it found
    (data/scene_kind.py)."""
    scene = _load(cfg, log)
    if cfg.near is None:
        return scene
    if scene.ndc:
        raise DataError(f"--near={cfg.near:g}: {scene.name} is sampled in NDC, whose rays "
                        "run from 0 to 1: leave --near out (or train with --nondc)")
    if not cfg.near < scene.far:
        raise DataError(f"--near={cfg.near:g} is not before the scene's far bound "
                        f"{scene.far:g}: give a smaller --near")
    scene.near = float(cfg.near)
    return scene


def _load(cfg: DataConfig, log) -> Scene:
    kind = resolve_dataset_type(cfg)
    root = cfg.data_dir or default_data_dir(cfg)
    if kind in ("blender", "procedural") and cfg.scene_kind not in ("auto", "object"):
        raise DataError(f"--scene_kind={cfg.scene_kind}: a {kind} scene is an object in a "
                        "box (leave --scene_kind=auto)")
    if kind == "transforms":
        return load_transforms(root, kind=cfg.scene_kind, llffhold=cfg.llffhold,
                               white_bkgd=cfg.white_bkgd, name=cfg.scene, log=log)
    if kind == "colmap":
        return colmap.load_colmap(root, kind=cfg.scene_kind, llffhold=cfg.llffhold,
                                  name=cfg.scene, log=log)
    if kind == "procedural":
        from cheaper_nerf_tf.data import procedural

        procedural.ensure_scene(root, size=cfg.procedural_size)
        scene = load_blender(root, white_bkgd=cfg.white_bkgd, downscale=cfg.downscale,
                             testskip=cfg.testskip, name=cfg.scene)
        scene.near, scene.far, scene.aabb = procedural.NEAR, procedural.FAR, procedural.AABB
        return scene
    if kind == "blender":
        return load_blender(root, white_bkgd=cfg.white_bkgd, downscale=cfg.downscale,
                            testskip=cfg.testskip, name=cfg.scene)
    return load_llff(root, factor=cfg.llff_factor, llffhold=cfg.llffhold,
                     do_spherify=cfg.spherify, ndc=cfg.ndc, name=cfg.scene,
                     kind=cfg.scene_kind, log=log)
