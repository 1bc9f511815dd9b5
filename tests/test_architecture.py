"""The layers hold: every import of every module is read (ast) and checked against the rule.

* ``odvd`` (the wire layer) imports nothing of the project but itself;
* ``services.common`` imports only ``odvd`` and ``services.common``;
* a vehicle service ``services.<name>`` imports only ``odvd``, ``services.common`` and itself;
* ``tools`` (the command line, the demo, the simulator, deployment) may use all of the above;
* nothing imports ``tests`` or ``benchmarks``, and no module imports itself round a cycle.

Imports inside functions count like the others: a lazy import is still an arrow.  Imports under
``if TYPE_CHECKING:`` count for the layer rule but not for cycles (they never run).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PRODUCT = ("odvd", "services", "tools")


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path, packages: Iterable[str] = PRODUCT) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            out[module_name(path, root)] = path
    return out


def _type_checking_lines(tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    for n in ast.walk(sub):
                        if hasattr(n, "lineno"):
                            lines.add(n.lineno)
    return lines


def imports_of(name: str, path: Path, known: set[str]) -> Iterator[tuple[str, int, bool]]:
    """(imported project module, line, under TYPE_CHECKING) for every import in the module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    typing_only = _type_checking_lines(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from pkg import sub` imports the submodule when there is one
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known]
            targets = subs if len(subs) == len(node.names) else [mod, *subs]
        for t in targets:
            if t.split(".")[0] in PRODUCT + ("tests", "benchmarks"):
                while t not in known and "." in t:
                    t = t.rpartition(".")[0]
                yield t, node.lineno, node.lineno in typing_only


def layer_violation(src: str, dst: str) -> str | None:
    """Why ``src`` may not import ``dst``, or None if it may."""
    top = dst.split(".")[0]
    if top in ("tests", "benchmarks"):
        return "product code never imports tests or benchmarks"
    if src.split(".")[0] == "odvd":
        return None if top == "odvd" else "odvd imports only odvd"
    if src.startswith("services."):
        if top == "tools":
            return "services never import tools"
        if top == "odvd" or dst.startswith("services.common"):
            return None
        if src.startswith("services.common"):
            return "services.common imports only odvd and services.common"
        own = ".".join(src.split(".")[:2])
        if dst == own or dst.startswith(own + "."):
            return None
        return f"{own} imports only odvd, services.common and itself"
    return None  # tools: anything of the product


def check(root: Path, packages: Iterable[str] = PRODUCT) -> tuple[list[str], list[list[str]]]:
    """(layer violations, import cycles) of the modules under ``root``."""
    mods = modules(root, packages)
    known = set(mods)
    violations: list[str] = []
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        for dst, line, typing_only in imports_of(name, path, known):
            why = layer_violation(name, dst)
            if why:
                violations.append(f"{path.relative_to(root)}:{line}: {name} -> {dst}: {why}")
            if not typing_only and dst != name and dst in graph:
                graph[name].add(dst)
    return violations, _cycles(graph)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each as a sorted list."""
    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_import_keeps_the_layers() -> None:
    violations, _ = check(REPO)
    assert not violations, "imports that break the layer rule:\n" + "\n".join(violations)


def test_no_import_cycles() -> None:
    _, cycles = check(REPO)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


@pytest.mark.parametrize(
    ("files", "expect"),
    [
        ({"services/a/x.py": "from services.b import y\n", "services/b/y.py": ""}, "services.a imports only"),
        (
            {"services/common/c.py": "def f():\n    import services.a.x\n", "services/a/x.py": ""},
            "services.common imports only",
        ),
        ({"odvd/w.py": "from services.common import z\n", "services/common/z.py": ""}, "odvd imports only odvd"),
        ({"services/a/x.py": "from tools import t\n", "tools/t.py": ""}, "services never import tools"),
        ({"tools/t.py": "import tests.helpers\n", "tests/helpers.py": ""}, "never imports tests"),
    ],
)
def test_the_checker_finds_a_planted_violation(tmp_path: Path, files: dict[str, str], expect: str) -> None:
    _write(tmp_path, {**{f"{p}/__init__.py": "" for p in PRODUCT}, **files})
    violations, _ = check(tmp_path)
    assert any(expect in v for v in violations), violations


def test_the_checker_finds_a_planted_cycle(tmp_path: Path) -> None:
    _write(tmp_path, {f"{p}/__init__.py": "" for p in PRODUCT})
    _write(tmp_path, {"odvd/a.py": "from odvd.b import f\n", "odvd/b.py": "def f():\n    from odvd import a\n"})
    _, cycles = check(tmp_path)
    assert cycles == [["odvd.a", "odvd.b"]]
    # the same arrow only under TYPE_CHECKING is not a cycle
    _write(tmp_path, {"odvd/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from odvd import a\n"})
    assert check(tmp_path)[1] == []


# --- the README's table of parts is the layout -------------------------------------------------------
def _readme_places() -> set[str]:
    """Every path the README's table of parts names (backquoted, in its 'where' column)."""
    import re

    text = (REPO / "README.md").read_text(encoding="utf-8")
    table = text[text.index("| part | where | what |") :]
    table = table[: table.index("\n\n")]
    places: set[str] = set()
    for row in table.splitlines()[2:]:
        where = row.split("|")[2]
        places.update(p.rstrip("/") for p in re.findall(r"`([^`]+)`", where))
    return places


def _layout() -> set[str]:
    """The folders a newcomer sees: top-level ones (not hidden, not build output), and the packages of
    services/ and the modules and packages of tools/."""
    skip = {"artifacts", "out", "wheelhouse", "build", "cic.egg-info", "services", "tools"}
    out = {p.name for p in REPO.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name not in skip}
    out |= {f"services/{p.name}" for p in (REPO / "services").iterdir() if p.is_dir() and p.name != "__pycache__"}
    out |= {
        f"tools/{p.name}"
        for p in (REPO / "tools").iterdir()
        if (p.is_dir() and p.name != "__pycache__") or (p.suffix == ".py" and p.name not in ("__init__.py", "net.py"))
    }
    return out


def test_the_readme_table_of_parts_matches_the_folders_one_for_one() -> None:
    places = _readme_places()
    named = {p for p in places if "*" not in p and "." not in p.rsplit("/", 1)[-1]} | {
        p for p in places if p.startswith("tools/") and p.endswith(".py")
    }
    named |= {p.split("/")[0] for p in places if p.startswith("odvd/")}
    missing = _layout() - named
    assert not missing, f"folders the README's table of parts does not name: {sorted(missing)}"
    gone = {p for p in places if "*" not in p and not (REPO / p).exists()}
    assert not gone, f"the README's table names what does not exist: {sorted(gone)}"
