"""Prompt ensembles for zero-shot CLIP pseudo-labelling, kept as data.

A prompt set has named groups of prompts. Some groups are *background* (sand, water),
some may be *outliers* mapped to a project class (Fish for the Global Wetlands case),
and every other group is *seagrass*: a cell whose most probable prompt belongs to a
seagrass group takes its image's label. Defaults are the supplement's prompts.

YAML form (``--prompts prompts.yaml``)::

    groups:
      Background: ["a photo of sand", "a photo of water"]
      Seagrass: ["a photo of seagrass"]
      Fish: ["a photo of fish"]
    background: [Background]
    outliers: {Fish: Fish}        # optional: group -> project class

The fingerprint is a SHA-256 of the canonical form, so pseudo-labels computed for the
same images with the same prompt set (whatever the order in the file) can be reused.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ml.errors import SeagrassError

BACKGROUND_PROMPTS: tuple[str, ...] = (
    "a photo of sand",
    "a photo of water",
    "a photo of sand or water",
    "a blurry photo of water",
    "a blurry photo of sand",
)
SEAGRASS_PROMPTS: tuple[str, ...] = (
    "a blurry photo of seagrass",
    "a photo containing some seagrass",
    "a photo of underwater plants",
    "a photo of underwater grass",
    "a photo of green, grass-like leaves underwater",
    "a photo of seagrass",
)
# Global Wetlands (supplement): two more background prompts for its greener water.
WETLANDS_BACKGROUND_PROMPTS: tuple[str, ...] = (
    "a photo of sand",
    "a photo of blue water",
    "a photo of murky, green water",
    "a photo of sand or water",
    "a blurry photo of water",
    "a blurry photo of sand",
)
FISH_PROMPTS: tuple[str, ...] = (
    "a photo of fish",
    "a close-up photo of fish",
    "a blurry photo of fish",
    "a photo containing part of a fish",
    "a photo of fish scales",
)

# Group names become CSV columns (prob_<group>), so keep them plain.
GROUP_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MAX_PROMPTS = 512
MAX_PROMPT_CHARS = 300
KNOWN_KEYS = frozenset({"groups", "background", "outliers"})


class PromptError(SeagrassError):
    """A prompt set is malformed; the message names the problem in one line."""


@dataclass(frozen=True)
class PromptSet:
    """Named prompt groups; ``background_groups`` and ``outliers`` classify them."""

    groups: dict[str, list[str]]
    background_groups: set[str]
    # outlier group -> project class it stands for (background if the project lacks it)
    outliers: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)

    @property
    def group_names(self) -> list[str]:
        return list(self.groups)

    @property
    def seagrass_groups(self) -> list[str]:
        return [
            name
            for name in self.groups
            if name not in self.background_groups and name not in self.outliers
        ]

    def flat(self) -> tuple[list[str], list[int]]:
        """All prompts in order and, for each, the index of its group in ``group_names``."""
        prompts: list[str] = []
        owners: list[int] = []
        for index, name in enumerate(self.groups):
            prompts.extend(self.groups[name])
            owners.extend([index] * len(self.groups[name]))
        return prompts, owners

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "groups": {name: list(prompts) for name, prompts in self.groups.items()},
            "background": [name for name in self.groups if name in self.background_groups],
        }
        if self.outliers:
            data["outliers"] = dict(self.outliers)
        return data

    def canonical(self) -> str:
        """Order-independent JSON form: what the pseudo-labels depend on, nothing else."""
        data = {
            "groups": {name: sorted(prompts) for name, prompts in sorted(self.groups.items())},
            "background": sorted(self.background_groups),
            "outliers": dict(sorted(self.outliers.items())),
        }
        return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False)

    def fingerprint(self) -> str:
        return hashlib.sha256(self.canonical().encode("utf-8")).hexdigest()

    def outlier_class(self, group: str, classes: Sequence[str]) -> str | None:
        """The project class an outlier group maps to, or None when the project lacks it."""
        target = self.outliers.get(group)
        return target if target is not None and target in classes else None


def validate(prompts: PromptSet) -> None:
    """Raise PromptError unless the set can label cells unambiguously."""
    groups = prompts.groups
    if not isinstance(groups, dict) or not groups:
        raise PromptError("prompt set has no groups")
    seen: dict[str, str] = {}
    total = 0
    for name, items in groups.items():
        if not isinstance(name, str) or not GROUP_NAME.match(name):
            raise PromptError(
                f"prompt group name {name!r} must be 1-64 letters, digits, '_', '-' or '.'"
            )
        if not isinstance(items, list) or not items:
            raise PromptError(f"prompt group {name!r} must be a non-empty list of prompts")
        for prompt in items:
            if not isinstance(prompt, str) or not prompt.strip():
                raise PromptError(f"prompt group {name!r} holds an empty or non-text prompt")
            if len(prompt) > MAX_PROMPT_CHARS:
                raise PromptError(
                    f"prompt in group {name!r} is longer than {MAX_PROMPT_CHARS} characters"
                )
            if prompt in seen:
                raise PromptError(
                    f"prompt {prompt!r} appears in groups {seen[prompt]!r} and {name!r}"
                    if seen[prompt] != name
                    else f"prompt {prompt!r} appears twice in group {name!r}"
                )
            seen[prompt] = name
        total += len(items)
    if total > MAX_PROMPTS:
        raise PromptError(f"prompt set has {total} prompts; at most {MAX_PROMPTS} are allowed")
    background = prompts.background_groups
    if not background:
        raise PromptError("prompt set names no background group")
    unknown = sorted(set(background) - set(groups))
    if unknown:
        raise PromptError(f"background group(s) {', '.join(map(repr, unknown))} are not defined")
    for group, target in prompts.outliers.items():
        if group not in groups:
            raise PromptError(f"outlier group {group!r} is not defined")
        if group in background:
            raise PromptError(f"group {group!r} cannot be both background and an outlier")
        if not isinstance(target, str) or not target.strip():
            raise PromptError(f"outlier group {group!r} must map to a class name")
    if not any(name not in background and name not in prompts.outliers for name in groups):
        raise PromptError(
            "prompt set has no seagrass group (one that is neither background nor outlier)"
        )


def default_prompts(classes: Sequence[str] | None = None) -> PromptSet:
    """The supplement's prompts; the Fish outlier group joins when the project has Fish."""
    groups = {"Background": list(BACKGROUND_PROMPTS), "Seagrass": list(SEAGRASS_PROMPTS)}
    outliers: dict[str, str] = {}
    if classes is not None and "Fish" in classes:
        groups["Fish"] = list(FISH_PROMPTS)
        outliers["Fish"] = "Fish"
    return PromptSet(groups=groups, background_groups={"Background"}, outliers=outliers)


def wetlands_prompts() -> PromptSet:
    """The supplement's Global Wetlands set: Background, Seagrass and the Fish outlier."""
    return PromptSet(
        groups={
            "Background": list(WETLANDS_BACKGROUND_PROMPTS),
            "Seagrass": list(SEAGRASS_PROMPTS),
            "Fish": list(FISH_PROMPTS),
        },
        background_groups={"Background"},
        outliers={"Fish": "Fish"},
    )


PRESETS: tuple[str, ...] = ("deepseagrass", "global-wetlands")


def resolve_prompts(spec: str | Path | None, classes: Sequence[str] | None = None) -> PromptSet:
    """A preset name (deepseagrass, global-wetlands), a YAML file, or None for the default."""
    if spec is None or str(spec) == "deepseagrass":
        return default_prompts(classes)
    if str(spec) == "global-wetlands":
        return wetlands_prompts()
    return load_prompts(spec)


def prompts_from_dict(data: Any, source: str = "prompt set") -> PromptSet:
    """Build a PromptSet from the YAML/JSON structure described in the module docstring."""
    if not isinstance(data, Mapping):
        raise PromptError(f"{source}: expected a mapping with 'groups' and 'background'")
    extra = sorted(set(map(str, data)) - KNOWN_KEYS)
    if extra:
        raise PromptError(
            f"{source}: unknown key(s) {', '.join(extra)}; expected groups, background, outliers"
        )
    raw_groups = data.get("groups")
    if not isinstance(raw_groups, Mapping) or not raw_groups:
        raise PromptError(f"{source}: 'groups' must map group names to lists of prompts")
    groups: dict[str, list[str]] = {}
    for name, items in raw_groups.items():
        if isinstance(items, str):
            items = [items]
        if not isinstance(items, list):
            raise PromptError(f"{source}: group {name!r} must be a list of prompts")
        groups[str(name)] = [item.strip() if isinstance(item, str) else item for item in items]
    raw_background = data.get("background")
    if isinstance(raw_background, str):
        raw_background = [raw_background]
    if not isinstance(raw_background, list) or not raw_background:
        raise PromptError(f"{source}: 'background' must list at least one group name")
    raw_outliers = data.get("outliers") or {}
    if not isinstance(raw_outliers, Mapping):
        raise PromptError(f"{source}: 'outliers' must map group names to class names")
    try:
        return PromptSet(
            groups=groups,
            background_groups={str(name) for name in raw_background},
            outliers={str(k): v for k, v in raw_outliers.items()},
        )
    except PromptError as exc:
        raise PromptError(f"{source}: {exc}") from None


def load_prompts(path: str | Path) -> PromptSet:
    """Read a prompt set from a YAML (or JSON) file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PromptError(f"prompts file not found: {path}") from None
    except IsADirectoryError:
        raise PromptError(f"prompts file is a directory: {path}") from None
    except UnicodeDecodeError:
        raise PromptError(f"{path}: not a UTF-8 text file") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise PromptError(f"{path}{where}: {problem}") from None
    return prompts_from_dict(data, source=str(path))


def save_prompts(prompts: PromptSet, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        yaml.safe_dump(prompts.to_dict(), sort_keys=False, allow_unicode=True), encoding="utf-8"
    )
    return path
