"""Progress of long jobs that are not training steps (rendering views, scoring, meshing):
one line per item with the time so far and an ETA from the job's own pace."""

from __future__ import annotations

import math
import time
from typing import Callable


def parse_budget(text: str, flag: str = "--budget") -> float:
    """'15m', '900s', '900', '1.5h' -> seconds (> 0); UserError naming flag otherwise."""
    from cheaper_nerf_tf.errors import UserError

    t = text.strip().lower()
    scale = {"s": 1.0, "m": 60.0, "h": 3600.0}.get(t[-1:], None)
    try:
        value = float(t[:-1] if scale else t) * (scale or 1.0)
    except ValueError:
        value = float("nan")
    if not math.isfinite(value) or value <= 0:
        raise UserError(f"{flag}={text!r} is not a time: give seconds, minutes or hours, "
                        f"e.g. {flag}=15m, {flag}=900s or {flag}=1.5h")
    return value


def fmt_seconds(s: float) -> str:
    """12m05s, 1h02m, or ? for an unknown time."""
    if not math.isfinite(s):
        return "?"
    s = int(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Eta:
    """Counts finished items of a job of `total` and logs a line per `every` items (and
    at the last): "<what> 3/25 (<note>): 12 s so far, ETA 1m28s" (the ETA assumes the
    pace so far)."""

    def __init__(self, total: int, what: str, log: Callable[[str], None], every: int = 1):
        self.total, self.what, self.log = int(total), what, log
        self.every = max(int(every), 1)
        self.done = 0
        self.t0 = time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def eta(self) -> float:
        if self.done == 0:
            return float("nan")
        return self.elapsed / self.done * (self.total - self.done)

    def advance(self, note: str = "") -> None:
        self.done += 1
        if self.done % self.every and self.done != self.total:
            return
        note = f" ({note})" if note else ""
        self.log(f"{self.what} {self.done}/{self.total}{note}: {self.elapsed:.0f} s so far, "
                 f"ETA {fmt_seconds(self.eta())}")
