"""`python -m cheaper_nerf_tf.native` (make install): build the C++ ops now and say so."""
import os
import sys

from cheaper_nerf_tf.native import build

try:
    print(f"C++ ops: {os.path.relpath(build(print))}")
except RuntimeError as e:
    print(f"C++ ops not built ({e}): the hash encoding and the marcher use TF's ops",
          file=sys.stderr)
