"""The settings of the entry points that are not a run's: declared like Config's
(config.setting: default, help, range or choices), their flags generated from them
(flags.define_section) and read back checked (flags.section_from_flags)."""

from __future__ import annotations

import dataclasses

from cheaper_nerf_tf.config import setting

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL")


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    split: str = setting("test", "Split to evaluate.", choices=("train", "val", "test"))


@dataclasses.dataclass(frozen=True)
class MeshSettings:
    mesh_resolution: int = setting(256, "Grid vertices per axis over the scene box.",
                                   range="[8, 1024]")
    mesh_threshold: str = setting("auto", "Density of the surface (sigma); 'auto': half the "
                                  "99th percentile of the density in the box.")


@dataclasses.dataclass(frozen=True)
class VideoSettings:
    render_frames: int = setting(40, "Frames along the path (0: all of it).",
                                 range="[0, 100000]")
    fps: int = setting(15, "Video frame rate.", range="[1, 240]")


@dataclasses.dataclass(frozen=True)
class PosesSettings:
    images: str = setting("", "Folder of photos (.png/.jpg) of one scene, one camera.")
    out: str = setting("", "Scene folder to create (default data/nerf_llff_data/<name of "
                       "the photo folder>); must not exist yet.")
    factor: int = setting(0, "Downscale factor of images_<factor>/ (0: the smallest power "
                          "of two that brings the width to at most 512 pixels).",
                          range="[0, 64]")
    camera_model: str = setting("SIMPLE_RADIAL", "COLMAP camera model shared by all photos.",
                                choices=CAMERA_MODELS)
    min_registered: int = setting(-1, "Write no scene when fewer photos register (-1: half "
                                  "of them, at least 8).", range="[-1, 100000]")
    seed: int = setting(0, "Seed of RANSAC and the mapper: the same photos and seed give the "
                        "same poses; another seed, another draw of them (COLMAP reads a "
                        "negative seed as unseeded).", range="[0, 2147483647]")
    threads: int = setting(-1, "Threads of feature extraction and matching (-1: all cores); "
                           "with 1 the same photos and seed give the same poses bit for "
                           "bit, on more they agree to about 1% of the camera spread.",
                           range="[-1, 1024]")
