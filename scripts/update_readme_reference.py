"""Regenerate the config reference inside README.md (between the config-reference markers)."""
import re
import sys
from pathlib import Path

from hoap2_mjx.config.reference import config_reference_markdown

START, END = "<!-- config-reference:start -->", "<!-- config-reference:end -->"


def render(readme: str) -> str:
    body = config_reference_markdown().strip()
    return re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: f"{START}\n{body}\n{END}", readme,
                  flags=re.S)


if __name__ == "__main__":
    p = Path(sys.argv[1] if len(sys.argv) > 1 else "README.md")
    p.write_text(render(p.read_text()))
