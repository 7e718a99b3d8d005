"""The map and the walls: docs/architecture.md lists every module of trainer/, server/ and prefstudy/ (and nothing that
does not exist), no import circle exists among the project's modules (function-level imports included), and neither
trainer/ nor server/ imports the other. Reads the source with ``ast``; imports nothing of the project."""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("trainer", "server", "prefstudy")
MAP = ROOT / "docs" / "architecture.md"
LISTED = re.compile(r"`((?:" + "|".join(PACKAGES) + r")/[\w/]*?\.py)`")


def source_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def needs_listing(path: Path) -> bool:
    """Every module; a package's ``__init__.py`` only when it holds something (a docstring counts)."""
    return path.name != "__init__.py" or bool(path.read_text().strip())


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def modules() -> dict[str, Path]:
    return {module_name(p): p for p in source_files()}


def resolve(name: str) -> str | None:
    """The project module ``name`` refers to: itself, or the nearest enclosing project module; None if outside."""
    mods = modules()
    while name:
        if name in mods:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str, path: Path) -> set[str]:
    """Every project module ``module`` imports, wherever in the file the import statement is (``from pkg import
    name`` counts as ``pkg.name`` when that is a module, else as ``pkg``)."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                pkg = ".".join(base + ([node.module] if node.module else []))
            else:
                pkg = node.module or ""
            targets = [f"{pkg}.{a.name}" if f"{pkg}.{a.name}" in modules() else pkg for a in node.names]
        else:
            continue
        out.update(t for name in targets if (t := resolve(name)) and t != module)
    return out


def graph() -> dict[str, set[str]]:
    return {m: imports_of(m, p) for m, p in modules().items()}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [a, b, ..., a], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in sorted(g):
        if root in state:
            continue
        path, stack = [root], [iter(sorted(g[root]))]
        state[root] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(g[nxt])))
    return None


def test_architecture_lists_every_module():
    text = MAP.read_text()
    listed = set(LISTED.findall(text))
    files = {p.relative_to(ROOT).as_posix() for p in source_files() if needs_listing(p)}
    missing = sorted(files - listed)
    assert not missing, f"docs/architecture.md does not list {missing}: add a line with each one's role"
    gone = sorted(p for p in listed if not (ROOT / p).is_file())
    assert not gone, f"docs/architecture.md lists {gone}, which do not exist"


def test_no_import_circle():
    cycle = find_cycle(graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


def test_trainer_and_server_do_not_import_each_other():
    bad = [
        f"{m} imports {t}"
        for m, targets in graph().items()
        for t in targets
        for a, b in (("trainer", "server"), ("server", "trainer"))
        if m.split(".")[0] == a and t.split(".")[0] == b
    ]
    assert not bad, bad


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
CODE_PATH = re.compile(r"`((?:" + "|".join(PACKAGES) + r")/[\w/.]*?\.py)\b")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_docs_name_only_files_that_exist():
    """A module path in the README or docs/ names a file that exists, and a relative link leads to one."""
    bad = []
    for doc in DOCS:
        text = doc.read_text()
        bad += [f"{doc.name}: {p}" for p in CODE_PATH.findall(text) if not (ROOT / p).is_file()]
        links = [t for t in LINK.findall(text) if "://" not in t and not t.startswith("mailto:")]
        bad += [f"{doc.name}: link {t}" for t in links if not (doc.parent / t).exists()]
    assert not bad, bad
