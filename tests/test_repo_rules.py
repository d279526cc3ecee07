"""Rules the whole repository keeps: the generated configuration reference is current, every config key says
what it means, no file points outside the repository for its docs, no function exceeds 60 lines, and the
import rules of docs/design.md §2 hold with no import circle among the project's modules."""

from __future__ import annotations

import ast
import subprocess
from pathlib import Path

from conftest import ROOT

from common import configdoc

MAX_FUNCTION_LINES = 60
# Functions allowed over MAX_FUNCTION_LINES, each with the reason it reads better whole ("path::qualname").
LONG_FUNCTIONS: dict[str, str] = {}
# Names of the reference notes kept outside this repository; the docs that replace them live in docs/.
OUTSIDE = ("../" + "shared", "DESIGN" + ".md", "METHOD" + ".md", "ENVIRONMENTS" + ".md")


def _repo_files(pattern: str = "") -> list[str]:
    """Tracked files and untracked ones git does not ignore, that exist in the working tree."""
    cmd = ["git", "ls-files", "--cached", "--others", "--exclude-standard", *([pattern] if pattern else [])]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return sorted({f for f in out.splitlines() if (ROOT / f).is_file()})


def test_configuration_reference_is_current():
    committed = (ROOT / "docs" / "configuration.md").read_text()
    assert committed == configdoc.render(), (
        "docs/configuration.md is out of date with common/config.py: regenerate it with "
        "`.venv/bin/python -m common.configdoc > docs/configuration.md` and commit it"
    )


def test_every_config_key_has_a_meaning():
    missing = configdoc.undocumented()
    assert not missing, (
        f"config keys without a one-line meaning: {missing}; add a trailing comment to each field in "
        "common/config.py, then regenerate docs/configuration.md (`python -m common.configdoc`)"
    )


def test_no_file_points_outside_the_repository():
    found = []
    for name in _repo_files():
        try:
            text = (ROOT / name).read_text()
        except UnicodeDecodeError:
            continue  # images and other binary files
        found += [f"{name}: {word}" for word in OUTSIDE if word in text]
    assert not found, f"point at docs/design.md, docs/method.md or docs/environment.md instead: {found}"


def _long_functions() -> dict[str, int]:
    long = {}
    for name in _repo_files("*.py"):
        tree = ast.parse((ROOT / name).read_text(), filename=name)
        stack = [(tree, "")]
        while stack:
            node, prefix = stack.pop()
            for child in ast.iter_child_nodes(node):
                qual = f"{prefix}{getattr(child, 'name', '')}"
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = child.end_lineno - child.lineno + 1
                    if lines > MAX_FUNCTION_LINES:
                        long[f"{name}::{qual}"] = lines
                stack.append(
                    (child, f"{qual}." if isinstance(child, (ast.ClassDef, ast.FunctionDef)) else prefix)
                )
    return long


def test_no_function_over_60_lines():
    long = _long_functions()
    over = {k: v for k, v in long.items() if k not in LONG_FUNCTIONS}
    assert not over, (
        f"functions over {MAX_FUNCTION_LINES} lines (def to last line): {over}; split them, or add them to "
        "LONG_FUNCTIONS in tests/test_repo_rules.py with the reason they read better whole"
    )
    stale = [k for k in LONG_FUNCTIONS if k not in long]
    assert not stale, f"no longer over {MAX_FUNCTION_LINES} lines, drop them from LONG_FUNCTIONS: {stale}"


PACKAGES = ("common", "actor", "learner", "replay")
# What each role may import besides itself and common/ (docs/design.md §2): the actor only the learner's model
# modules (algorithm factory, acting networks and greedy chain, encoders, the checkpoint reader), never its service.
MAY_IMPORT: dict[str, set[str]] = {
    "common": set(),
    "replay": set(),
    "learner": set(),
    "actor": {
        "learner.algorithms",
        "learner.agent",
        "learner.networks",
        "learner.encoders",
        "learner.checkpoint",
    },
}


def _module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """The nodes under ``if TYPE_CHECKING:`` (annotations only: never executed)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def import_graph(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, set[str]]:
    """Module → the project modules it imports, at any depth (inside functions too; not under TYPE_CHECKING).
    ``from pkg import sub`` is an edge to ``pkg.sub`` when that is a module, else to ``pkg``."""
    paths = {_module_name(root, p): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        skip, deps = _type_checking_nodes(tree), set()
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, *([node.module] if node.module else [])])
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in paths]
                deps.update(subs or [base])
        graph[name] = {_owner(d, paths) for d in deps if _owner(d, paths) not in (None, name)}
    return graph


def _owner(dotted: str, paths: dict[str, Path]) -> str | None:
    """The project module a dotted import name lands in (None: not the project's)."""
    while dotted and dotted not in paths:
        dotted = dotted.rpartition(".")[0]
    return dotted or None


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan's algorithm, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.append(member)
                    if member == node:
                        break
                if len(group) > 1:
                    circles.append(sorted(group))
    return circles


def test_no_import_circle():
    circles = import_circles(import_graph(ROOT))
    assert not circles, (
        f"import circles (imports inside functions count): {circles}; move the shared piece to a lower module "
        "or the command to common/ops/, instead of hiding the import in a function"
    )


def test_roles_import_only_what_docs_design_allows():
    broken = []
    for module, deps in sorted(import_graph(ROOT).items()):
        role = module.split(".")[0]
        for dep in sorted(deps):
            if dep.split(".")[0] not in (role, "common") and dep not in MAY_IMPORT[role]:
                broken.append(f"{module} imports {dep}")
    assert not broken, f"imports across roles that docs/design.md §2 forbids: {broken}"


def test_the_circle_check_finds_a_circle_hidden_in_a_function(tmp_path):
    pkg = tmp_path / "common"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("def f():\n    from common import high  # hidden\n")
    (pkg / "high.py").write_text("from common.low import f\n")
    (pkg / "typed.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from common import low\n"
    )
    (pkg / "rel.py").write_text("from .low import f\n")
    graph = import_graph(tmp_path, ("common",))
    assert graph["common.typed"] == set() and graph["common.rel"] == {"common.low"}
    assert import_circles(graph) == [["common.high", "common.low"]]
