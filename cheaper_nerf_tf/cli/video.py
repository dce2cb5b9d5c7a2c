"""Render the scene's camera path (orbit or spiral) to mp4 and PNG frames, rgb and depth."""

import os

import numpy as np

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import (
    define_flags,
    define_section,
    section_from_flags,
    setup_from_flags,
)
from cheaper_nerf_tf.cli.settings import VideoSettings
from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.progress import Eta

define_flags()
define_section(VideoSettings)


def main(argv):
    import imageio.v2 as imageio

    from cheaper_nerf_tf.rendering.images import to_uint8
    from cheaper_nerf_tf.training.run import load_run

    video = section_from_flags(VideoSettings)
    run = load_run(setup_from_flags(cli.log), log=cli.log)
    poses = run.scene.render_poses
    if poses is None:
        raise UserError("this scene has no camera path to render")
    n = video.render_frames
    if n and n < len(poses):
        poses = poses[np.linspace(0, len(poses) - 1, n).round().astype(int)]
    out_dir = os.path.join(run.run_dir, f"render_{run.step_value:06d}")
    os.makedirs(out_dir, exist_ok=True)
    rgbs, depths = [], []
    s = run.scene
    cli.log(f"rendering {len(poses)} frames at {s.height}x{s.width} "
            f"({len(poses) * s.height * s.width} rays)")
    eta = Eta(len(poses), "frame", cli.log)
    for i, c2w in enumerate(poses):
        out = run.render_image(c2w)
        rgbs.append(to_uint8(out["rgb"]))
        depths.append(to_uint8(run.depth_image(out["depth"])))
        imageio.imwrite(os.path.join(out_dir, f"rgb_{i:03d}.png"), rgbs[-1])
        imageio.imwrite(os.path.join(out_dir, f"depth_{i:03d}.png"), depths[-1])
        eta.advance()
    for name, frames in (("rgb", rgbs), ("depth", depths)):
        path = os.path.join(out_dir, f"{name}.mp4")
        # macro_block_size=1: tiny NeRF frames (100x100) are not multiples of 16; H.264's
        # 4:2:0 colour needs an even size, so an odd last row or column is left out
        even = [f[:f.shape[0] // 2 * 2, :f.shape[1] // 2 * 2] for f in frames]
        imageio.mimwrite(path, even, fps=video.fps, macro_block_size=1)
    cli.log(f"wrote {len(poses)} frames and rgb.mp4 / depth.mp4 into {out_dir}")


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
