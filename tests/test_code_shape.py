"""The size bars of giftcli's code: no module over 400 lines, no function body over 80
(read with ``ast``; docstrings and blank lines inside a body count)."""

from __future__ import annotations

import ast
from pathlib import Path

import giftcli

ROOT = Path(giftcli.__file__).parent
MAX_MODULE_LINES, MAX_BODY_LINES = 400, 80


def body_lengths(source: str) -> dict[str, int]:
    """``{"line name": lines of its body}`` of every function and method in ``source``."""
    return {
        f"{node.lineno} {node.name}": node.end_lineno - node.body[0].lineno + 1
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
    }


def test_no_module_over_400_lines():
    lengths = {
        str(p.relative_to(ROOT)): len(p.read_text().splitlines()) for p in ROOT.rglob("*.py")
    }
    assert len(lengths) > 80  # the walk sees the package
    assert not {name: n for name, n in lengths.items() if n > MAX_MODULE_LINES}


def test_no_function_body_over_80_lines():
    too_long = {
        f"{p.relative_to(ROOT)}:{name}": n
        for p in sorted(ROOT.rglob("*.py"))
        for name, n in body_lengths(p.read_text()).items()
        if n > MAX_BODY_LINES
    }
    assert not too_long


def test_a_body_is_measured_from_its_first_statement_to_its_last():
    source = 'def f():\n    """Doc."""\n' + "    x = 1\n" * 80 + "\n\ndef g():\n    pass\n"
    assert body_lengths(source) == {"1 f": 81, f"{85} g": 1}
