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


def rule_fallback(ctx):
    """The rule-based fallback an MPC built directly on a context needs (the controller node
    passes its own; see emtmpc.control.mpc.MPCController)."""
    from emtmpc.control.rule import RuleController, load_rule_config

    return RuleController(ctx.model, load_rule_config(), source="fallback-rule")
