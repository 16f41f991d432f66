"""``GET /api/v1/ui-config``: the defaults and limits the UI's forms and checks show,
read from the modules that define them, so the UI holds no copy of its own."""

from __future__ import annotations

from fastapi import APIRouter

from app.auth.deps import CurrentUser
from app.images.metadata import METADATA_COLUMNS
from app.projects.models import DEFAULT_CLASSES, DEFAULT_COLS, DEFAULT_PROMPTS, DEFAULT_ROWS
from app.projects.schemas import MAX_GROUP_NAME, ClassDef
from app.projects.service import MAX_GROUPS
from app.uiconfig.schemas import (
    CoverScaleRead,
    CoverSettingsRead,
    GridLimitsRead,
    PaletteRead,
    UiConfigRead,
)
from ml import cover_scales
from ml.classes import ALL_SEAGRASS
from ml.cover_stats import DEFAULT_COVER_CLASSES
from ml.grid import MAX_GRID
from ml.palette import BACKGROUND_HEX, OKABE_ITO_HEX

router = APIRouter(tags=["installation"])


@router.get("/ui-config")
def ui_config(user: CurrentUser) -> UiConfigRead:
    """Signed-in only, like ``/model-kinds``: it holds no secret, but nothing else is open."""
    return UiConfigRead(
        default_classes=[ClassDef(**c) for c in DEFAULT_CLASSES],
        default_prompts={group: list(prompts) for group, prompts in DEFAULT_PROMPTS.items()},
        palette=PaletteRead(background=BACKGROUND_HEX, colours=list(OKABE_ITO_HEX)),
        grid=GridLimitsRead(default_rows=DEFAULT_ROWS, default_cols=DEFAULT_COLS, max=MAX_GRID),
        metadata_columns=list(METADATA_COLUMNS),
        cover=CoverSettingsRead(
            cover_classes=cover_scales.class_names(DEFAULT_COVER_CLASSES),
            scales=[
                CoverScaleRead(
                    key=s.key,
                    name=s.name,
                    bounds=list(s.bounds),
                    classes=cover_scales.class_names(s.bounds),
                    note=s.note,
                )
                for s in cover_scales.SCALES
            ],
            lowest_edge=cover_scales.LOWEST_EDGE,
            highest_edge=cover_scales.HIGHEST_EDGE,
            min_bins=cover_scales.MIN_BINS,
            max_bins=cover_scales.MAX_BINS,
            example=cover_scales.EXAMPLE,
            all_seagrass=ALL_SEAGRASS,
            max_groups=MAX_GROUPS,
            max_group_name=MAX_GROUP_NAME,
        ),
    )
