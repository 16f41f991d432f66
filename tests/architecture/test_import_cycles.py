"""No import cycle between modules of ``app/``, counting every import statement: module
level, function-local and ``TYPE_CHECKING`` ones alike (a cycle hidden in a function is
still a cycle)."""

from __future__ import annotations

import ast
from pathlib import Path

APP = Path(__file__).resolve().parents[2] / "app"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(APP.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def app_modules() -> dict[str, Path]:
    return {module_name(p): p for p in APP.rglob("*.py")}


def imported(path: Path, modules: dict[str, Path], name: str | None = None) -> set[str]:
    """The app modules a file (module ``name``) imports (``from app.x import y`` counts
    ``app.x.y`` when that is a module, else ``app.x``)."""
    found: set[str] = set()
    name = name or module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for target in names:
            if target in modules:
                found.add(target)
            elif target.rsplit(".", 1)[0] in modules and isinstance(node, ast.ImportFrom):
                found.add(target.rsplit(".", 1)[0])
    found.discard(name)
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return out


def test_finder_sees_function_local_imports(tmp_path: Path) -> None:
    """The parser counts an import inside a function body (a cycle's usual hiding place)."""
    source = APP / "flows" / "recipe.py"
    graph_edges = imported(source, app_modules())
    assert "app.flows.predicting" in graph_edges
    fake = tmp_path / "m.py"
    fake.write_text("def f():\n    from app.jobs import service\n    import app.queue\n")
    edges = imported(fake, app_modules(), "app.fake")
    assert {"app.jobs.service", "app.queue"} <= edges


def test_cycle_finder_reports_a_cycle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_in_app() -> None:
    modules = app_modules()
    graph = {name: imported(path, modules) for name, path in modules.items()}
    # A package's __init__ importing its own submodules is how packages re-export; the
    # submodules importing siblings through the package would be a cycle and is counted.
    found = cycles(graph)
    assert found == [], "import cycles in app/: " + "; ".join(" <-> ".join(c) for c in found)
