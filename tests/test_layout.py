"""The package's import graph, built from its `import` statements (lazy and TYPE_CHECKING ones
included), is acyclic: each subpackage sits on top of the ones it uses."""

from __future__ import annotations

import ast
from pathlib import Path

import lerobot_wcm

PACKAGE = Path(lerobot_wcm.__file__).parent


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its body."""
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = ".".join(anchor[: len(anchor) - node.level + 1] + ([node.module] if node.module else []))
                names = [base, *(f"{base}.{a.name}" for a in node.names)]
            else:
                continue
            for name in names:
                while name and name not in files:  # `from pkg.mod import func` -> pkg.mod
                    name = name.rpartition(".")[0]
                # A submodule importing its own parent package is how Python loads it, not an edge.
                if name and name != mod and not mod.startswith(name + "."):
                    graph[mod].add(name)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_graph_sees_lazy_and_type_checking_imports():
    graph = import_graph()
    assert "lerobot_wcm.rl.awr" in graph["lerobot_wcm.compat"]  # imported inside a function
    assert "lerobot_wcm.critic.configuration_wcm" in graph["lerobot_wcm.critic.hub"]  # under TYPE_CHECKING
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_import_graph_is_acyclic():
    assert find_cycle(import_graph()) is None


def test_configuration_modules_import_no_cli_or_rl_code():
    # A configuration is read by LeRobot's registry on every command: it depends on constants and
    # data definitions only, never on a CLI module or the workarounds.
    graph = import_graph()
    for mod in graph:
        if mod.rpartition(".")[2].startswith("configuration_"):
            assert "lerobot_wcm.compat" not in graph[mod], mod
            assert not {m for m in graph[mod] if m.endswith(("label_advantages", "advantages", "cli", "recipe"))}, mod


def test_every_package_is_listed_for_installation():
    """pyproject.toml lists its packages explicitly: a package left out is missing from a wheel
    (an editable install from the source tree would still find it, so nothing else would fail)."""
    import tomllib

    listed = set(tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {module_name(p) for p in PACKAGE.rglob("__init__.py")}
    on_disk |= {p.parent.name for p in (PACKAGE.parent / "lerobot_policy_wcm").glob("__init__.py")}
    assert on_disk - listed == set(), "add these to [tool.setuptools] packages in pyproject.toml"
