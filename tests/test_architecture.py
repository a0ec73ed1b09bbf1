"""
The layout rules of the package (README, "Contributing"), checked on the source: sb3-contrib's import rule between
the sub-packages, no import cycle between them, and no function longer than a screen.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_elue"
ALGORITHM_FOLDERS = ("elue", "pearl", "baselines")
# What each folder may import from sb3_elue besides itself
ALLOWED = {
    **{folder: {"common", "envs"} for folder in ALGORITHM_FOLDERS},
    "common": {"envs"},
    "envs": set(),
}
MAX_FUNCTION_LINES = 60


def node_of(module: str) -> str:
    """
    The sub-package (``elue``, ``common``, ...) or top-level module (``zoo``, ``plots``, ...) of a dotted name;
    ``sb3_elue`` for the package's ``__init__``.
    """
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "sb3_elue"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> set[str]:
    """Every sb3_elue module ``path`` imports, at module level or inside a function (relative imports resolved)."""
    modules = set()
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # ``from sb3_elue import plots`` imports the module sb3_elue.plots; ``from sb3_elue import ELUE`` the package
            submodules = [f"{base}.{alias.name}" for alias in node.names if _is_module(f"{base}.{alias.name}")]
            modules.update(submodules or [base])
    return {module for module in modules if module == "sb3_elue" or module.startswith("sb3_elue.")}


def _is_module(dotted: str) -> bool:
    path = PACKAGE.parent.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def import_graph() -> dict[str, set[str]]:
    """Sub-package or top-level module -> those it imports (itself left out)."""
    graph: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        source = node_of(module_name(path))
        targets = {node_of(module) for module in imported_modules(path)} - {source}
        graph.setdefault(source, set()).update(targets)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` as a list of nodes (first == last), or None (depth-first search)."""
    state: dict[str, str] = {}
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == "open":
                return [*path[path.index(target) :], target]
            if target not in state and (cycle := visit(target)):
                return cycle
        state[node] = "done"
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_graph_is_read_from_the_source():
    graph = import_graph()
    assert {"common", "elue", "pearl", "baselines", "envs", "sb3_elue"} <= set(graph)
    assert {"common", "envs"} <= graph["elue"] and "pearl" in graph["sb3_elue"]


def test_no_import_cycle_between_sub_packages():
    graph = import_graph()
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph) or [])}"
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"], "the check finds cycles"


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_import_rule(folder):
    """Algorithm folders import only common/ and envs/; common/ no algorithm folder (only envs/); envs/ neither."""
    graph = import_graph()
    forbidden = graph.get(folder, set()) - ALLOWED[folder]
    offenders = sorted(
        f"{path.relative_to(PACKAGE.parent)} imports {module}"
        for path in (PACKAGE / folder).rglob("*.py")
        for module in imported_modules(path)
        if node_of(module) in forbidden
    )
    assert not offenders, "\n".join(offenders)


def function_length(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines from the ``def`` to the end, the signature and the docstring left out."""
    body = node.body
    first = body[0]
    length = node.end_lineno - first.lineno + 1  # type: ignore[operator]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        length -= first.end_lineno - first.lineno + 1  # type: ignore[operator]
    return length


def test_no_function_is_longer_than_a_screen():
    long = sorted(
        f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name}: {function_length(node)} lines"
        for path in PACKAGE.rglob("*.py")
        for node in ast.walk(ast.parse(path.read_text(), str(path)))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and function_length(node) > MAX_FUNCTION_LINES
    )
    advice = "split them; in a long constructor, move argument checks into _check_* helpers"
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines ({advice}):\n" + "\n".join(long)
