"""Projects: a class list with colours, a patch grid and CLIP prompt sets."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Boolean, ForeignKey, Integer, String, false
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow

# Okabe-Ito colour-blind-safe palette; Background gets the neutral grey.
OKABE_ITO = ["#999999", "#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00"]
DEFAULT_CLASSES: list[dict[str, str]] = [
    {"name": "Background", "colour": "#999999"},
    {"name": "Ferny", "colour": "#E69F00"},
    {"name": "Rounded", "colour": "#56B4E9"},
    {"name": "Strappy", "colour": "#009E73"},
]
# The SeaCLIP prompt ensembles from the paper's supplement.
DEFAULT_PROMPTS: dict[str, list[str]] = {
    "background": [
        "a photo of sand",
        "a photo of water",
        "a photo of sand or water",
        "a blurry photo of water",
        "a blurry photo of sand",
    ],
    "seagrass": [
        "a blurry photo of seagrass",
        "a photo containing some seagrass",
        "a photo of underwater plants",
        "a photo of underwater grass",
        "a photo of green, grass-like leaves underwater",
        "a photo of seagrass",
    ],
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
    created_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)

    @property
    def class_names(self) -> list[str]:
        return [str(c["name"]) for c in self.classes]
