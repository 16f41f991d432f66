"""How many of something (event streams, uploads, predictions) each user has open, for
the per-user caps.

Two counters behind one interface (``Counts``), chosen by ``open_counts``:

- ``OpenCounts`` counts in this process. An installation with the embedded broker (and
  SQLite) runs one API process, so its count is the installation's.
- ``RedisCounts`` counts in the broker's Redis, so several API processes (``seagrass
  serve --workers N``, or API machines side by side) share each user's cap. Each open
  thing is a member of a sorted set per (cap, key), scored by when its lease ends; the
  holding process renews its leases every third of ``LEASE_S`` from a thread, so the
  slots of a process that was killed free themselves within ``LEASE_S``. The check and
  the add are one Lua script: two processes can never both take a user's last slot.

When Redis does not answer within ``REDIS_TIMEOUT_S``, a ``RedisCounts`` counts this
process's own slots for ``RETRY_S`` before asking again (a warning in the log): streams
and uploads go on while Redis restarts, each process then allowing the cap on its own.
Slots taken meanwhile are written to Redis at the next renewal.

``total`` is always this process's count: the totals it is checked against (uploads or
predictions at once) bound one process's memory and threads.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from typing import Any, Literal, Protocol

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from app.config import Settings
from app.queue import is_embedded

log = logging.getLogger(__name__)

Key = int | str
Release = Callable[[], None]

# A held slot's lease; its holder renews it every third of that while it is open.
LEASE_S = 30.0
# Redis is asked on the event loop: a Redis that does not answer may hold it this long.
REDIS_TIMEOUT_S = 0.5
# After Redis failed to answer, count in the process this long before asking again.
RETRY_S = 5.0

# KEYS[1]: the slots of one (cap, key). ARGV: lease ms, slot id, the key's limit, and
# 1 when this process is at its own total. Answers 0 (taken), 1 (key full), 2 (total).
# Redis's clock scores the leases, so API machines whose clocks differ agree.
_TAKE = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[3]) then return 1 end
if ARGV[4] == '1' then return 2 end
redis.call('ZADD', KEYS[1], now + tonumber(ARGV[1]), ARGV[2])
redis.call('PEXPIRE', KEYS[1], ARGV[1])
return 0
"""
# KEYS[1]: the slots of one (cap, key); ARGV: lease ms, then the slot ids to renew.
_RENEW = """
local t = redis.call('TIME')
local until_ms = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000) + tonumber(ARGV[1])
for i = 2, #ARGV do redis.call('ZADD', KEYS[1], until_ms, ARGV[i]) end
redis.call('PEXPIRE', KEYS[1], ARGV[1])
return 0
"""
# KEYS[1]: the slots of one (cap, key); answers how many leases have not ended.
_COUNT = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
return redis.call('ZCOUNT', KEYS[1], '(' .. now, '+inf')
"""


class CapReached(Exception):
    """``hold`` refused: the key has its ``limit`` open (``which="key"``) or the process
    its ``total_limit`` (``which="total"``)."""

    def __init__(self, which: Literal["key", "total"]) -> None:
        super().__init__(f"the {which} limit is reached")
        self.which = which


class Counts(Protocol):
    @property
    def total(self) -> int:
        """Open through this counter, in this process."""
        ...

    def of(self, key: Key) -> int:
        """Open for ``key`` (in the installation, where it is shared)."""
        ...

    def hold(self, key: Key, limit: int, total_limit: int | None = None) -> Release:
        """Count one more for ``key`` unless it has ``limit`` open (or this process
        ``total_limit``: CapReached); return the function that counts it off again,
        safe to call twice and from any thread (a stream's end and its cancellation
        may both call it)."""
        ...


def key_text(key: Key) -> str:
    # bool is an int; a caller passing one has mixed up its arguments.
    if isinstance(key, bool) or not isinstance(key, int | str):
        raise TypeError(f"a count's key is a user id or a string, not {type(key).__name__}")
    return str(key)


def _refuse_past(open_now: int, limit: int, total: int, total_limit: int | None) -> None:
    if open_now >= limit:
        raise CapReached("key")
    if total_limit is not None and total >= total_limit:
        raise CapReached("total")


def _once(release: Release) -> Release:
    done = threading.Event()

    def release_once() -> None:
        if not done.is_set():
            done.set()
            release()

    return release_once


class OpenCounts:
    """Open things per key and in all, in this process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_key: Counter[str] = Counter()
        self._total = 0

    @property
    def total(self) -> int:
        return self._total

    def of(self, key: Key) -> int:
        with self._lock:
            return self._by_key[key_text(key)]

    def hold(self, key: Key, limit: int, total_limit: int | None = None) -> Release:
        text = key_text(key)
        with self._lock:
            _refuse_past(self._by_key[text], limit, self._total, total_limit)
            self._by_key[text] += 1
            self._total += 1
        return _once(lambda: self._remove(text))

    def _remove(self, text: str) -> None:
        with self._lock:
            self._by_key[text] -= 1
            if self._by_key[text] <= 0:
                del self._by_key[text]
            self._total -= 1


class RedisCounts:
    """Open things per key for the whole installation, in Redis, under ``cap``'s name;
    this process's own slots are remembered to renew them and to count on when Redis
    does not answer."""

    def __init__(
        self, client: redis.Redis, cap: str, *, lease_s: float = LEASE_S, retry_s: float = RETRY_S
    ) -> None:
        self.cap = cap
        self._client = client
        self._prefix = f"seagrass:open:{cap}:"
        self._lease_ms = max(1, round(lease_s * 1000))
        self._renew_every_s = lease_s / 3
        self._retry_s = retry_s
        self._take = client.register_script(_TAKE)
        self._renew = client.register_script(_RENEW)
        self._count = client.register_script(_COUNT)
        self._me = uuid.uuid4().hex  # slot ids: unique to this counter, then a serial
        self._serial = itertools.count()
        self._lock = threading.Lock()  # hold runs on the event loop, releases anywhere
        self._held: dict[str, str] = {}  # slot id -> key text, this process's slots
        self._down_until = 0.0  # time.monotonic() before which Redis is not asked
        self._outage = False
        self._renewer: threading.Thread | None = None

    @property
    def total(self) -> int:
        return len(self._held)

    def of(self, key: Key) -> int:
        text = key_text(key)
        shared = self._ask(lambda: self._count(keys=[self._prefix + text]))
        if shared is None:
            with self._lock:
                return sum(1 for k in self._held.values() if k == text)
        return int(shared)

    def hold(self, key: Key, limit: int, total_limit: int | None = None) -> Release:
        text = key_text(key)
        slot = f"{self._me}:{next(self._serial)}"
        with self._lock:
            process_full = total_limit is not None and len(self._held) >= total_limit
            args: list[int | str] = [self._lease_ms, slot, limit, int(process_full)]
            answer = self._ask(lambda: self._take(keys=[self._prefix + text], args=args))
            if answer is None:
                mine = sum(1 for k in self._held.values() if k == text)
                _refuse_past(mine, limit, len(self._held), total_limit)
            elif int(answer) == 1:
                raise CapReached("key")
            elif int(answer) == 2:
                raise CapReached("total")
            self._held[slot] = text
            if self._renewer is None:
                self._renewer = threading.Thread(
                    target=self._keep_renewing, name=f"renew-{self.cap}", daemon=True
                )
                self._renewer.start()
        return _once(lambda: self._release(slot))

    def release_all(self) -> None:
        """Give back every slot this counter holds (its renewals then stop)."""
        with self._lock:
            slots = list(self._held)
        for slot in slots:
            self._release(slot)

    def _release(self, slot: str) -> None:
        with self._lock:
            text = self._held.pop(slot, None)
        if text is not None:
            self._forget(text, slot)

    def _forget(self, text: str, slot: str) -> None:
        # Unanswered, the slot's lease ends on its own.
        self._ask(lambda: self._client.zrem(self._prefix + text, slot))

    def _ask(self, call: Callable[[], Any]) -> Any | None:
        """Redis's answer, or None while it does not answer (the caller counts here)."""
        if time.monotonic() < self._down_until:
            return None
        try:
            answer = call()
        except redis.RedisError as exc:
            self._unanswered(exc)
            return None
        self._answered()
        return answer

    def _unanswered(self, exc: Exception) -> None:
        self._down_until = time.monotonic() + self._retry_s
        if not self._outage:
            self._outage = True
            log.warning(
                "Redis did not answer (%s): open %s are counted in this process, "
                "so each API process allows the per-user cap until Redis answers again",
                exc,
                self.cap,
            )

    def _answered(self) -> None:
        self._down_until = 0.0
        if self._outage:
            self._outage = False
            log.warning("Redis answers again: open %s are counted for all processes", self.cap)

    def _keep_renewing(self) -> None:
        """Renew this process's leases until it holds none (then the thread ends; the
        next hold starts another). Also asks Redis when hold would not, so slots taken
        while it was away are written there as soon as it is back."""
        while True:
            time.sleep(self._renew_every_s)
            with self._lock:
                held = dict(self._held)
                if not held:
                    self._renewer = None
                    return
            try:
                self._renew_all(held)
            except Exception as exc:  # whatever it is, the thread must go on renewing
                self._unanswered(exc)
                continue
            self._answered()
            with self._lock:
                # Released while the renewal was on its way: its slot was written again.
                gone = {slot: text for slot, text in held.items() if slot not in self._held}
            for slot, text in gone.items():
                self._forget(text, slot)

    def _renew_all(self, held: dict[str, str]) -> None:
        by_key: dict[str, list[str]] = {}
        for slot, text in held.items():
            by_key.setdefault(text, []).append(slot)
        pipe = self._client.pipeline(transaction=False)
        for text, slots in by_key.items():
            self._renew(keys=[self._prefix + text], args=[self._lease_ms, *slots], client=pipe)
        pipe.execute()


def redis_client(url: str) -> redis.Redis:
    """A client that gives up quickly: it is asked on the event loop."""
    return redis.Redis.from_url(
        url,
        socket_connect_timeout=REDIS_TIMEOUT_S,
        socket_timeout=REDIS_TIMEOUT_S,
        retry=Retry(NoBackoff(), 0),
    )


def open_counts(settings: Settings, cap: str) -> Counts:
    """The counter for ``cap``: shared through the broker's Redis where the installation
    has one, else this process's (the embedded broker serves one API process)."""
    if is_embedded(settings):
        return OpenCounts()
    try:
        client = redis_client(settings.broker_url.strip())
    except ValueError as exc:  # a broker URL that redis-py cannot open (sentinel://)
        log.warning("per-user caps are counted in each API process: %s", exc)
        return OpenCounts()
    return RedisCounts(client, cap)
