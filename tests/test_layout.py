"""The source layout, read from the code (ast, nothing imported): imports point server -> ml -> sim, ml's modules
import each other without loops, ml's folders stay cheap to import, and no module or function grows past a
ceiling."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("server", "ml", "sim")
MAX_LINES = 400
MAX_FUNCTION_LINES = 80
# A migration spells out the schema as it was at its revision, table by table: one long function by design.
LONG_FUNCTIONS_ALLOWED_UNDER = ("server/migrations/",)

# Modules already longer than MAX_LINES, with their length when the ceiling was set: they may shrink, not grow.
LONG_MODULES: dict[str, int] = {}

# Imports between ml's folders that point against evaluation -> policies -> descriptors -> correspondence.
# (importer, imported): one-line reason.
PACKAGE_EDGE_EXCEPTIONS: dict[tuple[str, str], str] = {}


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the imported module (or, for `from X import name` of a non-module, X)
    line: int
    in_function: bool
    type_checking: bool  # under `if TYPE_CHECKING:` (never run)


def _modules() -> dict[str, Path]:
    """Every module of the packages by dotted name (a package by its own name)."""
    found: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


MODULES = _modules()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(module: str) -> Iterator[Import]:
    """Every import statement of a module, where it is (module level or inside a function) and what it loads."""
    path = MODULES[module]
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]

    def walk(nodes: list[ast.stmt], in_function: bool, type_checking: bool) -> Iterator[Import]:
        for node in nodes:
            if isinstance(node, ast.Import):
                for alias in node.names:
                    yield Import(module, alias.name, node.lineno, in_function, type_checking)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    prefix = package[: len(package) - node.level + 1]
                    base = ".".join([*prefix, *([node.module] if node.module else [])])
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    yield Import(module, full if full in MODULES else base, node.lineno, in_function, type_checking)
            elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                yield from walk(node.body, True, type_checking)
            elif isinstance(node, ast.If) and _is_type_checking(node.test):
                yield from walk(node.body, in_function, True)
                yield from walk(node.orelse, in_function, type_checking)
            else:
                for field in ("body", "orelse", "finalbody", "handlers", "cases"):
                    children = getattr(node, field, None)
                    if isinstance(children, list):
                        stmts = [c for c in children if isinstance(c, ast.stmt)]
                        # except handlers and match cases hold their statements one level down
                        nested = [c for c in children if isinstance(c, ast.ExceptHandler | ast.match_case)]
                        stmts += [s for c in nested for s in c.body]
                        yield from walk(stmts, in_function, type_checking)

    yield from walk(ast.parse(path.read_text(), filename=str(path)).body, False, False)


def _resolve(target: str) -> str | None:
    """The project module an import loads (the longest known prefix of its dotted name), None outside the project."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _ml_graph() -> dict[str, set[str]]:
    """ml's module-level import graph: module -> the ml modules it loads when it is imported."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES if m.split(".")[0] == "ml"}
    for module in graph:
        for imp in _imports(module):
            target = _resolve(imp.target)
            if imp.in_function or imp.type_checking or target is None or target not in graph:
                continue
            if target != module and not module.startswith(target + "."):  # a module's own packages load first
                graph[module].add(target)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (its modules in import order, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)) is not None:
            return found
    return None


def test_imports_point_from_server_to_ml_to_sim() -> None:
    """sim imports neither ml nor server, ml does not import server: at module level and inside functions."""
    forbidden = {"sim": ("ml", "server"), "ml": ("server",)}
    violations = [
        f"{MODULES[imp.module].relative_to(REPO)}:{imp.line} imports {imp.target}"
        for module in MODULES
        for imp in _imports(module)
        if imp.target.split(".")[0] in forbidden.get(module.split(".")[0], ())
    ]
    assert not violations, "imports against server -> ml -> sim:\n" + "\n".join(violations)


def test_ml_modules_import_each_other_without_a_loop() -> None:
    cycle = _cycle(_ml_graph())
    assert cycle is None, "import cycle among ml's modules: " + " -> ".join(cycle or [])


def test_ml_folders_import_each_other_one_way() -> None:
    """evaluation -> policies -> descriptors -> correspondence (frames.py is shared): no folder loop at module level,
    except the edges listed in PACKAGE_EDGE_EXCEPTIONS."""
    order = {"correspondence": 0, "descriptors": 1, "policies": 2, "evaluation": 3}
    against = []
    for module, targets in _ml_graph().items():
        for target in targets:
            a, b = module.split("."), target.split(".")
            if len(a) < 3 or len(b) < 3 or a[1] == b[1] or (module, target) in PACKAGE_EDGE_EXCEPTIONS:
                continue
            if order[a[1]] < order[b[1]]:
                against.append(f"{module} imports {target}")
    assert not against, "imports against evaluation -> policies -> descriptors -> correspondence:\n" + "\n".join(
        sorted(against)
    )
    graph = _ml_graph()
    for module, target in PACKAGE_EDGE_EXCEPTIONS:
        assert target in graph[module], f"{module} no longer imports {target}: drop the exception"


def test_ml_folders_import_nothing_on_their_own() -> None:
    """The folders' __init__ files only describe: importing ml.policies must not pull in torch or a submodule."""
    with_imports = [
        f"{MODULES[imp.module].relative_to(REPO)}:{imp.line} imports {imp.target}"
        for module, path in MODULES.items()
        if module.startswith("ml.") and path.name == "__init__.py"
        for imp in _imports(module)
        if imp.target != "__future__"
    ]
    assert not with_imports, "\n".join(with_imports)


def test_no_module_grows_past_the_ceiling() -> None:
    too_long = []
    for path in MODULES.values():
        name = path.relative_to(REPO).as_posix()
        lines = len(path.read_text().splitlines())
        ceiling = LONG_MODULES.get(name, MAX_LINES)
        if lines > ceiling:
            too_long.append(f"{name}: {lines} lines (ceiling {ceiling})")
    assert not too_long, f"modules longer than {MAX_LINES} lines (or than their listed length):\n" + "\n".join(too_long)


def test_no_function_grows_past_the_ceiling() -> None:
    too_long = []
    for path in MODULES.values():
        name = path.relative_to(REPO).as_posix()
        if name.startswith(LONG_FUNCTIONS_ALLOWED_UNDER):
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=name)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    too_long.append(f"{name}:{node.lineno} {node.name}: {lines} lines")
    assert not too_long, f"functions longer than {MAX_FUNCTION_LINES} lines:\n" + "\n".join(too_long)
