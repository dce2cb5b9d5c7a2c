"""Export the trained density as a coloured mesh: <run_dir>/mesh.ply (make mesh).

    python -m cheaper_nerf_tf.cli.mesh --flagfile=experiments/configs/lego.flags \
        --mesh_resolution=256 --mesh_threshold=25
"""

import os
import time

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import (
    define_flags,
    define_section,
    section_from_flags,
    setup_from_flags,
)
from cheaper_nerf_tf.cli.settings import MeshSettings
from cheaper_nerf_tf.errors import ConfigError

define_flags()
define_section(MeshSettings)


def main(argv):
    from cheaper_nerf_tf.export import mesh
    from cheaper_nerf_tf.training.run import load_run

    s = section_from_flags(MeshSettings)
    res, threshold = s.mesh_resolution, mesh.parse_threshold(s.mesh_threshold)
    run = load_run(setup_from_flags(cli.log), log=cli.log)
    if run.aabb is None:
        raise ConfigError(f"{run.scene.name} has no scene box to mesh: pass "
                          "--aabb=xmin,ymin,zmin,xmax,ymax,zmax")
    field = run.fine if run.fine is not None else run.coarse
    t0 = time.perf_counter()
    if threshold is None:
        threshold = mesh.auto_threshold(field, run.aabb)
        cli.log(f"--mesh_threshold=auto: sigma = {threshold:.4g}")
    m = mesh.extract_mesh(field, run.aabb, resolution=res, threshold=threshold,
                          chunk=max(run.cfg.render.chunk * 16, 4096), log=cli.log)
    path = os.path.join(run.run_dir, "mesh.ply")
    mesh.write_ply(m, path, comment=f"cheaper-nerf-tf step {run.step_value} "
                   f"sigma={threshold:g} res={res}")
    space = " (NDC coordinates)" if run.scene.ndc else ""
    cli.log(f"{len(m.vertices)} vertices, {len(m.faces)} faces at sigma = {threshold:g} "
            f"({res}^3 grid, {time.perf_counter() - t0:.0f} s){space} -> {path}")


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
