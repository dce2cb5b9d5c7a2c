"""--parallel: the budget mode's runs side by side, one process per run, each on its own core.

One process trains its runs in turn, so a study of two runs that each need an hour of one
core takes two hours of wall time while the other core idles. With --parallel the
benchmark starts itself again once per run (--shard=<run>), each child pinned to one core
of this process's affinity before TensorFlow starts (its thread pools size themselves to
that one core), and waits. Each child trains and scores its own run and rewrites only its
own record in progress.json (bookkeeping.Progress, under a lock); the parent then builds
the report from the runs they leave, training nothing itself. A run's seconds are its own
process's, on its own core, measured the same way as in one process; the two runs share
the machine's memory bandwidth and caches, which the report's note has to say.

A stop (Ctrl-C, SIGTERM) reaches every child, each of which checkpoints; the same command
resumes them all.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from typing import Callable, Dict, List

from cheaper_nerf_tf.errors import UserError


def assign_cores(runs: List[str], cores: List[int]) -> Dict[str, int]:
    """run -> core, in order; with more runs than cores, round robin (shared cores)."""
    if not cores:
        raise UserError("--parallel: this process may run on no core (os.sched_getaffinity)")
    return {r: cores[i % len(cores)] for i, r in enumerate(runs)}


# the parent's own: a child given --fresh would move aside the run root its sibling trains in
PARENT_ONLY = ("--parallel", "--noparallel", "--shard", "--fresh", "--nofresh")


def child_argv(argv: List[str], run: str) -> List[str]:
    """The benchmark's own arguments for the child training `run` alone."""
    kept = [a for a in argv if a.split("=")[0] not in PARENT_ONLY]
    return kept + [f"--shard={run}"]


def run_shards(runs: List[str], argv: List[str], cwd: str, log: Callable) -> None:
    """Train each run in its own child process on its own core; return when all have
    finished. A child that fails raises UserError; a stop is passed on to every child
    (KeyboardInterrupt is raised again once they have saved)."""
    cores = assign_cores(runs, sorted(os.sched_getaffinity(0)))
    if len(set(cores.values())) < len(runs):
        log(f"--parallel: {len(runs)} runs on {len(set(cores.values()))} cores: some share "
            "a core, so their seconds are not one core's")
    children = {}
    for run, core in cores.items():
        cmd = [sys.executable, "-m", "experiments.benchmark"] + child_argv(argv, run)
        # a session of its own: a Ctrl-C reaches the parent alone, which passes on one
        # SIGTERM (a second signal could cut a child's checkpoint short)
        children[run] = subprocess.Popen(
            cmd, cwd=cwd, start_new_session=True,
            preexec_fn=lambda c=core: os.sched_setaffinity(0, {c}))
        log(f"--parallel: {run} on core {core} is pid {children[run].pid}")
    try:
        codes = {run: p.wait() for run, p in children.items()}
    except KeyboardInterrupt:
        for p in children.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)  # each child saves a checkpoint on it
        for p in children.values():
            p.wait()
        raise
    failed = {run: c for run, c in codes.items() if c}
    if any(c in (130, -signal.SIGTERM, -signal.SIGINT) for c in failed.values()):
        raise KeyboardInterrupt  # a child was stopped: the runs are kept, the same resumes
    if failed:
        raise UserError("--parallel: " + ", ".join(f"{r} exited with code {c}"
                                                   for r, c in failed.items())
                        + " (its output above says why); the same command resumes the rest")
