"""Render a split with the latest checkpoint and write metrics.json into the run folder."""

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import (
    define_flags,
    define_section,
    section_from_flags,
    setup_from_flags,
)
from cheaper_nerf_tf.cli.settings import EvalSettings

define_flags()
define_section(EvalSettings)


def main(argv):
    from cheaper_nerf_tf.training.run import load_run

    split = section_from_flags(EvalSettings).split
    run = load_run(setup_from_flags(cli.log), log=cli.log)
    result = run.score(split, log=cli.log)
    h, w = result["size"]
    cli.log(f"{result['split']}: {result['num_images']} images at {h}x{w}, PSNR "
            f"{result['psnr']:.2f}, "
            f"SSIM {result['ssim']:.4f}, LPIPS vgg {result['lpips_vgg']:.4f} alex "
            f"{result['lpips_alex']:.4f}, {result['seconds_per_image']:.2f} s/image -> "
            f"{run.run_dir}/metrics.json")


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
