"""Projects: a class list with colours, a patch grid and CLIP prompt sets."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Boolean, ForeignKey, Integer, String, false
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow
from ml.classes import DEFAULT_CLASSES as ML_DEFAULT_CLASSES
from ml.clip.prompts import BACKGROUND_PROMPTS, SEAGRASS_PROMPTS
from ml.cover_stats import DEFAULT_COVER_CLASSES
from ml.palette import default_colours

# The library's default classes with their palette colours, and its default CLIP prompts
# in the form a project stores them.
DEFAULT_CLASSES: list[dict[str, str]] = [
    {"name": name, "colour": colour}
    for name, colour in zip(ML_DEFAULT_CLASSES, default_colours(ML_DEFAULT_CLASSES), strict=True)
]
DEFAULT_PROMPTS: dict[str, list[str]] = {
    "background": list(BACKGROUND_PROMPTS),
    "seagrass": list(SEAGRASS_PROMPTS),
}
DEFAULT_ROWS = 5
DEFAULT_COLS = 8


class Project(Base):
    __tablename__ = "projects"
    __table_args__ = {"sqlite_autoincrement": True}

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    description: Mapped[str] = mapped_column(String(2000), default="")
    # [{"name": ..., "colour": "#RRGGBB"}, ...]; index 0 is the background class.
    classes: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    grid_rows: Mapped[int] = mapped_column(Integer, default=DEFAULT_ROWS)
    grid_cols: Mapped[int] = mapped_column(Integer, default=DEFAULT_COLS)
    # {"background": [...], "seagrass": [...], <outlier class>: [...]}
    prompts: Mapped[dict[str, Any]] = mapped_column(JSON)
    # Reviewers may mark cells "Unclassified" (hidden by a fish or the frame): such cells
    # are kept out of training data, metrics and cover, and cover reports their share.
    unclassified_cells: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    # Report cover classes beside percent cover, on the scale whose percent edges are
    # ``cover_class_bounds`` (e.g. [0, 10, 30, 70, 100]; None: the default scale).
    cover_classes: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    cover_class_bounds: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    # Named groups of classes that cover is also reported for: {"Seagrass": ["Ferny", ...]}.
    class_groups: Mapped[dict[str, list[str]] | None] = mapped_column(JSON, nullable=True)
    created_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)

    @property
    def cover_bounds(self) -> tuple[float, ...]:
        """The percent edges of the project's cover classes."""
        bounds = self.cover_class_bounds
        return tuple(float(b) for b in bounds) if bounds else DEFAULT_COVER_CLASSES

    @property
    def class_names(self) -> list[str]:
        return [str(c["name"]) for c in self.classes]
