"""The predictions-at-once caps: per user across API processes (two limiters on one
Redis stand for two processes), the total per process."""

from __future__ import annotations

import time

import pytest

from app.inference.limits import ConcurrencyLimiter
from app.opencounts import RedisCounts, redis_client
from app.ratelimit import Refused


@pytest.mark.redis
def test_two_processes_share_each_users_prediction_cap(redis_url: str) -> None:
    cap = f"predictions-test-{time.monotonic_ns()}"
    one, two = (
        ConcurrencyLimiter(1, 2, RedisCounts(redis_client(redis_url), cap)) for _ in range(2)
    )
    held = [one.acquire("user:1")]
    try:
        with pytest.raises(Refused, match="at most 1 predictions per user at a time"):
            two.acquire("user:1")
        held.append(one.acquire("user:2"))
        with pytest.raises(Refused, match="the server is running its maximum of 2"):
            one.acquire("user:3")
        held.append(two.acquire("user:3"))  # the other process's total is its own
        held[0]()
        held.append(two.acquire("user:1"))
        assert (one.in_flight, two.in_flight) == (1, 2)
    finally:
        for release in held:
            release()
