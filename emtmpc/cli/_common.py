"""Helpers shared by the CLI modules: JSON output and tables."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import typer


def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o: Any) -> Any:
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def dumps(obj: Any) -> str:
    return json.dumps(_clean(json.loads(json.dumps(obj, default=_default))), indent=2, allow_nan=False)


def echo_json(obj: Any) -> None:
    typer.echo(dumps(obj))


def prepare_out(out, default):
    """The output folder: ``default`` (created with its parents) when ``out`` is None, else
    ``out`` itself, created if missing but never its parents (a typo must not create folders
    elsewhere). A ConfigError when ``out`` is a file or its parent does not exist."""
    from pathlib import Path

    from emtmpc.errors import ConfigError

    if out is None:
        path = Path(default)
        path.mkdir(parents=True, exist_ok=True)
        return path
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {path}: exists and is not a folder")
    if not path.parent.is_dir():
        raise ConfigError(f"--out {path}: parent folder {path.parent} does not exist")
    path.mkdir(exist_ok=True)
    return path
