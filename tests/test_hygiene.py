"""Source hygiene found by reading (issue 12): no unreachable code, docstrings that name only
what exists, a terminal free of MJX's optional-backend message. Pure Python, a few seconds."""

from __future__ import annotations

import ast
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "hoap2_mjx"
WARP = "Failed to import warp"


def _functions(tree):
    return [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def test_no_statement_follows_a_return():
    """A statement after `return` in the same block never runs (found: tasks._refined_solve)."""
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            for field in ("body", "orelse", "finalbody"):
                block = getattr(node, field, None)
                if not isinstance(block, list):
                    continue
                for i, stmt in enumerate(block[:-1]):
                    if isinstance(stmt, (ast.Return, ast.Raise)):
                        bad.append(f"{path.relative_to(PKG.parent)}:{block[i + 1].lineno}")
    assert not bad, f"unreachable statements after return/raise: {bad}"


@pytest.mark.parametrize("module", ["hoap2_mjx.sim.metrics"])
def test_module_docstring_names_only_what_exists(module):
    """Every `identifier` in backticks in the module docstring is defined in the module
    (found: metrics.py named a `finalize` that does not exist)."""
    mod = importlib.import_module(module)
    names = re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", mod.__doc__ or "")
    assert names
    missing = [n for n in names if not hasattr(mod, n)]
    assert not missing, f"{module} docstring names {missing}, which {module} does not define"


def test_command_output_is_free_of_the_warp_message(tmp_path):
    """mujoco.mjx prints "Failed to import warp" (stdout) when the optional warp-lang is absent:
    a new user reads it as an error. Neither stream of the command may carry it."""
    env = {**os.environ, "PYTHONPATH": str(PKG.parent)}
    for args in (["--help"], ["tune", "--help"], ["model", "--out", str(tmp_path), "--width", "16",
                                                   "--height", "16"]):
        r = subprocess.run([sys.executable, "-m", "hoap2_mjx", *args], capture_output=True, text=True,
                           env=env, cwd=tmp_path, timeout=300)
        assert WARP not in r.stdout and WARP not in r.stderr, (args, r.stdout[-300:], r.stderr[-300:])


LAYERS = ("plant", "controller", "sim", "config", "outputs", "jobs", "cli")  # bottom to top


def _layer(module: str) -> int | None:
    """Layer of a dotted hoap2_mjx module (None: the package root)."""
    parts = module.split(".")
    if len(parts) < 2:
        return None
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else None


def _imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hoap2_mjx"):
            for a in node.names:
                yield node.module, a.name, a.asname
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None, a.asname


def test_layers_import_only_downward_and_no_private_names_or_one_letter_aliases():
    """plant < controller < sim < config < outputs < jobs < cli: a module imports only its own
    layer or below; no private name is imported from another module; no one-letter aliases."""
    upward, private, aliases = [], [], []
    for path in sorted(PKG.rglob("*.py")):
        mod = "hoap2_mjx." + ".".join(path.relative_to(PKG).with_suffix("").parts)
        mine = _layer(mod)
        for module, name, asname in _imports(path):
            if asname is not None and len(asname) == 1:
                aliases.append(f"{mod}: {module}.{name or ''} as {asname}")
            if not module.startswith("hoap2_mjx"):
                continue
            target = f"{module}.{name}" if name and _layer(module) is None and name in LAYERS else module
            theirs = _layer(target)
            if mine is not None and theirs is not None and theirs > mine:
                upward.append(f"{mod} imports {target}")
            if name and name.startswith("_") and name != "__version__":
                private.append(f"{mod} imports {module}.{name}")
    assert not upward, upward
    assert not private, private
    assert not aliases, aliases
