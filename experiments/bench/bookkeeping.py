"""The resume bookkeeping of the benchmark's runs: run_root/progress.json (the settings
it belongs to and each run's state), a run reconciled with the checkpoint it left, and
the run root itself (its default place, --fresh moving it aside).

A run's record: method, step, train_seconds, seconds_estimated (charged, not measured),
curve (its evaluations), eval_rounds, done (the rounds it finished), rounds (steps,
seconds and work of each), stop (None, "budget" or "converged").
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from typing import Callable, Dict, List, Optional

from cheaper_nerf_tf.errors import UserError

PROGRESS = "progress.json"


def new_run(method: str) -> Dict:
    """A run's record in progress.json before its first round."""
    return {"method": method, "step": 0, "train_seconds": 0.0, "seconds_estimated": 0.0,
            "curve": [], "eval_rounds": [], "done": [], "rounds": [], "stop": None}


class Progress:
    """run_root/progress.json: the settings it belongs to and each run's state."""

    def __init__(self, run_root: str, settings: Dict, methods: List[str], log: Callable,
                 owned: Optional[List[str]] = None):
        """owned: the runs this process trains, where others train the rest at the same
        time (--parallel): save() then rewrites only those, under a lock."""
        self.path = os.path.join(run_root, PROGRESS)
        self.settings = settings
        self.owned = owned
        self.runs: Dict[str, Dict] = {}
        if os.path.isfile(self.path):
            try:
                with open(self.path) as f:
                    saved = json.load(f)
            except (OSError, ValueError) as e:
                raise UserError(f"{self.path} cannot be read ({e}): pass --fresh to start "
                                "the benchmark's runs over") from None
            old = saved.get("settings", {})
            extended = extended_schedule(old, settings)
            if extended is not None:
                log(f"--budget grew from {old['budget_seconds']:.0f} to "
                    f"{settings['budget_seconds']:.0f} s: the runs stopped by the budget go "
                    "on, their evaluations so far kept")
                self.settings = settings = extended
                for r in saved["runs"].values():
                    r["stop"] = None if r["stop"] == "budget" else r["stop"]
            elif old != settings:
                changed = sorted(k for k in set(settings) | set(old)
                                 if old.get(k) != settings.get(k))
                raise UserError(f"the runs in {run_root} belong to a benchmark with other "
                                f"settings ({', '.join(changed)}): run it with its own "
                                "command again, pass --fresh to start over, or choose "
                                "another --run_root")
            self.runs = saved["runs"]
            log(f"resuming the benchmark in {run_root}: " + ", ".join(
                f"{m} at {r['train_seconds']:.0f} s" for m, r in self.runs.items()))
        for m in methods:
            self.runs.setdefault(m, new_run(m))

    @classmethod
    def in_memory(cls, settings: Dict, methods: List[str]) -> "Progress":
        """Progress that is never written (a run root that does not outlive the process)."""
        p = cls.__new__(cls)
        p.path, p.settings, p.runs = None, settings, {m: new_run(m) for m in methods}
        p.owned = None
        return p

    def save(self) -> None:
        if self.path is None:
            return
        with open(self.path + ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            runs = self.runs
            if self.owned is not None and os.path.isfile(self.path):
                with open(self.path) as f:  # the other processes' runs as they left them
                    runs = {**json.load(f)["runs"],
                            **{m: r for m, r in self.runs.items() if m in self.owned}}
            tmp = self.path + f".tmp{os.getpid()}"
            with open(tmp, "w") as f:
                json.dump({"settings": self.settings, "runs": runs}, f, indent=1)
            os.replace(tmp, self.path)


def extended_schedule(old: Dict, new: Dict) -> Optional[Dict]:
    """The settings of a fixed-schedule benchmark whose budget grew, or None if new is
    not that: every setting but the budget and its evaluation times equal, a larger budget.
    The old evaluation times are kept and the new budget is appended; the training does
    not depend on the budget (a budget run's constant learning rate does not follow it),
    so the longer runs are the ones a fresh start would train, evaluated at other times.
    With --schedule=budget the decay follows the budget, so it cannot grow (None)."""
    same = {k: v for k, v in old.items() if k not in ("budget_seconds", "eval_times")}
    if old.get("schedule") == "budget":  # its decay ran over the old budget
        return None
    if ("eval_times" not in old or "eval_times" not in new or same != {
            k: v for k, v in new.items() if k not in ("budget_seconds", "eval_times")}
            or new["budget_seconds"] <= old["budget_seconds"]):
        return None
    return {**new, "eval_times": list(old["eval_times"]) + [float(new["budget_seconds"])]}


def reconcile(trainer, run: Dict, log: Callable) -> None:
    """Restore a run and make its recorded time match the step its checkpoint holds.

    A run stopped between its checkpoint and the progress file (Ctrl-C mid-round saves a
    checkpoint; kill -9 between the two writes) has a checkpoint at another step than the
    one recorded: the difference is charged at the run's last seconds per step, and the
    estimate is reported as seconds_estimated.
    """
    step = trainer.restore()
    if step == run["step"]:
        return
    m = run["method"]
    if step == 0:
        log(f"[{m}] no checkpoint left: its run starts over")
        run.update(step=0, train_seconds=0.0, curve=[], eval_rounds=[], done=[], rounds=[],
                   stop=None)
        return
    rounds = run["rounds"]
    per_step = (rounds[-1]["seconds"] / max(rounds[-1]["steps"], 1) if rounds
                else run["train_seconds"] / max(run["step"], 1))
    delta = (step - run["step"]) * per_step
    log(f"[{m}] checkpoint at step {step}, recorded {run['step']}: {delta:+.1f} s charged "
        "at the last seconds per step")
    kept = [i for i, p in enumerate(run["curve"]) if p["step"] <= step]
    run["curve"] = [run["curve"][i] for i in kept]
    run["eval_rounds"] = [run["eval_rounds"][i] for i in kept]
    last = max(run["eval_rounds"], default=-1)
    run["done"] = [i for i in run["done"] if i <= last]
    if delta > 0 and rounds:  # the stretch, as a round, so that rounds add up to the time
        prev = rounds[-1]
        rounds.append({**prev, "steps": step - run["step"], "seconds": delta,
                       "grid_points": prev.get("grid_points", 0) * (step - run["step"])
                       // max(prev["steps"], 1), "all_masked_steps": 0, "bad_steps": 0,
                       "estimated": True})
    run.update(step=step, train_seconds=run["train_seconds"] + delta,
               seconds_estimated=run["seconds_estimated"] + abs(delta), stop=None)


def run_root_default(root: str, out_dir: str) -> str:
    """Where a budget benchmark keeps its runs: runs/benchmark/<the results folder's name>."""
    return os.path.join(root, "runs", "benchmark", os.path.basename(os.path.normpath(out_dir)))


def move_aside(run_root: str, log: Callable) -> None:
    """--fresh: the old runs move to <run_root>.replaced-<time> (never deleted)."""
    if os.path.isdir(run_root):
        dest = f"{run_root}.replaced-{time.strftime('%Y%m%d-%H%M%S')}"
        os.replace(run_root, dest)
        log(f"--fresh: moved the old benchmark runs to {dest}")
