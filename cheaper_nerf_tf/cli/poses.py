"""Camera poses for your own photos: structure from motion -> an LLFF scene folder.

    python -m cheaper_nerf_tf.cli.poses --images=path/to/photos \
        --out=data/nerf_llff_data/<name>
    make train SCENE=custom DATA_DIR=data/nerf_llff_data/<name> ARGS=--llff_factor=<F>
"""

import os
import tempfile

from absl import flags

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.errors import ConfigError

flags.DEFINE_string("images", "", "Folder of photos (.png/.jpg) of one scene, one camera.")
flags.DEFINE_string("out", "", "Scene folder to create (default "
                    "data/nerf_llff_data/<name of the photo folder>); must not exist yet.")
flags.DEFINE_integer("factor", 0, "Downscale factor of images_<factor>/ (0: the smallest "
                     "power of two that brings the width to at most 512 pixels).")
flags.DEFINE_enum("camera_model", "SIMPLE_RADIAL", ["SIMPLE_PINHOLE", "PINHOLE",
                                                    "SIMPLE_RADIAL", "RADIAL"],
                  "COLMAP camera model shared by all photos.")
flags.DEFINE_integer("min_registered", -1, "Write no scene when fewer photos register "
                     "(-1: half of them, at least 8).")
flags.DEFINE_integer("seed", 0, "Seed of RANSAC and the mapper: the same photos and seed "
                     "give the same poses; another seed, another draw of them.")


def auto_factor(width: int) -> int:
    factor = 1
    while width / factor > 512 and factor < 64:
        factor *= 2
    return factor


def main(argv):
    from cheaper_nerf_tf.capture import sfm

    f = flags.FLAGS
    if not f.images:
        raise ConfigError("give the photo folder: make poses IMAGES=path/to/photos")
    if f.seed < 0:
        raise ConfigError(f"--seed={f.seed}: give 0 or more (COLMAP reads a negative seed "
                          "as unseeded, and runs would differ)")
    if f.factor < 0 or f.factor > 64:
        raise ConfigError(f"--factor={f.factor} is out of range: it must lie in [0, 64]")
    name = os.path.basename(os.path.normpath(f.images))
    out = f.out or os.path.join("data", "nerf_llff_data", name)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise ConfigError(f"{out} exists already: choose another OUT=..., or remove it first")
    with tempfile.TemporaryDirectory(prefix="sfm-") as work:
        res = sfm.run_sfm(f.images, camera_model=f.camera_model, log=cli.log,
                          work_dir=work, min_registered=f.min_registered,
                          seed=f.seed)
        factor = f.factor or auto_factor(res.width)
        # res.source: the photos as registered (turned upright where EXIF said so)
        sfm.write_llff(res, res.source, out, factor, log=cli.log)
    cli.log(f"registered {len(res.names)} of {len(res.names) + len(res.unregistered)} photos "
            f"in {res.seconds:.0f} s ({res.num_points} points, mean reprojection error "
            f"{res.reprojection_error:.2f} px, focal {res.focal:.1f} px at "
            f"{res.width}x{res.height})")
    if res.unregistered:
        total = len(res.names) + len(res.unregistered)
        cli.log(f"left out (not registered): {', '.join(res.unregistered)}; the scene covers "
                f"{len(res.names)} of the {total} views")
    flag = "" if factor == 8 else f" ARGS=--llff_factor={factor}"
    folders = "images/" + (f", images_{factor}/" if factor > 1 else " (at full size)")
    cli.log(f"wrote {out} (poses_bounds.npy, {folders}); train with: "
            f"make train SCENE=custom DATA_DIR={out}{flag}")


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
