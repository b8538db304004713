"""Provenance names the commit also for a package pip installed from a clone (issue 21)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

from emtmpc import provenance

ROOT = Path(__file__).resolve().parent.parent


class _Dist:
    def __init__(self, url: str) -> None:
        self.url = url

    def read_text(self, name: str) -> str | None:
        return json.dumps({"url": self.url, "dir_info": {}}) if name == "direct_url.json" else None


def test_installed_from_a_clone_gives_the_clones_commit(monkeypatch, tmp_path):
    if not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout")
    import importlib.metadata

    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: _Dist(ROOT.as_uri()))
    assert provenance._installed_from() == ROOT
    # as if the package ran from site-packages: its own folder is no checkout
    monkeypatch.setattr(provenance, "__file__", str(tmp_path / "site" / "emtmpc" / "provenance.py"))
    commit = provenance.git_commit()
    assert commit is not None and re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", commit)
    assert commit.split("+")[0] == head


def test_installed_from_an_index_has_no_commit(monkeypatch, tmp_path):
    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "distribution",
                        lambda name: _Dist("https://files.example/emtmpc-0.1.0.whl"))
    monkeypatch.setattr(provenance, "__file__", str(tmp_path / "site" / "emtmpc" / "provenance.py"))
    assert provenance.git_commit() is None
