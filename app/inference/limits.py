"""Concurrency caps for inference, in-process (the rate limit is app.ratelimit's).

One limiter belongs to one app instance (``app.state``); several API processes each
limit on their own, which is what a per-process inference budget wants.
"""

from __future__ import annotations

from app.opencounts import OpenCounts
from app.ratelimit import Refused


class ConcurrencyLimiter:
    """At most ``per_key`` requests in flight per key (a user) and ``total`` altogether."""

    def __init__(self, per_key: int, total: int) -> None:
        self.per_key = per_key
        self.total = total
        self._open = OpenCounts()

    @property
    def in_flight(self) -> int:
        return self._open.total

    def acquire(self, key: str) -> None:
        if self._open.of(key) >= self.per_key:
            raise Refused(
                f"at most {self.per_key} predictions per user at a time; wait for one to finish",
                1,
            )
        if self._open.total >= self.total:
            raise Refused(
                f"the server is running its maximum of {self.total} predictions; retry shortly",
                1,
            )
        self._open.add(key)

    def release(self, key: str) -> None:
        self._open.remove(key)
