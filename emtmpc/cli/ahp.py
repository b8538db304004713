"""`emt ahp`: priority vectors, lambda_max, CI and CR of the AHP judgment matrices (paper §4)."""

from __future__ import annotations

from typing import Any

import numpy as np
import typer

from emtmpc.ahp import CR_LIMIT, METHODS, AHPConfig, AHPResult, analyse, load_ahp
from emtmpc.cli._common import echo_json
from emtmpc.errors import AHPError


def _entry(res: AHPResult, cfg: AHPConfig | None, pattern: str | None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "method": res.method,
        "weights": res.weights.tolist(),
        "lambda_max": res.lambda_max,
        "ci": res.ci,
        "cr": res.cr,
        "consistent": res.consistent,
    }
    if cfg is None or pattern is None:
        return out
    if pattern in cfg.reported:
        rep = np.asarray(cfg.reported[pattern], dtype=float)
        out["reported_weights"] = rep.tolist()
        out["weight_diff"] = (res.weights - rep).tolist()
    fig = cfg.paper_figures.get(pattern)  # type: ignore[call-overload]
    if fig is not None:
        if fig.lambda_max is not None:
            out["reported_lambda_max"] = fig.lambda_max
        if fig.eigenvector is not None:
            out["reported_eigenvector"] = fig.eigenvector
    return out


def _print_table(results: dict[str, dict[str, Any]], labels: list[str], caption: str) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    table = Table(title="AHP priority vectors", box=box.SIMPLE_HEAD, pad_edge=False,
                  collapse_padding=True)
    table.add_column("pattern")
    table.add_column("weights")
    for col in [*labels, "λ_max", "CI", "CR", f"CR<{CR_LIMIT}"]:
        table.add_column(col, justify="right")

    def cells(xs: list[float], signed: bool = False) -> list[str]:
        return [f"{x:+.3f}" if signed else f"{x:.3f}" for x in xs]

    blank = ["", "", "", ""]
    for name, e in results.items():
        rows = [[name, e["method"], *cells(e["weights"]), f"{e['lambda_max']:.4f}",
                 f"{e['ci']:.4f}", f"{e['cr']:.4f}", "pass" if e["consistent"] else "FAIL"]]
        if "reported_weights" in e:
            rows.append(["", "eq (15)", *cells(e["reported_weights"]), *blank])
            rows.append(["", "diff", *cells(e["weight_diff"], signed=True), *blank])
        if "reported_eigenvector" in e:
            lam = e.get("reported_lambda_max")
            rows.append(["", "§4.2.3", *cells(e["reported_eigenvector"]),
                         "" if lam is None else f"{lam:.2f}", "", "", ""])
        for k, row in enumerate(rows):
            table.add_row(*row, end_section=k == len(rows) - 1)
    console = Console()
    console.print(table)
    console.print(caption, highlight=False)       # wrapped to the console's width


def ahp_command(
    config: str = typer.Option("paper", "--config", "-c",
                               help="AHP preset: a shipped name (paper) or a TOML file."),
    method: str | None = typer.Option(
        None, "--method", "-m", help=f"Priority method: {', '.join(METHODS)} "
                                     "(default: the config's, 'sum' for paper)."),
    matrix: str | None = typer.Option(
        None, "--matrix", help='Analyse only this matrix, e.g. "1,1/5,1/9;5,1,1/7;9,7,1".'),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """AHP weights, lambda_max, CI and CR of each judgment matrix.

    The random index RI is the paper's Table 2; CR < 0.1 counts as consistent.
    """
    if method is not None and method not in METHODS:
        raise AHPError(f"--method {method!r} is not one of {', '.join(METHODS)}")
    results: dict[str, dict[str, Any]] = {}
    if matrix is not None:
        res = analyse(matrix, method or "sum", where="--matrix")
        results["matrix"] = _entry(res, None, None)
        labels = [f"w{i + 1}" for i in range(res.n)]
        caption = "RI from the paper's Table 2"
    else:
        cfg = load_ahp(config, enforce_consistency=False)
        for pattern in cfg.matrix:
            results[pattern] = _entry(cfg.analyse(pattern, method), cfg, pattern)
        if not results:
            raise AHPError(f"ahp config {config!r} has no [matrix] section to analyse")
        labels = [c.split()[0] for c in cfg.criteria]
        caption = ("criteria: " + ", ".join(cfg.criteria) + "\nRI from the paper's Table 2; "
                   "eq (15) = reported weights;\n§4.2.3 = printed eigenvector and λ_max; "
                   f"controllers use source = {cfg.source!r}"
                   + ("" if cfg.source == "reported" else f" (method {cfg.method!r})"))
    if as_json:
        echo_json(results)
    else:
        _print_table(results, labels, caption)


def register(app: typer.Typer) -> None:
    app.command("ahp")(ahp_command)
