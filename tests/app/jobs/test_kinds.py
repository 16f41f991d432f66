"""The job-kind registry: complete, its references resolve, every parameter schema is
strict and bounded, it is served to the UI, and no other file lists the kinds again."""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

from app.jobs.kinds import JOB_KINDS, JobKind
from app.jobs.runner import follow_up_of, runner_of
from app.queue import QUEUES, TASK_QUEUES
from ml.kinds import MODEL_KINDS_REGISTRY
from tests.app.conftest import Api, assert_problem

ROOT = Path(__file__).resolve().parents[3]
KIND_NAMES = [kind.value for kind in JobKind]
REGISTRY = ROOT / "app" / "jobs" / "kinds.py"

# String literals that spell a kind's name but mean something else, with the reason.
OTHER_MEANINGS = {
    ("app/queue.py", "train"): "the name of the training workers' queue",
    ("app/flows/views.py", "train"): "the OpenAPI tag of the Train routes",
    ("app/flows/recipe.py", "pseudo_label"): "a step of the Train plan (TrainRecipeParams)",
    ("app/flows/recipe.py", "predict"): "a step of the Train plan",
    ("app/inference/state.py", "predict"): "a thread name prefix",
}


def test_every_kind_has_one_spec_whose_references_resolve() -> None:
    assert list(JOB_KINDS) == list(JobKind)
    for name, spec in JOB_KINDS.items():
        assert spec.name == name and spec.task_name == f"seagrass.{name}"
        assert callable(runner_of(spec))
        assert spec.follows is None or callable(follow_up_of(spec))
        assert spec.queue in QUEUES and TASK_QUEUES[spec.task_name] == spec.queue
        assert not (spec.internal_inputs & set(spec.params.model_fields))
        for field in spec.card.fields if spec.card else ():
            assert field.name in spec.params.model_fields, (name, field.name)
    # The model kinds name their training jobs; each is a registered kind that says so.
    for model in MODEL_KINDS_REGISTRY.values():
        if model.job_kind is not None:
            assert JOB_KINDS[model.job_kind].trains == model.name


def _unbounded(schema: dict[str, Any], defs: dict[str, Any], where: str) -> list[str]:
    """Places in a JSON schema where a string, list or object has no size bound."""
    if "$ref" in schema:
        return _unbounded(defs[schema["$ref"].rsplit("/", 1)[1]], defs, where)
    found: list[str] = []
    for option in schema.get("anyOf", []):
        found += _unbounded(option, defs, where)
    kind = schema.get("type")
    if kind == "string" and "maxLength" not in schema and "enum" not in schema:
        found.append(where)
    if kind == "array":
        if "maxItems" not in schema:
            found.append(where)
        found += _unbounded(schema.get("items", {}), defs, f"{where}[]")
    if kind == "object":
        if schema.get("additionalProperties") is not False:
            found.append(f"{where} (accepts unknown keys)")
        for name, sub in schema.get("properties", {}).items():
            found += _unbounded(sub, defs, f"{where}.{name}")
    return found


def test_every_parameter_schema_refuses_unknown_keys_and_bounds_sizes() -> None:
    for name, spec in JOB_KINDS.items():
        schema = spec.params.model_json_schema()
        assert _unbounded(schema, schema.get("$defs", {}), name) == []


def test_the_registry_is_served_to_signed_in_users(api: Api) -> None:
    assert_problem(api.client.get("/api/v1/job-kinds"), 401)
    response = api.client.get("/api/v1/job-kinds", headers=api.user("u@example.org"))
    assert response.status_code == 200
    served = response.json()
    assert [k["name"] for k in served] == KIND_NAMES
    by_name = {k["name"]: k for k in served}
    seafeats = by_name[JobKind.train_seafeats]
    assert seafeats["trains"] == "seafeats" and seafeats["exclusive"] is True
    assert seafeats["params_schema"]["additionalProperties"] is False
    assert seafeats["params_schema"]["properties"]["epochs"]["maximum"] == 1000
    assert [f["name"] for f in seafeats["card"]["fields"]] == ["epochs", "patch_size", "init"]
    assert by_name[JobKind.export]["card"] is None


def _python_copies(relative: str, text: str) -> list[str]:
    """Kind names written as strings, and collections of JobKind members (a second list
    of the kinds), in one Python file."""
    found = []
    for node in ast.walk(ast.parse(text, relative)):
        line = getattr(node, "lineno", 0)
        text_value = node.value if isinstance(node, ast.Constant) else None
        if text_value in KIND_NAMES and (relative, text_value) not in OTHER_MEANINGS:
            found.append(f"{relative}:{line}: {text_value!r}")
        items: list[ast.expr | None] = []
        if isinstance(node, ast.Dict):
            items = list(node.keys)
        elif isinstance(node, ast.List | ast.Tuple | ast.Set):
            items = list(node.elts)
        members = {
            ast.unparse(item).split(".")[1]
            for item in items
            if item is not None and ast.unparse(item).startswith("JobKind.")
        }
        if len(members) > 1:
            found.append(f"{relative}:{line}: a collection of kinds {sorted(members)}")
    return found


_NAMES = "|".join(KIND_NAMES)
_JS_COPIES = [
    # An object keyed by kind names (a table of titles, parameters, ...).
    re.compile(rf"(?:^|[{{,]\s*)({_NAMES})\s*:(?!:)"),
    # A list or set of kind names.
    re.compile(rf"""\[\s*["'`]({_NAMES})["'`]\s*,"""),
    # A kind compared with a name (behaviour that belongs in the registry).
    re.compile(rf"""kind\s*[!=]==?\s*["'`]({_NAMES})["'`]"""),
]
_JS_KIND = re.compile(rf"""\bkind\s*:\s*["'`]({_NAMES})["'`]""")


def _js_copies(relative: str, text: str) -> list[str]:
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        hits = [m.group(1) for pattern in _JS_COPIES for m in pattern.finditer(line)]
        # ``kind: "x"`` is a use only where a screen submits one job of that kind.
        submits = "api.post(" in line and "/jobs`" in line
        hits += [] if submits else [m.group(1) for m in _JS_KIND.finditer(line)]
        found += [f"{relative}:{number}: {name!r}: {line.strip()[:100]}" for name in hits]
    return found


def _read(path: Path) -> tuple[str, str]:
    return path.relative_to(ROOT).as_posix(), path.read_text()


def test_no_file_lists_the_kinds_but_the_registry() -> None:
    python = [
        path
        for folder in ("app", "worker")
        for path in sorted((ROOT / folder).rglob("*.py"))
        if path != REGISTRY
    ]
    scripts = sorted((ROOT / "frontend" / "js").glob("*.js"))
    copies = [hit for path in python for hit in _python_copies(*_read(path))]
    copies += [hit for path in scripts for hit in _js_copies(*_read(path))]
    assert copies == [], "kinds named outside app/jobs/kinds.py:\n" + "\n".join(copies)


def test_the_check_finds_the_copies_it_is_for() -> None:
    """The scan above is only worth something if it sees a hand-written copy."""
    module = 'LABELS = {"predict": "Predict"}\nORDER = (JobKind.predict, JobKind.export)\n'
    script = (
        'const LABELS = { predict: "Predict", export: "Export" };\n'
        'if (j.kind === "train") go();\n'
        'const job = { kind: "evaluate" };\n'
        'await api.post(`/projects/${id}/jobs`, { kind: "evaluate" });\n'
    )
    assert len(_python_copies("app/probe.py", module)) == 2
    assert [hit.split(": ")[1] for hit in _js_copies("frontend/js/probe.js", script)] == [
        "'predict'",
        "'export'",
        "'train'",
        "'evaluate'",
    ]
