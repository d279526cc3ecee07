"""Rules the whole repository keeps: the generated configuration reference is current, every config key says
what it means, no file points outside the repository for its docs, and no function exceeds 60 lines."""

from __future__ import annotations

import ast
import subprocess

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
