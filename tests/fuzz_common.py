"""What the fuzz workers share (tests/native_fuzz.py, tests/fuzz_compositing.py)."""

import os

import numpy as np
import tensorflow as tf

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "100"))
REFUSED = (tf.errors.InvalidArgumentError, TypeError, ValueError)
SPECIAL = [0.0, -0.0, 1.0, np.nan, np.inf, -np.inf, 1e30, -1e30, 1e-40, 0.5, 1.0 - 1e-7]


def say(*parts) -> None:
    """Print a case before it runs: the last line of a crashed run names it."""
    print("case:", *parts, flush=True)


def refused(label: str, name: str, call) -> None:
    """call() must end in one of REFUSED with an error that names `name`."""
    say(label, "broken", name)
    try:
        call()
    except REFUSED as e:
        assert name in str(e), f"the error does not name {name}: {e}"
        return
    raise AssertionError(f"{label} accepted a broken {name}")
