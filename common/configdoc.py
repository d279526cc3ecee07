"""The configuration reference (docs/configuration.md), generated from the config dataclasses.

    python -m common.configdoc > docs/configuration.md

Every key of :class:`common.config.Config` with its type, default and meaning. The meaning is the key's
trailing comment in ``common/config.py`` or, without one, the first sentence of the comment block right
above it; a section's meaning is its class docstring. A key with neither is listed by :func:`undocumented`
(the tests require none), so the reference cannot silently fall behind the code.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import sys
import textwrap
import tokenize
from typing import Any

from common.config import Config

HEADER = """# Configuration reference

Generated from the config dataclasses in `common/config.py` by `python -m common.configdoc >
docs/configuration.md`; do not edit by hand. Every role reads the same run config: a YAML file given with
`--config FILE` (sections and keys as below) and `--set section.key=value` overrides on any command line
(docs/design.md §9). An unknown key or a value of the wrong type is an error that names the key. Lengths are in
metres, angles in radians and times in seconds unless a key says otherwise.
"""


def _comments(cls: type) -> dict[str, str]:
    """Field name → its meaning from the comments in the class source."""
    source = textwrap.dedent(inspect.getsource(cls))
    trailing: dict[int, str] = {}
    alone: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            (alone if not tok.line[: tok.start[1]].strip() else trailing)[tok.start[0]] = text
    meanings = {}
    for node in ast.parse(source).body[0].body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            meanings[node.target.id] = trailing.get(node.lineno) or _block_above(alone, node.lineno)
    return meanings


def _block_above(alone: dict[int, str], line: int) -> str:
    """The first sentence of the comment lines directly above ``line`` ("" when there are none)."""
    block = []
    while line - 1 - len(block) in alone:
        block.insert(0, alone[line - 1 - len(block)])
    text = " ".join(block)
    return text.split(". ")[0].rstrip(".") + "." if text else ""


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _show(value: Any) -> str:
    """A default as it is written in a YAML run config."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def _rows(cls: type, prefix: str) -> list[tuple[str, str, str, str]]:
    """(key, type, default, meaning) of every leaf key of section ``cls``, nested sections included."""
    meanings = _comments(cls)
    rows = []
    for f in dataclasses.fields(cls):
        value = _default(f)
        if dataclasses.is_dataclass(value):
            rows += _rows(type(value), f"{prefix}{f.name}.")
        else:
            rows.append((prefix + f.name, str(f.type), _show(value), meanings.get(f.name, "")))
    return rows


def _sections() -> list[tuple[str, type]]:
    return [(f.name, type(_default(f))) for f in dataclasses.fields(Config)]


def undocumented() -> list[str]:
    """Keys without a one-line meaning in ``common/config.py``."""
    return [key for name, cls in _sections() for key, _, _, meaning in _rows(cls, f"{name}.") if not meaning]


def render() -> str:
    """docs/configuration.md as Markdown: one table per top-level section."""
    parts = [HEADER]
    for name, cls in _sections():
        parts.append(f"\n## `{name}`\n")
        if cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "("):
            parts.append(inspect.cleandoc(cls.__doc__) + "\n")
        parts.append("\n| key | type | default | meaning |\n|---|---|---|---|\n")
        for key, tp, default, meaning in _rows(cls, f"{name}."):
            cell = meaning.replace("|", "\\|")
            parts.append(f"| `{key}` | `{tp}` | `{default}` | {cell} |\n")
    return "".join(parts)


if __name__ == "__main__":
    sys.stdout.write(render())
