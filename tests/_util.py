"""Helpers shared by several test modules (not fixtures: plain functions)."""

from __future__ import annotations

from pathlib import Path

from emtmpc.resources import resolve


def short_cycle(folder: Path, seconds: int) -> Path:
    """The first ``seconds`` stages of the shipped reference cycle, written as a CSV in ``folder``
    (a short run with the real cycle's demand: speed, resistance, grade, electric load)."""
    lines = resolve("cycles", "reference").read_text().splitlines()
    path = Path(folder) / f"ref{seconds}.csv"
    path.write_text("\n".join(lines[: seconds + 2]) + "\n")
    return path
