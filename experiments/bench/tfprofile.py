"""Self times of the ops in a TensorFlow profile (experiments/step_profile.py)."""

from __future__ import annotations

import collections
import glob
import os


def self_times(logdir: str) -> dict:
    """{op name: self seconds} over the executor threads of the profile in logdir."""
    from tensorflow.tsl.profiler.protobuf import xplane_pb2

    path = glob.glob(os.path.join(logdir, "**", "*.xplane.pb"), recursive=True)[0]
    space = xplane_pb2.XSpace()
    with open(path, "rb") as f:
        space.ParseFromString(f.read())
    out = collections.defaultdict(float)
    for plane in space.planes:
        names = plane.event_metadata
        for line in plane.lines:
            if not line.name.startswith("tf_Compute"):
                continue
            events = sorted(((e.offset_ps, e.offset_ps + e.duration_ps,
                              names[e.metadata_id].name) for e in line.events),
                            key=lambda e: (e[0], -e[1]))
            open_events = []  # the events that contain this one, innermost last
            for begin, end, name in events:
                while open_events and open_events[-1][1] <= begin:
                    open_events.pop()
                if open_events:
                    out[open_events[-1][2]] -= (end - begin) / 1e12
                out[name] += (end - begin) / 1e12
                open_events.append((begin, end, name))
    return dict(out)
