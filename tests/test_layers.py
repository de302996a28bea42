"""The import rules between the code's layers, checked over every module's ``import`` lines.

Read with ``ast`` (imports inside functions count too: a lazy import is still a dependency).
Rules:
- the numerical core (``services/forcemodel``, ``services/planning``, ``services/anatomy``,
  ``services/geometry.py``) and the file exports drawn from it (``services/exports``) import
  nothing of HTTP, Redis, Celery, the stores, the API or the worker;
- inside the core, packages depend one way only: planning -> anatomy -> forcemodel (each may
  use ``services.geometry``);
- no dependency cycle between packages (``services.X`` counts as one package, the other
  top-level folders as one each).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "api", "worker", "schemas")
CORE = (
    "services.forcemodel",
    "services.planning",
    "services.anatomy",
    "services.geometry",
    "services.exports",
)
CORE_ORDER = ("services.planning", "services.anatomy", "services.forcemodel")
FOREIGN = ("api", "worker", "redis", "fastapi", "starlette", "celery", "httpx", "uvicorn")


def _modules() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for top in PACKAGES:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            imports: set[str] = set()
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.Import):
                    imports.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    imports.add(node.module)
            out[name] = imports
    return out


def _unit(module: str) -> str:
    """services.X (a package or a module of services), or the top-level package."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "services" and len(parts) > 1 else parts[0]


def test_the_numerical_core_knows_nothing_of_http_redis_or_the_stores() -> None:
    bad = {
        m: sorted(i for i in imps if i.split(".")[0] in FOREIGN or i.startswith("services.stores"))
        for m, imps in _modules().items()
        if m.startswith(CORE)
    }
    assert {m: v for m, v in bad.items() if v} == {}


def test_core_packages_depend_one_way() -> None:
    rank = {name: i for i, name in enumerate(CORE_ORDER)}
    upward = []
    for m, imps in _modules().items():
        a = _unit(m)
        for i in imps:
            b = _unit(i)
            if a in rank and b in rank and rank[b] < rank[a]:
                upward.append(f"{m} imports {i}")
    assert upward == []


def _strongly_connected(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """Groups of two or more packages that all reach each other (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: set[frozenset[str]] = set()

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                out.add(frozenset(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_dependency_cycle_between_packages() -> None:
    graph: dict[str, set[str]] = defaultdict(set)
    for m, imps in _modules().items():
        for i in imps:
            if i.split(".")[0] in PACKAGES and _unit(i) != _unit(m):
                graph[_unit(m)].add(_unit(i))
    assert _strongly_connected(graph) == set()
