"""Concurrency caps for inference, in-process (the rate limit is app.ratelimit's).

One limiter belongs to one app instance (``app.state``); several API processes each
limit on their own, which is what a per-process inference budget wants. Every method
is called from the event loop thread only, so plain dicts need no lock.
"""

from __future__ import annotations

from app.ratelimit import Refused


class ConcurrencyLimiter:
    """At most ``per_key`` requests in flight per key (a user) and ``total`` altogether."""

    def __init__(self, per_key: int, total: int) -> None:
        self.per_key = per_key
        self.total = total
        self.in_flight = 0
        self._by_key: dict[str, int] = {}

    def acquire(self, key: str) -> None:
        if self._by_key.get(key, 0) >= self.per_key:
            raise Refused(
                f"at most {self.per_key} predictions per user at a time; wait for one to finish",
                1,
            )
        if self.in_flight >= self.total:
            raise Refused(
                f"the server is running its maximum of {self.total} predictions; retry shortly",
                1,
            )
        self._by_key[key] = self._by_key.get(key, 0) + 1
        self.in_flight += 1

    def release(self, key: str) -> None:
        count = self._by_key.get(key, 0) - 1
        if count > 0:
            self._by_key[key] = count
        else:
            self._by_key.pop(key, None)
        self.in_flight = max(0, self.in_flight - 1)
