"""`emt bench dp|mpc|ekf`: timed runs printing figures (never timed unit tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import typer

from emtmpc.cli._common import ProgressReporter, check_out_file, echo_json, echo_wrapped, print_table
from emtmpc.errors import EmtError

bench_app = typer.Typer(help="Benchmarks: wall time, throughput, latency, memory.", no_args_is_help=True)


def _subprocess_json(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise EmtError(f"benchmark {' '.join(args)} failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


@bench_app.command("dp")
def bench_dp(
    cycle: str = typer.Option("reference", "--cycle", help="Shipped cycle name or CSV path."),
    repeats: int = typer.Option(3, "--repeats", help="Timed solves per grid (best is reported)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON on stdout."),
) -> None:
    """DP wall time, evaluations per second, peak memory.

    Two grids, 1001 and 2001 SOC points, each solved in its own process so that its peak
    resident memory is its own.
    """
    grids = (1001, 2001)
    runs = []
    with ProgressReporter(step_pct=50) as bar:
        done = bar.task("bench dp [grids]", len(grids))
        for i, n in enumerate(grids):
            bar.note(f"bench dp: {n} SOC points, {repeats + 1} solves in a subprocess")
            runs.append(_subprocess_json(["-m", "dp_offline.bench", "--cycle", cycle,
                                          "--soc-grid", str(n), "--repeats", str(repeats)]))
            done(i + 1, len(grids))
    doc = {"benchmark": "dp", "runs": runs}
    if as_json:
        echo_json(doc)
        return
    for r in runs:
        echo_wrapped(f"SOC {r['soc_points']:5d} x {r['decisions']} decisions x {r['n_stages']} stages: "
                   f"solve {r['solve_s']:.3f} s (+ build {r['build_s']:.3f} s), "
                   f"{r['pairs_per_s']:.3g} pairs/s, peak RSS {r['peak_rss_mib']:.0f} MiB")


@bench_app.command("mpc")
def bench_mpc(
    cycle: str = typer.Option("reference", "--cycle"),
    horizons: str = typer.Option("20,50", "--horizons", help="Comma-separated horizons [steps]."),
    preview: str = typer.Option("predicted", "--preview", help="predicted (causal, default) or perfect."),
    terminal: str = typer.Option("none", "--terminal",
                                 help="none (default: no training), causal (trains three DPs first), oracle, or priced "
                                      "(the shipped MPC under the fuel objective: its DP shape and "
                                      "price tuning first, minutes unless cached)."),
    repeats: int = typer.Option(1, "--repeats", help="Identical runs per horizon; the median-p99 run is reported."),
    solvers: str = typer.Option("", "--solvers",
                                help="Compare QP solvers on captured closed-loop QPs, "
                                     "e.g. chain,osqp,daqp,piqp,clarabel "
                                     "(takes minutes)."),
    other_cycle: str = typer.Option("us06_tracked", "--other-cycle", help="Second cycle of the solver comparison."),
    plot: Path | None = typer.Option(None, "--plot",
                                        help="Also write the latency histogram and CDF (PNG) to this file."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """MPC per-step latency (linearisation included) over a whole cycle per horizon, the same QPs
    re-solved by plain cvxpy problem.solve() in the same run, and optionally the QP solvers
    compared on the QPs of whole closed-loop runs."""
    from emtmpc.bench_mpc import SOLVERS
    from emtmpc.bench_mpc import bench_mpc as run

    try:
        hs = [int(h) for h in horizons.split(",") if h.strip()]
    except ValueError:
        raise EmtError(f"--horizons {horizons!r}: expected comma-separated integers such as 20,50") from None
    if not hs or any(not 1 <= h <= 500 for h in hs):
        raise EmtError(f"--horizons {horizons!r}: each horizon must be in 1..500")
    if preview not in ("predicted", "perfect") or terminal not in ("none", "causal", "oracle", "priced"):
        raise EmtError(f"--preview {preview!r} / --terminal {terminal!r}: allowed predicted|perfect, "
                       "none|causal|oracle|priced")
    if not 1 <= repeats <= 20:
        raise EmtError(f"--repeats {repeats}: allowed 1..20")
    names = [s.strip() for s in solvers.split(",") if s.strip()]
    unknown = [s for s in names if s not in SOLVERS]
    if unknown:
        raise EmtError(f"--solvers {solvers!r}: unknown {', '.join(unknown)}; allowed {', '.join(SOLVERS)}")

    if plot is not None:
        check_out_file("--plot", plot)       # before the minutes of measurement

    def progress(msg: str) -> None:
        print(f"emt bench mpc: {msg}", file=sys.stderr, flush=True)

    doc = run(cycle, hs, preview=preview, terminal=terminal, repeats=repeats, solvers=names,
              other_cycle=other_cycle, plot=plot, progress=progress)
    if as_json:
        echo_json(doc)
        return
    echo_wrapped(f"MPC on {doc['cycle']} ({terminal} terminal, {preview} preview, solver {doc['solver']}), "
               f"load {doc['loadavg_1min']}")
    for r in doc["runs"]:
        st, cv = r["step"], r["cvxpy_step"]
        tgt = r["target_p99_over_calibration"]
        echo_wrapped(f"H={r['horizon']:3d}: step median {st['median_ms']:.3f} ms, p99 {st['p99_ms']:.3f} ms "
                   f"({r['p99_over_calibration']:.0f}x calibration {r['calibration_us']:.2f} us"
                   + (f", target {tgt:.0f}x: {'met' if r['target_met'] else 'missed'}" if tgt else "")
                   + f"), max {st['max_ms']:.3f} ms, cpu p99 {r['step_cpu']['p99_ms']:.3f} ms | set-up (step 0) "
                   f"{r['setup_ms']:.1f} ms | cvxpy step median {cv['median_ms']:.3f} ms, p99 {cv['p99_ms']:.3f} ms | "
                   f"ratio {r['ratio_cvxpy_over_direct_median']:.1f}x median, "
                   f"{r['ratio_cvxpy_over_direct_p99']:.1f}x p99 | failures {sum(r['failures'].values())}")
        if not r["calibration_steady"]:
            echo_wrapped(f"H={r['horizon']:3d}: the calibration took {r['calibration_us']:.2f} us before the run "
                         f"and {r['calibration_after_us']:.2f} us after it: the machine changed speed, "
                         f"so this ratio is not comparable with other runs'")
    if doc.get("plot"):
        typer.echo(f"latency histogram and CDF: {doc['plot']}")
    cmp_ = doc.get("solver_comparison")
    if cmp_:
        echo_wrapped(f"solvers on {', '.join(cmp_['sets'])}; reference {cmp_['reference']}")
        def fmt(v) -> str:
            return "-" if v is None else f"{v:.1e}"

        print_table(["solver", "median ms", "p99 ms", "max ms", "cpu p99 ms", "failures", "|dobj| max",
                     "|du0| max"],
                    [[name, f"{s['median_ms']:.3f}", f"{s['p99_ms']:.3f}", f"{s['max_ms']:.3f}",
                      f"{s['cpu_p99_ms']:.3f}", str(s["failures"]), fmt(s["objective_rel_diff_max"]),
                      fmt(s["u0_diff_permille_max"])] for name, s in cmp_["solvers"].items()])
        typer.echo(f"best p99 among the never-failing: {cmp_['best_p99_never_failing']}")


@bench_app.command("ekf")
def bench_ekf(
    steps: int = typer.Option(20000, "--steps", help="Timed filter steps (>= 10000)."),
    ukf: bool = typer.Option(False, "--ukf", help="Also time the UKF (2000 steps)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON on stdout."),
) -> None:
    """One EKF update (predict + update): median and p99 in microseconds."""
    from emtmpc.bench_ekf import bench_ekf as run

    doc = run(steps, generic=True, ukf=ukf)
    if as_json:
        echo_json(doc)
        return
    g = doc.get("filterpy_generic_update", {})
    echo_wrapped(f"EKF step: median {doc['median_us']:.1f} us, p99 {doc['p99_us']:.1f} us "
               f"(target {doc['target_us']:.0f} us: {'met' if doc['target_met'] else 'missed'}); "
               f"filterpy generic update: median {g.get('median_us', float('nan')):.1f} us; load {doc['loadavg_1min']}")


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
