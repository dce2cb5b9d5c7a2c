"""`python -m cheaper_nerf_tf.native` (make install): build the C++ ops now and say so (a
remembered failure is tried again). A failed build exits 0 (runs fall back to TF's ops),
except for the sanitizer build (CHEAPER_NERF_SANITIZE=1), whose only use is the test."""
import os
import sys

from cheaper_nerf_tf.native import build, sanitized

try:
    print(f"C++ ops: {os.path.relpath(build(print, retry=True))}")
except RuntimeError as e:
    print(f"C++ ops not built ({e}): the hash encoding and the marcher use TF's ops",
          file=sys.stderr)
    sys.exit(1 if sanitized() else 0)
