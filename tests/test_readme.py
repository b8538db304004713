"""The README tells the truth: its results block is what benchmarks/readme_results.py renders
from the committed measurements, and every link points at a file in the repository."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("readme_results", ROOT / "benchmarks" / "readme_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_results_block_is_the_scripts_output():
    mod = _script()
    doc = json.loads(mod.DATA.read_text())
    assert mod.readme_block((ROOT / "README.md").read_text()) == mod.render(doc)


def test_links_point_into_the_repository():
    text = (ROOT / "README.md").read_text()
    assert "shared/" not in text and "DESIGN.md" not in text
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        assert (ROOT / target).exists(), target


def test_no_placeholder_left():
    text = (ROOT / "README.md").read_text()
    assert not re.search(r"\b[A-Z]+_(TIMES|TIME|SECTION|NOTES)\b", text)
