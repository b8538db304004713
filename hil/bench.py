"""``emt hil bench``: the timing figures of the CAN HIL.

1. Lockstep over the whole cycle (default: the reference cycle): wall time, as a multiple of
   real time, and against the same spec's in-process ``simulate`` measured in the same run
   (the ratio is the CAN layer's overhead; the absolute figures depend on the machine's load).
2. Real time at each period over the first ``stages`` stages: deadline misses, the
   controller's step latency (median, p99, max), its processing time (status set complete ->
   reply sent), the status-to-command time seen by the plant and the transport round trip
   (that minus the controller's processing), and the period jitter: the plant's actual stage
   start (status set sent) against its schedule (the slot's start), p50 / p99 / max.
   With authentication on (the default), each run also reports the SecOC cost per
   authenticator and per frame it covers, and each node process's CPU time.
3. The smallest period tested with zero misses, and a latency histogram (PNG).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from emtmpc.errors import CANError
from hil.process import ControllerLost, RunOptions, run_hil

if TYPE_CHECKING:
    from emtmpc.sim.spec import RunSpec

log = logging.getLogger(__name__)


def truncated_cycle(spec: RunSpec, stages: int, folder: Path) -> Path:
    """The first ``stages`` stages of the spec's cycle, as a cycle CSV in ``folder``."""
    from emtmpc.resources import resolve

    src = resolve("cycles", spec.cycle)
    lines = src.read_text().splitlines()
    header, rows = lines[0], [ln for ln in lines[1:] if ln.strip()]
    if len(rows) < stages + 1:
        raise CANError(f"bench: cycle {spec.cycle} has {len(rows) - 1} stages, fewer than "
                       f"--stages {stages}")
    out = folder / f"{src.stem}-first{stages}.csv"
    out.write_text("\n".join([header, *rows[:stages + 1]]) + "\n")
    return out


def run_bench(spec: RunSpec, *, child: list[str], stages: int = 1200,
              periods_ms: tuple[float, ...] = (100.0, 50.0, 20.0), transport: str = "remote",
              png: Path | None = None, note: Callable[[str], None] = log.info,
              auth: bool = True) -> dict[str, Any]:
    from emtmpc.sim.loop import simulate

    with tempfile.TemporaryDirectory(prefix="emt-bench-") as tmp:   # refused before any work
        truncated_cycle(spec, stages, Path(tmp))
    out: dict[str, Any] = {"strategy": spec.label, "cycle": spec.cycle, "transport": transport,
                           "auth": "on" if auth else "off"}
    note(f"in-process simulate of {spec.label} on {spec.cycle} (reference time; a first run "
         f"untimed, so that one-off costs such as building cached cost-to-go tables are not counted)")
    simulate(spec)
    t0 = time.perf_counter()
    ref = simulate(spec)
    inproc_s = time.perf_counter() - t0
    note("lockstep over CAN, whole cycle")
    lock = run_hil(spec, RunOptions(transport=transport, clock="lockstep", auth=auth), child)
    h = lock["hil"]
    out["lockstep"] = {
        "n_stages": lock["metrics"]["n_stages"], "cycle_s": lock["metrics"]["duration_s"],
        "wall_s": h["wall_s"], "speed_x_realtime": h["speed_x_realtime"],
        "inprocess_wall_s": inproc_s,
        "can_over_inprocess": h["wall_s"] / inproc_s if inproc_s > 0 else None,
        "fuel_g": lock["metrics"]["fuel_g"], "inprocess_fuel_g": ref.metrics["fuel_g"],
        "deadline_misses": h["deadline_misses"], "timing_ms": h["timing_ms"],
        "auth": h["auth"], "cpu_s": h.get("cpu_s"),
    }
    runs: list[dict[str, Any]] = []
    samples: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory(prefix="emt-bench-") as tmp:
        cyc = truncated_cycle(spec, stages, Path(tmp))
        rt_spec = spec.replace(cycle=str(cyc))
        for period in sorted(periods_ms, reverse=True):
            note(f"real time, period {period:g} ms, {stages} stages")
            keep = Path(tmp) / f"p{period:g}"
            keep.mkdir()
            try:
                doc = run_hil(rt_spec, RunOptions(transport=transport, clock="realtime",
                                                  period_ms=period, auth=auth), child, keep=keep)
            except ControllerLost as exc:      # a figure of the bench, not its end
                note(f"period {period:g} ms: {exc}")
                runs.append({"period_ms": period, "n_stages": stages, "deadline_misses": None,
                             "failed": str(exc)})
                continue
            h = doc["hil"]
            runs.append({"period_ms": period, "n_stages": doc["metrics"]["n_stages"],
                         "deadline_misses": h["deadline_misses"],
                         "misses_by_reason": h["misses_by_reason"],
                         "timing_ms": h["timing_ms"], "wall_s": h["wall_s"],
                         # the plant's actual stage start against its schedule (slot start)
                         "jitter_ms": h["jitter_ms"], "auth": h["auth"], "cpu_s": h.get("cpu_s")})
            if not samples:
                samples = _samples(keep)
    out["realtime"] = runs
    zero = [float(r["period_ms"]) for r in runs if r.get("deadline_misses") == 0]
    out["smallest_period_zero_misses_ms"] = min(zero) if zero else None
    if png is not None and samples:
        out["histogram_png"] = str(latency_histogram(samples, png, float(runs[0]["period_ms"])))
    return out


def _samples(folder: Path) -> dict[str, np.ndarray]:
    """Per-stage latencies [ms] of one run from the processes' reports."""
    import json

    plant = json.loads((folder / "plant.json").read_text())["plant"]
    ctrl = json.loads((folder / "controller.json").read_text())["timing"]
    proc = dict(zip(ctrl["stage"], ctrl["processing_s"]))
    rtt = plant["rtt_s"]
    s2c = np.array([r for r in rtt if r is not None]) * 1e3
    trans = np.array([r - proc[k] for k, r in enumerate(rtt) if r is not None and k in proc]) * 1e3
    step = np.array(ctrl["processing_s"]) * 1e3
    return {"controller step": step, "status to command": s2c, "transport round trip": trans}


def latency_histogram(samples: dict[str, np.ndarray], path: Path, period_ms: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    finite = [v[np.isfinite(v) & (v > 0)] for v in samples.values()]
    lo = max(min(float(v.min()) for v in finite if v.size), 1e-3)
    hi = max(float(v.max()) for v in finite if v.size)
    bins = list(np.geomspace(lo, hi * 1.01, 60))
    for (name, _), v in zip(samples.items(), finite):
        ax.hist(v, bins=bins, histtype="step", linewidth=1.5,
                label=f"{name} (median {np.median(v):.2f} ms, p99 {np.percentile(v, 99):.2f} ms)")
    ax.axvline(period_ms, color="k", linestyle="--", linewidth=1, label=f"period {period_ms:g} ms")
    ax.set_xscale("log")
    ax.set_xlabel("latency [ms]")
    ax.set_ylabel("stages")
    ax.set_title("CAN HIL latency per stage (real-time clock)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
