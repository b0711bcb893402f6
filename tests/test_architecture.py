"""The import structure of src/dlirl (docs/architecture.md): no cycle between modules, and no
module importing a package above it in the flow
data → synth → features → models → sim → train → culture → experiments → report → CLI.

Imports are read with ast, not by importing: at module level, inside functions (lazy imports)
and under ``if TYPE_CHECKING`` (annotations only, never executed), listed separately.
"""

from __future__ import annotations

import ast
import itertools
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import dlirl

SRC = Path(dlirl.__file__).parent
#: The flow, lowest first; a module may import its own rank and below. train sits above sim:
#: closed-loop selection and recovery training drive the simulator. Rank 0: the package's top-level helpers (errors, io,
#: names, ...), which every layer uses; the CLI (dlirl.cli and each package's ``commands``)
#: sits on top and wires every layer; dlirl.testing (the tests' builders) above it: nothing
#: in the package imports it.
CLI_RANK = 10
RANKS = {"data": 1, "synth": 2, "features": 3, "models": 4, "sim": 5, "train": 6,
         "culture": 7, "experiments": 8, "report": 9, "testing": CLI_RANK + 1}


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module of dlirl (the deepest that exists)
    where: str  # "module", "function" or "typing"
    line: int


def module_names(src: Path = SRC) -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its own name)."""
    out = {}
    for path in sorted(src.rglob("*.py")):
        parts = list(path.relative_to(src.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: Mapping[str, Path]) -> str:
    while name not in modules and "." in name:
        name = name.rpartition(".")[0]
    return name


def imports_of(name: str, path: Path, modules: Mapping[str, Path]) -> list[Import]:
    """The dlirl imports of one module, each with where it happens."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: list[Import] = []

    def visit(node: ast.AST, where: str) -> None:
        for child in ast.iter_child_nodes(node):
            inner = where
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                inner = "function" if where == "module" else where
            elif isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                inner = "typing"
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:  # relative: from the package, up level - 1
                    up = package.split(".")[:len(package.split(".")) - child.level + 1]
                    base = ".".join([*up, *([base] if base else [])])
                targets = [f"{base}.{a.name}" for a in child.names]
            for t in targets:
                if t == "dlirl" or t.startswith("dlirl."):
                    target = _resolve(t, modules)
                    if target != name:
                        out.append(Import(name, target, inner, child.lineno))
            visit(child, inner)

    visit(ast.parse(path.read_text(), filename=str(path)), "module")
    return out


def all_imports() -> list[Import]:
    modules = module_names()
    return [i for name, path in modules.items() for i in imports_of(name, path, modules)]


def find_cycle(edges: Iterable[tuple[str, str]]) -> list[str] | None:
    """One cycle of the directed graph as [a, b, ..., a], or None."""
    graph: dict[str, list[str]] = {}
    for a, b in edges:
        graph.setdefault(a, []).append(b)
        graph.setdefault(b, [])
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def dfs(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return [*path[path.index(w):], w]
            if w not in state and (found := dfs(w)):
                return found
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (found := dfs(v)):
            return found
    return None


def rank(module: str) -> int:
    parts = module.split(".")
    if module == "dlirl.cli" or (len(parts) > 2 and parts[2] == "commands"):
        return CLI_RANK
    if len(parts) == 1 or parts[1] not in RANKS:
        return 0
    return RANKS[parts[1]]


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in RANKS else "dlirl"


def upward(imp: Import) -> bool:
    """Whether ``imp`` reaches above its module in the flow (or across packages of one rank)."""
    r_src, r_dst = rank(imp.source), rank(imp.target)
    return r_dst > r_src or (r_src == r_dst < CLI_RANK and r_src > 0
                             and _layer(imp.source) != _layer(imp.target))


def _named(cycle: list[str] | None, imports: list[Import]) -> str:
    if cycle is None:
        return ""
    lines = {(i.source, i.target): f"{i.where} line {i.line}" for i in imports}
    return " -> ".join(cycle) + "  (" + "; ".join(
        f"{a} -> {b}: {lines[(a, b)]}" for a, b in itertools.pairwise(cycle)) + ")"


# ------------------------------------------------------------------------------- the walker
def test_the_walker_sees_module_function_and_typing_imports() -> None:
    """Known imports of the tree, one of each kind: the rules below cannot pass vacuously."""
    found = {(i.source, i.target, i.where) for i in all_imports()}
    assert ("dlirl.models.checkpoint", "dlirl.models.format", "module") in found
    assert ("dlirl.train", "dlirl.train.dlirl", "function") in found
    assert ("dlirl.report.html", "dlirl.experiments.runner", "typing") in found
    assert len(module_names()) > 60


def test_every_package_has_its_place_in_the_flow() -> None:
    packages = {p.parent.name for p in SRC.glob("*/__init__.py")}
    assert packages == set(RANKS)


def test_relative_imports_and_submodules_resolve(tmp_path: Path) -> None:
    pkg = tmp_path / "dlirl" / "a"
    pkg.mkdir(parents=True)
    for f in ("dlirl/__init__.py", "dlirl/a/__init__.py", "dlirl/a/x.py"):
        (tmp_path / f).write_text("")
    (pkg / "y.py").write_text("from . import x\nfrom dlirl.a.x import f\n"
                              "def g():\n    import dlirl.a\n")
    modules = module_names(tmp_path / "dlirl")
    got = [(i.target, i.where) for i in imports_of("dlirl.a.y", pkg / "y.py", modules)]
    assert got == [("dlirl.a.x", "module"), ("dlirl.a.x", "module"), ("dlirl.a", "function")]


def test_find_cycle_names_the_cycle() -> None:
    assert find_cycle([("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")]) == ["a", "b", "c", "a"]
    assert find_cycle([("a", "b"), ("b", "c"), ("a", "c")]) is None


def test_upward_imports_are_those_above_in_the_flow() -> None:
    def imp(a: str, b: str) -> Import:
        return Import(a, b, "module", 1)

    assert upward(imp("dlirl.experiments.runner", "dlirl.report.html"))
    assert upward(imp("dlirl.sim.engine", "dlirl.train.loop"))  # train sits above sim
    assert upward(imp("dlirl.io", "dlirl.data.dataset"))
    assert not upward(imp("dlirl.report.html", "dlirl.experiments.runner"))
    assert not upward(imp("dlirl.experiments.commands", "dlirl.report.html"))  # the CLI
    assert not upward(imp("dlirl.models.dlirl", "dlirl.models.format"))
    assert upward(imp("dlirl.cli", "dlirl.testing.sim"))
    assert not upward(imp("dlirl.testing.drives", "dlirl.experiments.metric_registry"))


# -------------------------------------------------------------------------------- the rules
def test_no_cycle_among_module_level_imports() -> None:
    imports = [i for i in all_imports() if i.where == "module"]
    cycle = find_cycle((i.source, i.target) for i in imports)
    assert cycle is None, f"import cycle: {_named(cycle, imports)}"


def test_no_cycle_counting_lazy_imports() -> None:
    """A lazy (function-level) import that closes a cycle is a cycle too; imports under
    TYPE_CHECKING never run and are left out."""
    imports = [i for i in all_imports() if i.where != "typing"]
    cycle = find_cycle((i.source, i.target) for i in imports)
    assert cycle is None, f"import cycle: {_named(cycle, imports)}"


def test_no_module_imports_a_package_above_it() -> None:
    bad = [f"{i.source} -> {i.target} ({i.where} line {i.line})"
           for i in all_imports() if upward(i)]
    assert not bad, "imports up the flow: " + "; ".join(bad)


# ------------------------------------------------------------------------- what code cites
#: Documents that are not in the repository, and issue or pull-request numbers: code and its
#: docstrings point to files in the repository (docs/...) instead.
FOREIGN = re.compile(r"\b(DESIGN|FORMATS)\.md\b|\b(issue|pull request|PR)s? ?#?\d+\b"
                     r"|(?:^|[\s(])#\d+\b", re.IGNORECASE)


def foreign_references(text: str) -> list[tuple[int, str]]:
    """(line, text) of every line of ``text`` that cites a foreign document or an issue."""
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1)
            if FOREIGN.search(line)]


def test_the_foreign_reference_check_finds_what_it_should() -> None:
    text = ("units in DESIGN.md\nsee FORMATS.md\nimplemented in issue 4\nfixes #12\n"
            "see PR 7\ncolor:#555\nentry #3 of the list\nsee docs/data.md\n")
    assert [n for n, _ in foreign_references(text)] == [1, 2, 3, 4, 5, 7]


def test_code_points_only_to_files_in_the_repository() -> None:
    repo = SRC.parents[1]
    bad = [f"{path.relative_to(repo)}:{n}: {line}"
           for path in sorted(SRC.rglob("*")) if path.suffix in (".py", ".toml", ".j2", ".md")
           for n, line in foreign_references(path.read_text())]
    assert not bad, "references to files outside the repository or to issues:\n" + "\n".join(bad)
    cited = {m for path in SRC.rglob("*.py") for m in re.findall(r"docs/[\w./-]+\.md",
                                                                 path.read_text())}
    missing = sorted(c for c in cited if not (repo / c).is_file())
    assert not missing, f"docstrings cite docs that do not exist: {missing}"
