"""The README is a short entrance; the docs it points to exist, speak of the tool (not of its
history), and the generated config reference in docs/ matches the config dataclasses."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hoap2_mjx.config import reference as config_reference

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
MOVED = ("findings.md", "tuning.md", "performance.md", "config_reference.md")


def test_readme_quick_start_runs_the_default_sweep_and_the_ci_test_command():
    readme = README.read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -e . && hoap2-mjx sweep" in readme
    assert "python -m pytest -q tests" in readme and "python -m pytest -q tests" in ci


def test_readme_is_an_entrance_that_links_the_docs():
    readme = README.read_text()
    assert len(readme.splitlines()) <= 200
    for name in MOVED:
        assert f"(docs/{name})" in readme, name


def test_config_reference_in_docs_is_up_to_date():
    committed = (ROOT / "docs" / "config_reference.md").read_text(encoding="utf-8")
    assert committed == config_reference.config_reference_markdown(), \
        "docs/config_reference.md is stale: run `python -m hoap2_mjx.config.reference > docs/config_reference.md`"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_relative_links_resolve(doc):
    text = doc.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    missing = [t for t in targets if "://" not in t and not (doc.parent / t).exists()]
    assert not missing, f"{doc.name}: links to missing files {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_user_docs_do_not_name_issues_or_sessions(doc):
    text = doc.read_text(encoding="utf-8")
    hits = re.findall(r"(?i)\bissue[- ]?#?\d+|\bsince issue\b|\bthis session\b|earlier versions of this", text)
    assert not hits, f"{doc.name} speaks of the project's history ({hits}); that goes in CHANGELOG.md"
