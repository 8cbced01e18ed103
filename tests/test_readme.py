"""The README's config reference is generated from the config dataclasses and must not drift."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_config_reference_is_up_to_date():
    spec = importlib.util.spec_from_file_location("upd", ROOT / "scripts" / "update_readme_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    readme = (ROOT / "README.md").read_text()
    assert mod.START in readme and mod.END in readme
    assert mod.render(readme) == readme, "run: python scripts/update_readme_reference.py"


def test_readme_quick_start_runs_the_default_sweep_and_the_ci_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -e . && hoap2-mjx sweep" in readme
    assert "python -m pytest -q tests" in readme and "python -m pytest -q tests" in ci
