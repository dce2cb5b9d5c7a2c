"""Serve a run's newest checkpoint to a browser: orbit, pan and zoom; the server renders
the field at the browser's camera (make view; --viewer_port, --viewer_host)."""

from cheaper_nerf_tf import cli
from cheaper_nerf_tf.cli.flags import define_flags, setup_from_flags

define_flags()


def main(argv):
    from cheaper_nerf_tf.training.run import load_run
    from cheaper_nerf_tf.viewer.server import Viewer

    run = load_run(setup_from_flags(cli.log), log=cli.log)
    cfg = run.cfg
    cli.log(f"{run.scene.summary()}; step {run.step_value} of {run.run_dir}")
    Viewer(run, cfg.train.viewer_host, cfg.train.viewer_port, log=cli.log,
           port_flag="PORT= (make view) or --viewer_port").start().serve_forever()


def run():
    cli.run_main(main)


if __name__ == "__main__":
    run()
