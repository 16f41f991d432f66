"""The per-user open counts: in-process, and shared through a real Redis by counters
that stand for several API processes (leases, atomic check-and-add, Redis away)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis

from app.config import Settings
from app.opencounts import (
    CapReached,
    Counts,
    OpenCounts,
    RedisCounts,
    open_counts,
    redis_client,
)
from tests.support.production import RedisServer, free_port, wait_until

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def cap() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


made: list[RedisCounts] = []


def counter(url: str, cap: str, **kw: float) -> RedisCounts:
    """A RedisCounts whose slots are given back when the test ends."""
    made.append(RedisCounts(redis_client(url), cap, **kw))
    return made[-1]


@pytest.fixture(autouse=True)
def give_back() -> Iterator[None]:
    yield
    while made:
        made.pop().release_all()


@pytest.fixture
def shared(redis_url: str, cap: str) -> Iterator[redis.Redis]:
    client = redis_client(redis_url)
    yield client
    for key in client.scan_iter(f"seagrass:open:{cap}:*"):
        client.delete(key)


def two_processes(redis_url: str, cap: str, **kw: float) -> tuple[RedisCounts, RedisCounts]:
    return counter(redis_url, cap, **kw), counter(redis_url, cap, **kw)


# ------------------------------------------------------------------ either counter


def both(redis_url: str, cap: str) -> list[Counts]:
    return [OpenCounts(), counter(redis_url, cap)]


@pytest.mark.redis
def test_hold_refuses_past_the_key_limit_then_the_total(
    redis_url: str, cap: str, shared: redis.Redis
) -> None:
    for counts in both(redis_url, cap):
        first = counts.hold(1, limit=2, total_limit=3)
        counts.hold(1, limit=2, total_limit=3)
        with pytest.raises(CapReached) as refused:
            counts.hold(1, limit=2, total_limit=3)
        assert refused.value.which == "key"
        counts.hold("user:2", limit=2, total_limit=3)
        with pytest.raises(CapReached) as refused:
            counts.hold("user:3", limit=2, total_limit=3)
        assert refused.value.which == "total"
        assert (counts.of(1), counts.of("user:2"), counts.total) == (2, 1, 3)
        # Released twice (a stream's end and its cancellation), counted off once.
        first()
        first()
        assert (counts.of(1), counts.total) == (1, 2)
        counts.hold(1, limit=2)


@pytest.mark.redis
def test_keys_are_user_ids_or_strings(redis_url: str, cap: str, shared: redis.Redis) -> None:
    for counts in both(redis_url, cap):
        for wrong in (True, 1.5, None, b"1", (1,)):
            with pytest.raises(TypeError, match="user id or a string"):
                counts.hold(wrong, limit=5)  # type: ignore[arg-type]
            with pytest.raises(TypeError):
                counts.of(wrong)  # type: ignore[arg-type]
        # A user id and its text are one key in both counters (Redis keys are text).
        counts.hold(7, limit=5)
        assert counts.of("7") == 1
        # Keys with Redis's separator, glob characters, newlines or no text at all are
        # keys like any other: none reaches another key's count.
        odd = ["a:b", "a", "*", "x\r\nFLUSHALL\r\n", "", "🐟" * 200]
        for key in odd:
            counts.hold(key, limit=1)
        assert [counts.of(key) for key in odd] == [1] * len(odd)
        assert counts.of("a:b:c") == 0


# ------------------------------------------------------------------ shared through Redis


@pytest.mark.redis
def test_two_processes_share_one_cap(redis_url: str, cap: str, shared: redis.Redis) -> None:
    one, two = two_processes(redis_url, cap)
    release = one.hold(42, limit=3)
    two.hold(42, limit=3)
    one.hold(42, limit=3)
    for counts in (one, two):
        with pytest.raises(CapReached):
            counts.hold(42, limit=3)
        assert counts.of(42) == 3
    # The totals are each process's own.
    assert (one.total, two.total) == (2, 1)
    two.hold(43, limit=3)  # another user is not held up
    release()
    assert two.of(42) == 2
    two.hold(42, limit=3)
    with pytest.raises(CapReached):
        one.hold(42, limit=3)
    one.release_all()  # what a stopping process gives back
    assert (two.of(42), one.total) == (2, 0)


@pytest.mark.redis
def test_concurrent_holds_never_pass_the_cap(redis_url: str, cap: str, shared: redis.Redis) -> None:
    """16 threads over two counters race for 5 slots: exactly 5 win."""
    counters = two_processes(redis_url, cap)
    start = threading.Barrier(16)
    won: list[int] = []
    refused: list[int] = []

    def race(n: int) -> None:
        start.wait()
        try:
            counters[n % 2].hold("user:9", limit=5)
            won.append(n)
        except CapReached:
            refused.append(n)

    threads = [threading.Thread(target=race, args=(n,)) for n in range(16)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(10)
    assert (len(won), len(refused)) == (5, 11)
    assert shared.zcard(f"seagrass:open:{cap}:user:9") == 5
    assert counters[0].total + counters[1].total == 5


HOLDER = """
import sys, time
from app.opencounts import RedisCounts, redis_client
counts = RedisCounts(redis_client(sys.argv[1]), sys.argv[2], lease_s=1.0)
counts.hold(5, limit=10)
counts.hold(5, limit=10)
print("held", flush=True)
time.sleep(600)
"""


@pytest.mark.redis
def test_a_killed_holders_slots_expire(redis_url: str, cap: str, shared: redis.Redis) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, redis_url, cap],
        stdout=subprocess.PIPE,
        cwd=REPO_ROOT,
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
    )
    try:
        assert holder.stdout is not None
        assert holder.stdout.readline().strip() == b"held"
        counts = counter(redis_url, cap)
        # Twice its lease: the live holder renews its slots.
        time.sleep(2.0)
        assert counts.of(5) == 2
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
        wait_until("the killed holder's leases ending", lambda: counts.of(5) == 0, 3.0)
        for _ in range(10):
            counts.hold(5, limit=10)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(10)


@pytest.mark.redis
def test_a_released_slot_is_not_written_back_by_a_renewal(
    redis_url: str, cap: str, shared: redis.Redis
) -> None:
    counts = counter(redis_url, cap, lease_s=0.3)
    keep = counts.hold(1, limit=10)
    for _ in range(50):
        counts.hold(1, limit=10)()
        time.sleep(0.005)
    time.sleep(0.3)
    assert counts.of(1) == 1
    keep()
    assert counts.of(1) == 0
    wait_until("the renewer stopping", lambda: counts._renewer is None, 2.0)


def test_redis_unreachable_counts_in_the_process(caplog: pytest.LogCaptureFixture) -> None:
    counts = counter(f"redis://127.0.0.1:{free_port()}/0", "streams")
    started = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="app.opencounts"):
        release = counts.hold(1, limit=2, total_limit=3)
        counts.hold(1, limit=2, total_limit=3)
        with pytest.raises(CapReached):
            counts.hold(1, limit=2, total_limit=3)
        assert counts.of(1) == 2
        release()
        release()
        assert counts.of(1) == 1
    assert time.monotonic() - started < 2.0
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "counted in this process" in warnings[0]


@pytest.mark.redis
def test_slots_taken_while_redis_was_away_count_once_it_is_back(tmp_path: Path) -> None:
    server = RedisServer(tmp_path / "redis")
    server.start()
    try:
        one, two = two_processes(server.url(), "streams", lease_s=0.6, retry_s=0.2)
        one.hold(1, limit=3)
        server.kill()
        one.hold(1, limit=3)  # Redis away: counted here
        one.hold(1, limit=3)
        with pytest.raises(CapReached):
            one.hold(1, limit=3)
        server.start()
        # The renewal writes the slots taken meanwhile: the other process sees them.
        wait_until("the slots reaching Redis", lambda: two.of(1) == 3, 5.0)
        with pytest.raises(CapReached):
            two.hold(1, limit=3)
    finally:
        server.kill()


# ------------------------------------------------------------------ the choice


def test_the_installation_chooses_the_counter(tmp_path: Path) -> None:
    embedded = Settings(data_dir=tmp_path, broker_url="")
    assert isinstance(open_counts(embedded, "uploads"), OpenCounts)
    production = Settings(data_dir=tmp_path, broker_url=" redis://127.0.0.1:6379/3 ")
    counts = open_counts(production, "uploads")
    assert isinstance(counts, RedisCounts) and counts.cap == "uploads"
    # A broker URL redis-py cannot open leaves the caps per process, not the app down.
    sentinel = Settings(data_dir=tmp_path, broker_url="sentinel://127.0.0.1:26379")
    assert isinstance(open_counts(sentinel, "uploads"), OpenCounts)
