"""Progress of long jobs that are not training steps (rendering views, scoring, meshing):
one line per item with the time so far and an ETA from the job's own pace."""

from __future__ import annotations

import math
import time
from typing import Callable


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
