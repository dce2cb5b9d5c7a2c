"""Shared plumbing of the thin entry points: quiet TensorFlow, one-line errors."""

from __future__ import annotations

import os
import signal
import sys
from typing import Callable

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def log(msg: str) -> None:
    print(msg, flush=True)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def sigterm_as_interrupt() -> None:
    """SIGTERM (kill, a scheduler's stop) raises KeyboardInterrupt in the main thread, as
    Ctrl-C does, for the whole process: training already saved on it, but a stop during an
    evaluation or the final views was a silent exit 143."""
    signal.signal(signal.SIGTERM, _interrupt)


def run_main(main: Callable) -> None:
    """absl.app.run(main), turning UserError into `error: <message>` and exit code 2."""
    from absl import app

    from cheaper_nerf_tf.errors import UserError

    def wrapped(argv):
        from absl import logging

        logging.set_verbosity(logging.WARNING)  # TF's checkpoint INFO lines are noise here
        if len(argv) > 1:
            print(f"error: unexpected arguments {argv[1:]}: flags look like --name=value",
                  file=sys.stderr)
            sys.exit(2)
        sigterm_as_interrupt()
        try:
            main(argv)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)
        except OSError as e:  # a file the run writes or reads outside the checked paths
            where = f" {e.filename}" if e.filename else ""
            print(f"error: cannot access{where}: {e.strerror or e} (check the path, its "
                  "permissions and the free disk space)", file=sys.stderr)
            sys.exit(2)
        except KeyboardInterrupt:
            print("interrupted: what a checkpoint holds is kept; the same command resumes or "
                  "scores it again", file=sys.stderr)
            sys.exit(130)

    app.run(wrapped)
