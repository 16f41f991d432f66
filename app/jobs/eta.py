"""A running job's time left, extrapolated from the rate of its measured progress."""

from __future__ import annotations

# An ETA needs this much measured progress behind it, or it is noise.
ETA_MIN_PROGRESS = 0.01


def remaining_seconds(
    origin: tuple[float, float] | None, now: float, fraction: float
) -> float | None:
    """Seconds left at the rate measured since ``origin``; None while too little is known."""
    if origin is None or fraction >= 1.0:
        return None
    started, at_start = origin
    done, spent = fraction - at_start, now - started
    if done < ETA_MIN_PROGRESS or spent <= 0.0:
        return None
    return spent * (1.0 - fraction) / done
