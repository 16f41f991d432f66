"""Prompt sets: defaults, YAML round trip, fingerprint, and one-line validation errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from ml.clip.prompts import (
    BACKGROUND_PROMPTS,
    FISH_PROMPTS,
    SEAGRASS_PROMPTS,
    PromptError,
    PromptSet,
    default_prompts,
    load_prompts,
    prompts_from_dict,
    save_prompts,
)
from ml.errors import SeagrassError


def test_defaults_are_the_supplement_prompts() -> None:
    prompts = default_prompts()
    assert prompts.groups == {
        "Background": list(BACKGROUND_PROMPTS),
        "Seagrass": list(SEAGRASS_PROMPTS),
    }
    assert prompts.background_groups == {"Background"}
    assert prompts.seagrass_groups == ["Seagrass"]
    assert len(BACKGROUND_PROMPTS) == 5 and len(SEAGRASS_PROMPTS) == 6
    assert "a photo of green, grass-like leaves underwater" in SEAGRASS_PROMPTS


def test_fish_group_joins_when_the_project_has_fish() -> None:
    prompts = default_prompts(["Background", "Seagrass", "Fish"])
    assert prompts.groups["Fish"] == list(FISH_PROMPTS)
    assert prompts.outliers == {"Fish": "Fish"}
    assert prompts.seagrass_groups == ["Seagrass"]
    assert prompts.outlier_class("Fish", ["Background", "Seagrass", "Fish"]) == "Fish"
    assert prompts.outlier_class("Fish", ["Background", "Seagrass"]) is None
    assert "Fish" not in default_prompts(["Background", "Ferny"]).groups


def test_flat_prompts_name_their_group() -> None:
    prompts = default_prompts(["Background", "Seagrass", "Fish"])
    texts, owners = prompts.flat()
    assert len(texts) == 16 == len(owners)
    for text, owner in zip(texts, owners, strict=True):
        assert text in prompts.groups[prompts.group_names[owner]]


def test_yaml_round_trip_keeps_the_set_and_fingerprint(tmp_path: Path) -> None:
    prompts = default_prompts(["Background", "Seagrass", "Fish"])
    path = save_prompts(prompts, tmp_path / "prompts.yaml")
    loaded = load_prompts(path)
    assert loaded.groups == prompts.groups
    assert loaded.background_groups == prompts.background_groups
    assert loaded.outliers == prompts.outliers
    assert loaded.fingerprint() == prompts.fingerprint()


def test_fingerprint_ignores_order_and_sees_content() -> None:
    a = PromptSet({"Background": ["sand", "water"], "Seagrass": ["grass"]}, {"Background"})
    b = PromptSet({"Seagrass": ["grass"], "Background": ["water", "sand"]}, {"Background"})
    c = PromptSet({"Background": ["sand", "water"], "Seagrass": ["grass!"]}, {"Background"})
    d = PromptSet({"Background": ["sand", "water"], "Seagrass": ["grass"]}, {"Seagrass"})
    assert a.fingerprint() == b.fingerprint()
    assert len({a.fingerprint(), c.fingerprint(), d.fingerprint()}) == 3
    assert len(a.fingerprint()) == 64


def test_yaml_file_written_by_hand(tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_text(
        "groups:\n"
        "  Background: [a photo of sand]\n"
        "  Seagrass: a photo of seagrass\n"  # a single prompt may be a plain string
        "  Fish: [a photo of fish]\n"
        "background: Background\n"
        "outliers: {Fish: Fish}\n",
        encoding="utf-8",
    )
    prompts = load_prompts(path)
    assert prompts.groups["Seagrass"] == ["a photo of seagrass"]
    assert prompts.outliers == {"Fish": "Fish"}


BAD_SETS = [
    ({"groups": {}, "background": ["B"]}, "groups"),
    ({"groups": {"B": ["x"]}}, "background"),
    ({"groups": {"B": ["x"], "S": ["y"]}, "background": ["Z"]}, "not defined"),
    ({"groups": {"B": ["x"]}, "background": ["B"]}, "no seagrass group"),
    ({"groups": {"B": ["x"], "S": ["x"]}, "background": ["B"]}, "appears in groups"),
    ({"groups": {"B": ["x"], "S": []}, "background": ["B"]}, "non-empty"),
    ({"groups": {"B": ["x"], "S": ["  "]}, "background": ["B"]}, "empty"),
    ({"groups": {"B": ["x"], "S": [3]}, "background": ["B"]}, "non-text"),
    ({"groups": {"B": ["x"], "bad name,": ["y"]}, "background": ["B"]}, "group name"),
    ({"groups": {"B": ["x"], "S": ["y"]}, "background": ["B"], "extra": 1}, "unknown key"),
    (
        {
            "groups": {"B": ["x"], "S": ["y"], "F": ["z"]},
            "background": ["B", "F"],
            "outliers": {"F": "Fish"},
        },
        "both background and an outlier",
    ),
    (
        {"groups": {"B": ["x"], "S": ["y"]}, "background": ["B"], "outliers": {"Q": "Fish"}},
        "outlier group 'Q'",
    ),
    ({"groups": {"B": ["x"], "S": ["y" * 400]}, "background": ["B"]}, "longer than"),
    (["not", "a", "mapping"], "expected a mapping"),
]


@pytest.mark.parametrize(("data", "expected"), BAD_SETS)
def test_bad_prompt_sets_get_one_line_errors(data: object, expected: str) -> None:
    with pytest.raises(PromptError) as info:
        prompts_from_dict(data, source="p.yaml")
    message = str(info.value)
    assert expected in message
    assert message.startswith("p.yaml: ")
    assert "\n" not in message
    assert isinstance(info.value, SeagrassError)


def test_bad_prompt_files(tmp_path: Path) -> None:
    with pytest.raises(PromptError, match="not found"):
        load_prompts(tmp_path / "missing.yaml")
    with pytest.raises(PromptError, match="is a directory"):
        load_prompts(tmp_path)
    broken = tmp_path / "broken.yaml"
    broken.write_text("groups: [unclosed\n", encoding="utf-8")
    with pytest.raises(PromptError) as info:
        load_prompts(broken)
    assert "\n" not in str(info.value) and "broken.yaml" in str(info.value)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(PromptError, match="UTF-8"):
        load_prompts(binary)
    empty = tmp_path / "empty.yaml"
    empty.write_text("", encoding="utf-8")
    with pytest.raises(PromptError, match="expected a mapping"):
        load_prompts(empty)


def test_presets_and_resolution(tmp_path: Path) -> None:
    from ml.clip.prompts import WETLANDS_BACKGROUND_PROMPTS, resolve_prompts

    wetlands = resolve_prompts("global-wetlands")
    assert wetlands.groups["Background"] == list(WETLANDS_BACKGROUND_PROMPTS)
    assert "a photo of murky, green water" in wetlands.groups["Background"]
    assert wetlands.outliers == {"Fish": "Fish"}
    assert resolve_prompts(None).fingerprint() == default_prompts().fingerprint()
    assert resolve_prompts("deepseagrass", ["Background", "Fish", "Seagrass"]).outliers == {
        "Fish": "Fish"
    }
    path = save_prompts(wetlands, tmp_path / "w.yaml")
    assert resolve_prompts(path).fingerprint() == wetlands.fingerprint()
    with pytest.raises(PromptError, match="not found"):
        resolve_prompts("no-such-preset")
