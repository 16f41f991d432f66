"""An in-process token bucket per key, for the predict API and for login attempts.

One limiter belongs to one app instance (``app.state``); several API processes each
limit on their own. Sync routes call it from threadpool threads, so it takes a lock.
"""

from __future__ import annotations

import math
import threading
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
    """A token bucket per key: ``burst`` tokens, refilled at ``per_minute / 60`` a second.

    ``what`` names the counted thing in the refusal ("predictions", "failed logins").
    A rate of 0 disables the limit.
    """

    def __init__(
        self,
        per_minute: float,
        burst: int,
        what: str = "requests",
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 100_000,
    ) -> None:
        self.rate = per_minute / 60.0
        self.burst = float(burst)
        self.what = what
        self.clock = clock
        self.max_keys = max_keys
        self._buckets: dict[str, _Bucket] = {}
        self._lock = threading.Lock()

    def take(self, key: str) -> None:
        """Spend one token of ``key`` or raise Refused saying when the next one arrives."""
        with self._lock:
            bucket = self._refill(key)
            if bucket is None:
                return
            self._refuse_if_empty(bucket)
            bucket.tokens -= 1.0

    def check(self, key: str) -> None:
        """Raise Refused when ``key`` has no token left, without spending one."""
        with self._lock:
            bucket = self._refill(key)
            if bucket is not None:
                self._refuse_if_empty(bucket)

    def would_refuse(self, key: str) -> bool:
        """Whether ``check`` would raise now (nothing spent)."""
        with self._lock:
            bucket = self._refill(key)
            return bucket is not None and bucket.tokens < 1.0

    def spend(self, key: str) -> None:
        """Spend a token of ``key`` if it has one (count an event, never refuse)."""
        with self._lock:
            bucket = self._refill(key)
            if bucket is not None:
                bucket.tokens = max(0.0, bucket.tokens - 1.0)

    def _refill(self, key: str) -> _Bucket | None:
        if self.rate <= 0:
            return None
        now = self.clock()
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= self.max_keys:
                self._forget_full(now)
            bucket = self._buckets[key] = _Bucket(tokens=self.burst, updated=now)
        bucket.tokens = min(self.burst, bucket.tokens + (now - bucket.updated) * self.rate)
        bucket.updated = now
        return bucket

    def _refuse_if_empty(self, bucket: _Bucket) -> None:
        if bucket.tokens < 1.0:
            wait = (1.0 - bucket.tokens) / self.rate
            raise Refused(
                f"rate limit of {self.rate * 60:g} {self.what} per minute exceeded "
                f"(burst {self.burst:g}); retry in {math.ceil(wait)} s",
                math.ceil(wait),
            )

    def _forget_full(self, now: float) -> None:
        # Buckets that have refilled carry no state worth keeping.
        for key in [
            k
            for k, b in self._buckets.items()
            if b.tokens + (now - b.updated) * self.rate >= self.burst
        ]:
            del self._buckets[key]
