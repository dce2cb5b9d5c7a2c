"""Camera poses for your own photos: structure from motion -> an LLFF scene folder.

    python -m cheaper_nerf_tf.cli.poses --images=path/to/photos \
        --out=data/nerf_llff_data/<name>
    make train SCENE=custom DATA_DIR=data/nerf_llff_data/<name>

The folder's scene.flags records the scene kind the cameras show and the image folder
written; make train reads it after the scene's flagfile.
"""

import os
import tempfile

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import define_section, section_from_flags
from cheaper_nerf_tf.cli.settings import PosesSettings
from cheaper_nerf_tf.errors import ConfigError

define_section(PosesSettings)


def auto_factor(width: int) -> int:
    factor = 1
    while width / factor > 512 and factor < 64:
        factor *= 2
    return factor


def main(argv):
    from cheaper_nerf_tf.capture import sfm

    f = section_from_flags(PosesSettings)
    if not f.images:
        raise ConfigError("give the photo folder: make poses IMAGES=path/to/photos")
    name = os.path.basename(os.path.normpath(f.images))
    out = f.out or os.path.join("data", "nerf_llff_data", name)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise ConfigError(f"{out} exists already: choose another OUT=..., or remove it first")
    with tempfile.TemporaryDirectory(prefix="sfm-") as work:
        res = sfm.run_sfm(f.images, camera_model=f.camera_model, log=cli.log,
                          work_dir=work, min_registered=f.min_registered,
                          seed=f.seed, threads=f.threads)
        factor = f.factor or auto_factor(res.width)
        # res.source: the photos as registered (turned upright where EXIF said so)
        wrote = sfm.write_llff(res, res.source, out, factor, log=cli.log)
    cli.log(f"registered {len(res.names)} of {len(res.names) + len(res.unregistered)} photos "
            f"in {res.seconds:.0f} s ({res.num_points} points, mean reprojection error "
            f"{res.reprojection_error:.2f} px, focal {res.focal:.1f} px at "
            f"{res.width}x{res.height})")
    if res.unregistered:
        total = len(res.names) + len(res.unregistered)
        cli.log(f"left out (not registered): {', '.join(res.unregistered)}; the scene covers "
                f"{len(res.names)} of the {total} views")
    folders = "images/" + (f", images_{factor}/" if factor > 1 else " (at full size)")
    cli.log(f"scene kind: {wrote['kind']} ({wrote['why']}); {sfm.SCENE_FLAGS} records it and "
            f"the image folder")
    cli.log(f"wrote {out} (poses_bounds.npy, {folders}, {sfm.SCENE_FLAGS}); train with: "
            f"make train SCENE=custom DATA_DIR={out}")


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
