"""Where a result came from: package version, source commit, spec hash, creation time."""

from __future__ import annotations

import datetime as _dt
import subprocess
from pathlib import Path
from typing import Any


def _installed_from() -> Path | None:
    """The local folder pip installed the package from (``pip install .`` from a clone records
    it in the distribution's ``direct_url.json``, PEP 610), if any."""
    import json
    from importlib.metadata import PackageNotFoundError, distribution
    from urllib.parse import unquote, urlparse

    try:
        text = distribution("emtmpc").read_text("direct_url.json")
    except (PackageNotFoundError, OSError):
        return None
    try:
        url = urlparse(json.loads(text or "{}").get("url", ""))
    except (ValueError, AttributeError):
        return None
    if url.scheme != "file":
        return None
    path = Path(unquote(url.path))
    return path if (path / ".git").exists() else None


def git_commit() -> str | None:
    """The commit of the source tree the package runs from, or, for a package pip installed from
    a local clone (``pip install .``), of that clone (None otherwise, e.g. a wheel from an
    index); ``+dirty`` when the tree has uncommitted changes."""
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        source = _installed_from()
        if source is None:
            return None
        root = source
    # safe.directory: a clone owned by another user (a container, a shared checkout) is still
    # the source tree this package runs from; git would otherwise refuse to read it
    git = ["git", "-c", f"safe.directory={root}", "-C", str(root)]
    try:
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def provenance(spec_hash: str | None = None) -> dict[str, Any]:
    from emtmpc import __version__

    return {"version": __version__, "commit": git_commit(), "spec_hash": spec_hash,
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}


def display_path(path: str | Path | None) -> str | None:
    """A path as a user would name it: the shipped name for shipped files (``reference``),
    else relative to the working folder when below it, else as given."""
    if path is None:
        return None
    from emtmpc.resources import configs_dir

    p = Path(path).resolve()
    try:
        rel = p.relative_to(configs_dir().resolve())
        return str(rel.with_suffix("")) if rel.parts else p.stem
    except ValueError:
        pass
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
