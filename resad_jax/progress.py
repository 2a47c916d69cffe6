"""The one-line progress display on stderr shared by training and the data caches.

    {prefix}[########................] {n}/{total} {text}| {rate:6.2f} {unit}/s | ETA hh:mm:ss

redrawn in place (carriage return) at most every `interval` seconds, and always at n == total. No
project imports: every layer may use it.
"""

from __future__ import annotations

import math
import sys
import time

WIDTH = 24


class ProgressLine:
    def __init__(self, total: int, unit: str, enabled: bool, *, start: int = 0, interval: float = 0.5,
                 show_first: bool = False):
        """start: the count already done when timing begins (a resumed run's step), excluded from the rate.
        show_first: draw the first call even inside the interval."""
        self.total, self.unit, self.start, self.interval = total, unit, start, interval
        self.enabled = enabled and total > 0
        self.t0 = time.perf_counter()
        self.last = 0.0 if show_first else self.t0

    def show(self, n: int, prefix: str = "", text: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.last < self.interval and n < self.total:
            return
        self.last = now
        rate = (n - self.start) / max(now - self.t0, 1e-9)
        eta = (self.total - n) / rate if rate > 0 else float("inf")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "?"
        fill = int(WIDTH * n / self.total)
        sys.stderr.write(f"\r{prefix}[{'#' * fill}{'.' * (WIDTH - fill)}] {n}/{self.total} {text}"
                         f"| {rate:6.2f} {self.unit}/s | ETA {eta_s}  ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
