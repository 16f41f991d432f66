"""The temperature a model version's maps are stated with (fitted by
``app.flows.calibration``), read by everything that writes or serves its maps."""

from __future__ import annotations

from app.modelversions.models import ModelVersion

# Where a version's metrics keep its calibration record.
METRICS_KEY = "calibration"


def temperature_of(version: ModelVersion | None) -> float:
    """The version's fitted temperature; 1 (probabilities as the models give them)
    when it has none."""
    fitted = ((version.metrics or {}) if version is not None else {}).get(METRICS_KEY) or {}
    temperature = fitted.get("temperature")
    return float(temperature) if isinstance(temperature, int | float) and temperature > 0 else 1.0
