"""What ``GET /api/v1/ui-config`` answers."""

from __future__ import annotations

from pydantic import BaseModel, Field

from app.projects.schemas import ClassDef


class PaletteRead(BaseModel):
    background: str = Field(description="Colour of a background class.")
    colours: list[str] = Field(description="Colours of the other classes, in the order given.")


class GridLimitsRead(BaseModel):
    default_rows: int
    default_cols: int
    max: int = Field(description="The most rows, and the most columns, a grid may have.")


class UiConfigRead(BaseModel):
    default_classes: list[ClassDef] = Field(description="A new project's classes; 0 is background.")
    default_prompts: dict[str, list[str]] = Field(description="A new project's CLIP prompts.")
    palette: PaletteRead
    grid: GridLimitsRead
    metadata_columns: list[str] = Field(description="The columns a metadata CSV may have.")
    cover: CoverSettingsRead


class CoverSettingsRead(BaseModel):
    cover_classes: list[str] = Field(
        description="The cover classes (percent) a project may report."
    )
    all_seagrass: str = Field(
        description="The group every report gives: all classes but the first."
    )
    max_groups: int = Field(description="The most class groups a project may name.")
    max_group_name: int = Field(description="The longest a group's name may be.")
