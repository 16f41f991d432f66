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


class CoverScaleRead(BaseModel):
    key: str = Field(description='"default" is the scale of a project with no scale set.')
    name: str
    bounds: list[float] = Field(description="The classes' percent edges.")
    classes: list[str]
    note: str = Field(description="How the scale's classes map onto percent cover.")


class CoverSettingsRead(BaseModel):
    cover_classes: list[str] = Field(description="The default scale's cover classes (percent).")
    scales: list[CoverScaleRead] = Field(description="Well-known scales a project may choose.")
    lowest_edge: float = Field(description="A scale's first edge, percent.")
    highest_edge: float = Field(description="A scale's last edge, percent.")
    min_bins: int = Field(description="The fewest classes a scale may have.")
    max_bins: int = Field(description="The most classes a scale may have.")
    example: str = Field(description="A scale of one's own, as typed.")
    all_seagrass: str = Field(
        description="The group every report gives: all classes but the first."
    )
    max_groups: int = Field(description="The most class groups a project may name.")
    max_group_name: int = Field(description="The longest a group's name may be.")
