"""Self times of the ops in a TensorFlow profile (experiments/step_profile.py)."""

from __future__ import annotations

import collections
import glob
import os


def line_self_times(events) -> dict:
    """{name: self seconds} of one thread's events.

    events: (begin_ps, end_ps, name) triples of one timeline, where an event that starts
    inside another ends inside it (one thread's stack). An event's self time is its
    duration less that of the events directly inside it, so the line's self times add up
    to the time its outermost events cover.
    """
    out = collections.defaultdict(float)
    open_events = []  # the events that contain this one, innermost last
    for begin, end, name in sorted(events, key=lambda e: (e[0], -e[1])):
        while open_events and open_events[-1][1] <= begin:
            open_events.pop()
        if open_events:
            out[open_events[-1][2]] -= (end - begin) / 1e12
        out[name] += (end - begin) / 1e12
        open_events.append((begin, end, name))
    return dict(out)


def thread_lines(logdir: str) -> list:
    """The executor threads' events in the profile in logdir: one list of
    (begin_ps, end_ps, name) per tf_Compute line."""
    from tensorflow.tsl.profiler.protobuf import xplane_pb2

    path = glob.glob(os.path.join(logdir, "**", "*.xplane.pb"), recursive=True)[0]
    space = xplane_pb2.XSpace()
    with open(path, "rb") as f:
        space.ParseFromString(f.read())
    lines = []
    for plane in space.planes:
        names = plane.event_metadata
        for line in plane.lines:
            if line.name.startswith("tf_Compute"):
                lines.append([(e.offset_ps, e.offset_ps + e.duration_ps,
                               names[e.metadata_id].name) for e in line.events])
    return lines


def self_times(logdir: str) -> dict:
    """{op name: self seconds} summed over the executor threads of the profile in logdir.

    Threads run side by side, so the sum over all names can pass the wall time the
    profile covered; each thread's own sum cannot pass its outermost events' time.
    """
    out = collections.defaultdict(float)
    for events in thread_lines(logdir):
        for name, t in line_self_times(events).items():
            out[name] += t
    return dict(out)
