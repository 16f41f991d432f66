"""Per-caller rate limit (token bucket) and concurrency caps, in-process.

One ``PredictLimiter`` belongs to one app instance (``app.state``); several API
processes each limit on their own, which is what a per-process inference budget wants.
Every method is called from the event loop thread only, so plain dicts need no lock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class _Bucket:
    tokens: float
    updated: float


class Refused(Exception):
    """A request over a limit: answer 429 with ``Retry-After: retry_after`` seconds."""

    def __init__(self, detail: str, retry_after: int) -> None:
        super().__init__(detail)
        self.detail = detail
        self.retry_after = max(1, retry_after)


class RateLimiter:
    """A token bucket per key: ``burst`` tokens, refilled at ``per_minute / 60`` a second."""

    def __init__(
        self,
        per_minute: float,
        burst: int,
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 100_000,
    ) -> None:
        self.rate = per_minute / 60.0
        self.burst = float(burst)
        self.clock = clock
        self.max_keys = max_keys
        self._buckets: dict[str, _Bucket] = {}

    def take(self, key: str) -> None:
        """Spend one token of ``key`` or raise Refused saying when the next one arrives."""
        if self.rate <= 0:
            return
        now = self.clock()
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= self.max_keys:
                self._forget_full(now)
            bucket = self._buckets[key] = _Bucket(tokens=self.burst, updated=now)
        bucket.tokens = min(self.burst, bucket.tokens + (now - bucket.updated) * self.rate)
        bucket.updated = now
        if bucket.tokens < 1.0:
            wait = (1.0 - bucket.tokens) / self.rate
            raise Refused(
                f"rate limit of {self.rate * 60:g} predictions per minute exceeded "
                f"(burst {self.burst:g}); retry in {math.ceil(wait)} s",
                math.ceil(wait),
            )
        bucket.tokens -= 1.0

    def _forget_full(self, now: float) -> None:
        # Buckets that have refilled carry no state worth keeping.
        for key in [
            k
            for k, b in self._buckets.items()
            if b.tokens + (now - b.updated) * self.rate >= self.burst
        ]:
            del self._buckets[key]


class ConcurrencyLimiter:
    """At most ``per_key`` requests in flight per key and ``total`` altogether."""

    def __init__(self, per_key: int, total: int) -> None:
        self.per_key = per_key
        self.total = total
        self.in_flight = 0
        self._by_key: dict[str, int] = {}

    def acquire(self, key: str) -> None:
        if self._by_key.get(key, 0) >= self.per_key:
            raise Refused(
                f"at most {self.per_key} predictions per token at a time; wait for one to finish",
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
