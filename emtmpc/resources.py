"""Resolution of shipped configuration names (``reference``, ``heavy_tracked``, ``paper``, ...).

Shipped files live under the top-level ``configs/`` folder, which is packaged as
``emtmpc.configs`` in the wheel. A name resolves to ``configs/<kind>/<name>.<ext>``; any
existing path works in its place.
"""

from __future__ import annotations

import hashlib
from importlib import resources
from pathlib import Path

from emtmpc.errors import ConfigError

_EXT = {"vehicle": ".toml", "cycles": ".csv", "ahp": ".toml", "controllers": ".toml",
        "patterns": ".toml", "estimator": ".toml", "can": ".dbc", "hil": ".toml",
        "robustness": ".toml"}


def configs_dir() -> Path:
    """The folder holding the shipped configuration files."""
    try:
        root = resources.files("emtmpc.configs")
        path = Path(str(root))
        if path.is_dir() and (path / "vehicle").is_dir():
            return path
    except ModuleNotFoundError:
        pass
    here = Path(__file__).resolve().parent.parent / "configs"
    if here.is_dir():
        return here
    raise ConfigError("shipped configs not found: neither package 'emtmpc.configs' nor ./configs exists")


def shipped_names(kind: str) -> list[str]:
    folder = configs_dir() / kind
    ext = _EXT[kind]
    return sorted(p.stem for p in folder.glob(f"*{ext}")) if folder.is_dir() else []


def resolve(kind: str, name_or_path: str | Path) -> Path:
    """Return the file for a shipped name of ``kind`` or an existing path."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    ext = _EXT.get(kind, "")
    candidate = configs_dir() / kind / f"{p.name}{'' if p.suffix else ext}"
    if candidate.is_file():
        return candidate
    import difflib

    shipped = shipped_names(kind)
    close = difflib.get_close_matches(p.name, shipped, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    names = ", ".join(shipped) or "none"
    raise ConfigError(f"{kind} '{name_or_path}': no such file and no shipped {kind} of that name"
                      f"{hint} (shipped: {names})")


def file_hash(path: Path) -> str:
    """SHA-256 of a file's bytes (used for artifact metadata)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
