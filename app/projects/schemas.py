"""Request and response bodies of the project endpoints."""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator
from pydantic_core import PydanticCustomError

from app.auth.models import Role
from app.auth.schemas import LoginLinkRead
from app.projects.models import DEFAULT_CLASSES, DEFAULT_COLS, DEFAULT_PROMPTS, DEFAULT_ROWS
from app.serving.schemas import ServingRead
from ml import cover_scales
from ml.clip.prompts import MAX_PROMPT_CHARS
from ml.errors import SeagrassError
from ml.grid import MAX_GRID
from ml.palette import OKABE_ITO_HEX

# Anchored: a colour is put into the page's CSS, so nothing may follow the hex digits.
_COLOUR = re.compile(r"^#[0-9A-Fa-f]{6}$")
UNCLASSIFIED_HELP = (
    "Allow the cell label 'Unclassified' (-1) for cells a fish or the frame hides: "
    "left out of training data, metrics and cover; cover reports their share."
)


class ClassDef(BaseModel):
    name: str = Field(min_length=1, max_length=100)
    colour: str = Field(pattern=_COLOUR.pattern, examples=[OKABE_ITO_HEX[0]])

    @field_validator("name")
    @classmethod
    def _strip(cls, value: str) -> str:
        value = value.strip()
        if not value or "\x00" in value:
            raise ValueError("class name must be non-empty text")
        return value


def _check_classes(classes: list[ClassDef]) -> list[ClassDef]:
    names = [c.name.casefold() for c in classes]
    if len(set(names)) != len(names):
        raise ValueError("class names must be unique")
    return classes


# Prompt sets go out with every project listing: bounded like any other text.
MAX_PROMPT_CLASSES = 64
MAX_PROMPTS_PER_CLASS = 50
PromptText = Annotated[str, Field(min_length=1, max_length=MAX_PROMPT_CHARS)]
Prompts = Annotated[
    dict[
        Annotated[str, Field(min_length=1, max_length=100)],
        Annotated[list[PromptText], Field(max_length=MAX_PROMPTS_PER_CLASS)],
    ],
    Field(max_length=MAX_PROMPT_CLASSES),
]


class ProjectCreate(BaseModel):
    name: str = Field(min_length=1, max_length=200)
    description: str = Field(default="", max_length=2000)
    classes: list[ClassDef] = Field(
        default_factory=lambda: [ClassDef(**c) for c in DEFAULT_CLASSES],
        min_length=2,
        max_length=64,
        description="Class 0 is the background class.",
    )
    grid_rows: int = Field(default=DEFAULT_ROWS, ge=1, le=MAX_GRID)
    grid_cols: int = Field(default=DEFAULT_COLS, ge=1, le=MAX_GRID)
    prompts: Prompts = Field(
        default_factory=lambda: {k: list(v) for k, v in DEFAULT_PROMPTS.items()}
    )
    unclassified_cells: bool = Field(default=False, description=UNCLASSIFIED_HELP)

    _classes = field_validator("classes")(_check_classes)


COVER_CLASSES_HELP = (
    "Report cover classes beside percent cover, on the scale cover_class_bounds gives."
)
COVER_CLASS_BOUNDS_HELP = (
    f"The percent edges of the cover classes, from {cover_scales.LOWEST_EDGE:g} to "
    f"{cover_scales.HIGHEST_EDGE:g} and increasing, {cover_scales.MIN_BINS} to "
    f"{cover_scales.MAX_BINS} classes, e.g. [{cover_scales.EXAMPLE}]; null for the default "
    "scale (0-5, 5-25, 25-50, 50-75, 75-100 %)."
)
CLASS_GROUPS_HELP = (
    "Named groups of classes whose summed cover the report also gives, e.g. "
    '{"Strap-leaved": ["Strappy", "Rounded"]}; every member must be a class of the project. '
    "All seagrass (every class but the first) is always reported."
)
MAX_GROUP_NAME = 100
ClassGroups = dict[
    Annotated[
        str, StringConstraints(min_length=1, max_length=MAX_GROUP_NAME, strip_whitespace=True)
    ],
    Annotated[
        list[Annotated[str, StringConstraints(min_length=1, max_length=100)]],
        Field(min_length=1, max_length=64),
    ],
]


class ProjectUpdate(BaseModel):
    name: str | None = Field(default=None, min_length=1, max_length=200)
    description: str | None = Field(default=None, max_length=2000)
    classes: list[ClassDef] | None = Field(default=None, min_length=2, max_length=64)
    grid_rows: int | None = Field(default=None, ge=1, le=MAX_GRID)
    grid_cols: int | None = Field(default=None, ge=1, le=MAX_GRID)
    prompts: Prompts | None = None
    unclassified_cells: bool | None = Field(default=None, description=UNCLASSIFIED_HELP)
    cover_classes: bool | None = Field(default=None, description=COVER_CLASSES_HELP)
    cover_class_bounds: list[float] | None = Field(
        default=None, description=COVER_CLASS_BOUNDS_HELP
    )
    class_groups: ClassGroups | None = Field(default=None, description=CLASS_GROUPS_HELP)

    @field_validator("cover_class_bounds", mode="before")
    @classmethod
    def _bounds(cls, value: object) -> object:
        """Checked before pydantic's coercion, so "5" or NaN is refused in words too."""
        if value is None:
            return None
        try:
            return list(cover_scales.check_bounds(value))
        except SeagrassError as err:
            raise PydanticCustomError("cover_class_bounds", str(err)) from err

    @field_validator("classes")
    @classmethod
    def _classes(cls, value: list[ClassDef] | None) -> list[ClassDef] | None:
        return _check_classes(value) if value is not None else None


class ProjectRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    description: str
    classes: list[ClassDef]
    grid_rows: int
    grid_cols: int
    prompts: dict[str, list[str]]  # as stored (older rows may predate the limits)
    unclassified_cells: bool
    cover_classes: bool = False
    # Null: the default scale.
    cover_class_bounds: list[float] | None = None
    class_groups: dict[str, list[str]] | None = None
    created_by: int | None
    created_at: dt.datetime
    updated_at: dt.datetime
    # The caller's role in this project.
    role: Role | None = None
    # What answers for the project (``app.serving``); on single-project reads.
    serving: ServingRead | None = None


class MemberAdd(BaseModel):
    model_config = ConfigDict(extra="forbid")  # e.g. user_id: members come by email

    email: str = Field(min_length=3, max_length=320)
    role: Role = Role.viewer


class InviteRead(BaseModel):
    members: list[MemberRead]
    # Pass this on to the person: it signs them in once, to set their password.
    login_link: LoginLinkRead


class MemberUpdate(BaseModel):
    role: Role


class MemberRead(BaseModel):
    user_id: int
    email: str
    display_name: str
    role: Role
    created_at: dt.datetime


def project_read(
    project: Any, role: Role | None, serving: ServingRead | None = None
) -> ProjectRead:
    out = ProjectRead.model_validate(project)
    out.role = role
    out.serving = serving
    return out
