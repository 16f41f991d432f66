"""How many of something (uploads, event streams, predictions) each user has open.

Every counter here belongs to one app instance and is used from the event loop thread
only, so plain dicts need no lock.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable


class OpenCounts:
    """Open things per key (a user) and in all."""

    def __init__(self) -> None:
        self.total = 0
        self._by_key: dict[Hashable, int] = {}

    def of(self, key: Hashable) -> int:
        return self._by_key.get(key, 0)

    def add(self, key: Hashable) -> None:
        self._by_key[key] = self.of(key) + 1
        self.total += 1

    def remove(self, key: Hashable) -> None:
        left = self.of(key) - 1
        if left > 0:
            self._by_key[key] = left
        else:
            self._by_key.pop(key, None)
        self.total = max(0, self.total - 1)

    def hold(self, key: Hashable) -> Callable[[], None]:
        """Count one more for ``key``; return the function that counts it off again,
        safe to call twice (a stream's end and its cancellation may both call it)."""
        self.add(key)
        released = False

        def release() -> None:
            nonlocal released
            if not released:
                released = True
                self.remove(key)

        return release
