"""Each table the UI shows is written once: default classes and prompts in ml, the palette
in ml/palette.py, the grid limit in ml/grid.py, the metadata columns in
app/images/metadata.py, the model kinds in ml/kinds.py. The service reads them there and
the web UI asks the server (GET /ui-config, GET /model-kinds); these scans fail on a
hand-written copy anywhere else."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from app.images.metadata import METADATA_COLUMNS
from ml.classes import DEFAULT_CLASSES
from ml.clip.prompts import (
    BACKGROUND_PROMPTS,
    FISH_PROMPTS,
    SEAGRASS_PROMPTS,
    WETLANDS_BACKGROUND_PROMPTS,
)
from ml.grid import MAX_GRID
from ml.kinds import MODEL_KINDS_REGISTRY
from ml.palette import BACKGROUND_HEX, OKABE_ITO_HEX

ROOT = Path(__file__).resolve().parents[3]
CLASS_NAMES = frozenset(DEFAULT_CLASSES)
PROMPTS = frozenset(
    BACKGROUND_PROMPTS + SEAGRASS_PROMPTS + WETLANDS_BACKGROUND_PROMPTS + FISH_PROMPTS
)
HEX = re.compile("|".join(re.escape(c) for c in (BACKGROUND_HEX, *OKABE_ITO_HEX)), re.I)
# Numbers that were, somewhere, the largest grid: the limit itself, the form's old 50.
GRID_NUMBERS = frozenset({MAX_GRID, 50, 10_000})
GRID_WORDS = re.compile(r"(?<![a-z])(rows?|cols|grid)(?![a-z])", re.I)
# Patch sizes in pixels share the numbers.
PIXEL_WORDS = re.compile(r"size|px", re.I)
# Four column names in one place is their list written out (an export's image columns,
# or EXIF's position and time, share three with it).
COLUMN_NAMES = frozenset(METADATA_COLUMNS) - {"filename"}
MODEL_KINDS = frozenset(MODEL_KINDS_REGISTRY)

# Where the tables are defined: the scans skip these files.
SOURCES = {
    "ml/classes.py",
    "ml/clip/prompts.py",
    "ml/palette.py",
    "ml/grid.py",
    "ml/kinds.py",
    "app/images/metadata.py",
}
# Values that spell a table's entry but mean something else, with the reason.
OTHER_MEANINGS = {
    ("app/installation/weights.py", "a photo of seagrass"): "a probe that CLIP encodes text",
    ("app/inference/body.py", 10_000): "a parse bound; /predict's limit is a setting",
    ("frontend/js/actions.js", "seaclip"): "a step of the Train plan",
    ("ml/synthetic.py", "Ferny"): "how the synthetic surveys draw each default morphotype",
    ("ml/synthetic.py", "Rounded"): "how the synthetic surveys draw each default morphotype",
    ("ml/synthetic.py", "Strappy"): "how the synthetic surveys draw each default morphotype",
}


def _grid_number(relative: str, line: str, value: object) -> bool:
    return (
        isinstance(value, int)
        and not isinstance(value, bool)
        and value in GRID_NUMBERS
        and bool(GRID_WORDS.search(line))
        and not PIXEL_WORDS.search(line)
        and (relative, value) not in OTHER_MEANINGS
    )


def _text_copies(relative: str, value: str) -> list[str]:
    """What one piece of text copies: a class name, a prompt, a palette colour."""
    if (relative, value) in OTHER_MEANINGS:
        return []
    found = []
    if value in CLASS_NAMES:
        found.append(f"default class {value!r}")
    if value in PROMPTS:
        found.append(f"default prompt {value!r}")
    found += [f"palette colour {m.group(0)!r}" for m in HEX.finditer(value)]
    if len({word for word in re.findall(r"\w+", value) if word in COLUMN_NAMES}) >= 4:
        found.append(f"metadata columns in {value[:60]!r}")
    return found


def _python_copies(relative: str, text: str) -> list[str]:
    lines = text.splitlines()
    found = []
    for node in ast.walk(ast.parse(text, relative)):
        if not isinstance(node, ast.Constant):
            continue
        where = f"{relative}:{node.lineno}"
        if isinstance(node.value, str):
            found += [f"{where}: {hit}" for hit in _text_copies(relative, node.value)]
        elif _grid_number(relative, lines[node.lineno - 1], node.value):
            found.append(f"{where}: grid limit {node.value}")
    # A tuple or list of the column names, written out again.
    for node in ast.walk(ast.parse(text, relative)):
        if isinstance(node, ast.List | ast.Tuple):
            names = {e.value for e in node.elts if isinstance(e, ast.Constant)} & COLUMN_NAMES
            if len(names) >= 4:
                found.append(f"{relative}:{node.lineno}: metadata columns {sorted(names)}")
    return sorted(found, key=lambda hit: int(hit.split(":")[1]))


_JS_STRING = re.compile(r"""(["'`])((?:\\.|(?!\1).)*)\1""")
_JS_NUMBER = re.compile(r"(?<![\w.#])(\d[\d_]*)(?![\w.])")
_JS_BOUND = re.compile(r"(?:[<>]=?|\bmax\s*:)\s*(\d[\d_]*)\b")
_JS_ARTEFACT = re.compile(r"""\.artefact\s*[!=]==?\s*(["'`])\w+\1""")
_JS_KIND_NAMES = "|".join(sorted(MODEL_KINDS))
# A kind used as a property name (`layers.ensemble`) or an object key (`{ seafeats: ... }`).
_JS_KIND_NAME = re.compile(rf"(?:\.({_JS_KIND_NAMES})\b|(?:^|[{{,]\s*)({_JS_KIND_NAMES})\s*:)")


def _js_copies(relative: str, text: str) -> list[str]:
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        code = line.strip()
        if code.startswith(("//", "*", "/*")):
            continue
        where = f"{relative}:{number}"
        strings = [m.group(2) for m in _JS_STRING.finditer(code)]
        for value in [m.group(2) for m in _JS_STRING.finditer(_JS_ARTEFACT.sub("", code))]:
            found += [f"{where}: {hit}" for hit in _text_copies(relative, value)]
            if value in MODEL_KINDS and (relative, value) not in OTHER_MEANINGS:
                found.append(f"{where}: model kind {value!r}")
        names = {value for value in strings if value in COLUMN_NAMES}
        if len(names) >= 4:
            found.append(f"{where}: metadata columns {sorted(names)}")
        # The registry's artefact "ensemble" shares the ensemble kind's name.
        outside = _JS_STRING.sub('""', _JS_ARTEFACT.sub("", code))
        for match in _JS_KIND_NAME.finditer(outside):
            found.append(f"{where}: model kind {match.group(1) or match.group(2)!r}")
        for match in _JS_NUMBER.finditer(outside):
            value = int(match.group(1).replace("_", ""))
            if _grid_number(relative, code, value):
                found.append(f"{where}: grid limit {value}")
        for value in strings:
            # `max: "50"` in an element's attributes.
            if value.isdigit() and _grid_number(relative, code, int(value)):
                found.append(f"{where}: grid limit {value}")
        # A bound checked by hand (`v <= 50`), whatever the line calls it; not a time.
        for match in _JS_BOUND.finditer(outside):
            value = int(match.group(1).replace("_", ""))
            if value in GRID_NUMBERS and "Date.now" not in code:
                found.append(f"{where}: grid bound {value}")
    return found


def _relative(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_no_file_copies_a_table() -> None:
    python = [
        path
        for folder in ("app", "worker", "ml")
        for path in sorted((ROOT / folder).rglob("*.py"))
        if _relative(path) not in SOURCES
    ]
    scripts = sorted((ROOT / "frontend" / "js").glob("*.js"))
    copies = [hit for path in python for hit in _python_copies(_relative(path), path.read_text())]
    copies += [hit for path in scripts for hit in _js_copies(_relative(path), path.read_text())]
    assert copies == [], "tables written out again:\n" + "\n".join(copies)


def test_the_check_finds_the_copies_it_is_for() -> None:
    """The scan above is only worth something if it sees a hand-written copy."""
    module = (
        'CLASSES = ["Background", "Ferny"]\n'
        'PALETTE = ("#e69f00",)\n'
        'PROMPT = "a photo of sand"\n'
        "grid_rows: int = Field(le=64)\n"
        'COLUMNS = ("site", "depth", "latitude", "taken_at")\n'
        'HELP = "columns: filename, site, latitude, longitude, depth"\n'
    )
    assert [hit.split(": ", 1)[1] for hit in _python_copies("app/probe.py", module)] == [
        "default class 'Background'",
        "default class 'Ferny'",
        "palette colour '#e69f00'",
        "default prompt 'a photo of sand'",
        "grid limit 64",
        "metadata columns ['depth', 'latitude', 'site', 'taken_at']",
        "metadata columns in 'columns: filename, site, latitude, longitude, depth'",
    ]
    script = (
        'const DEFAULT_CLASSES = [{ name: "Strappy", colour: "#009E73" }];\n'
        'const prompts = { seagrass: ["a photo of seagrass"] };\n'
        'h("input", { type: "number", id: "rows", max: "50" });\n'
        "if (rows > 64) refuse();\n"
        'h("input", { type: "number", id, max: "50", oninput: () => v <= 50 && go() });\n'
        'const COLUMNS = ["filename", "site", "depth", "latitude", "taken_at"];\n'
        'if (v.kind === "ensemble") go();\n'
        "const first = layers.seafeats ? 1 : 0;\n"
        "const KEYS = { seaclip: 1 };\n"
        "// a comment may say Ferny, 64 rows and #E69F00\n"
    )
    assert [hit.split(": ", 1)[1] for hit in _js_copies("frontend/js/probe.js", script)] == [
        "default class 'Strappy'",
        "palette colour '#009E73'",
        "default prompt 'a photo of seagrass'",
        "grid limit 50",
        "grid limit 64",
        "grid bound 64",
        "grid bound 50",
        "metadata columns ['depth', 'latitude', 'site', 'taken_at']",
        "model kind 'ensemble'",
        "model kind 'seafeats'",
        "model kind 'seaclip'",
    ]
