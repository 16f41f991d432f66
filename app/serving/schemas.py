"""The ``serving`` block: what answers for a project, as the API and the browser show it."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel


class ServingRead(BaseModel):
    # The version whose stored predictions are the project's map (None: no model yet).
    version_id: int | None
    kind: str | None
    # The models that run, one per kind.
    member_ids: list[int]
    kinds: list[str]
    since: dt.datetime | None
    # Which branch of the rule chose it, in words.
    rule: str
    # How screens name it, e.g. "Ensemble #7 (SeaFeats #3 + SeaCLIP #5)".
    label: str
