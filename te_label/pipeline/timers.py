"""Per-stage wall-clock timers summed over a run."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator


class StageTimers:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - t0
            self.calls[stage] += 1

    def add(self, seconds: dict[str, float], calls: int = 1) -> None:
        """Merge timings measured elsewhere (another process)."""
        for k, v in seconds.items():
            self.seconds[k] += v
            self.calls[k] += calls

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"seconds": round(v, 6), "calls": self.calls[k]} for k, v in sorted(self.seconds.items())}
