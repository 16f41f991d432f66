"""Concurrency caps for inference (the rate limit is app.ratelimit's).

One limiter belongs to one app instance (``app.state``). The per-user cap is counted by
its ``counts`` (app.opencounts.open_counts: for the whole installation where it has
Redis); the total is this process's, which is what a per-process inference budget wants.
"""

from __future__ import annotations

from app.opencounts import CapReached, Counts, OpenCounts, Release
from app.ratelimit import Refused


class ConcurrencyLimiter:
    """At most ``per_key`` requests in flight per key (a user) and ``total`` altogether."""

    def __init__(self, per_key: int, total: int, counts: Counts | None = None) -> None:
        self.per_key = per_key
        self.total = total
        self._open = counts if counts is not None else OpenCounts()

    @property
    def in_flight(self) -> int:
        return self._open.total

    def acquire(self, key: str) -> Release:
        """Take a slot for ``key``; return the function that gives it back."""
        try:
            return self._open.hold(key, self.per_key, self.total)
        except CapReached as exc:
            if exc.which == "key":
                raise Refused(
                    f"at most {self.per_key} predictions per user at a time; "
                    "wait for one to finish",
                    1,
                ) from None
            raise Refused(
                f"the server is running its maximum of {self.total} predictions; retry shortly",
                1,
            ) from None
