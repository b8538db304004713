"""docs/hil.md's "Measured" section: measured by this script, with the machine and its load.

    python benchmarks/hil_measured.py --run       # measure (minutes): docs/bench_hil.json
    python benchmarks/hil_measured.py --update    # rewrite docs/hil.md's block from the JSON

What it measures, in one session (ratios are taken between runs of that session):

1. ``emt hil bench`` (authentication on): lockstep over the whole reference cycle with the MPC
   against the in-process run; real time at the given periods over the given stages, with
   deadline misses, latencies, period jitter and the SecOC cost per frame;
2. the same lockstep with ``--auth off`` (the cost of authentication as a ratio);
3. whether the authenticated lockstep run equals ``emt simulate --link dbc`` bit for bit.

The block sits between ``<!-- measured:begin -->`` and ``<!-- measured:end -->``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))
DATA = ROOT / "docs" / "bench_hil.json"
DOC = ROOT / "docs" / "hil.md"
BEGIN, END = "<!-- measured:begin -->", "<!-- measured:end -->"
CHILD = [sys.executable, "-c", "from emtmpc.cli import main; main()", "hil"]
#: metrics that are wall-clock figures, not results (as tests/test_nodes.py's TIMING)
TIMING = {"step_time_ms", "startup_ms", "controller"}


def machine() -> dict:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import can

    return {"cpu": cpu or platform.processor(), "cores": os.cpu_count(), "python": platform.python_version(),
            "python_can": can.__version__, "loadavg_1_5_15": list(os.getloadavg()),
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}


def run(stages: int, periods: tuple[float, ...]) -> dict:
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec
    from hil.bench import run_bench
    from hil.link import make_dbc_link
    from hil.process import RunOptions, run_hil

    spec = RunSpec(strategy="mpc")
    doc: dict = {"machine_before": machine(), "stages": stages, "periods_ms": list(periods)}
    doc["bench"] = run_bench(spec, child=CHILD, stages=stages, periods_ms=periods, note=print)
    off = run_hil(spec, RunOptions(clock="lockstep", auth=False), CHILD)
    doc["lockstep_auth_off"] = {"wall_s": off["hil"]["wall_s"],
                                "speed_x_realtime": off["hil"]["speed_x_realtime"]}
    on = run_hil(spec, RunOptions(clock="lockstep", auth=True), CHILD)
    ref = simulate(spec, make_link=make_dbc_link)
    a, b = on["metrics"], json.loads(json.dumps(ref.metrics))
    differ = sorted(k for k in set(a) | set(b) if k not in TIMING and a.get(k) != b.get(k))
    doc["auth_on_equals_dbc_link"] = not differ
    doc["auth_on_vs_dbc_link_differing_metrics"] = differ
    doc["fuel_g"] = {"auth_on_lockstep": a["fuel_g"], "dbc_link": b["fuel_g"]}
    doc["lockstep_auth_on_again"] = {"wall_s": on["hil"]["wall_s"],
                                     "speed_x_realtime": on["hil"]["speed_x_realtime"]}
    import tempfile

    from hil.faults import load_profile
    from hil.replay import replay

    with tempfile.TemporaryDirectory(prefix="emt-measured-") as tmp:
        log = Path(tmp) / "faults.blf"
        fl = run_hil(spec, RunOptions(clock="lockstep", faults="every-class", log_path=log), CHILD)
        rp = replay(log, spec, load_profile("every-class"))
    h = fl["hil"]
    doc["faults"] = {"wall_s": h["wall_s"], "faults": h["faults"], "faults_ok": h["faults_ok"],
                     "misses_by_reason": h["misses_by_reason"], "held": h["controller"]["held"],
                     "command": h["messages"]["EMS_Command"],
                     "replay": {k: rp[k] for k in ("commands_recorded", "commands_replayed",
                                                   "commands_equal", "identical", "complete", "auth")}}
    doc["machine_after"] = machine()
    return doc


def _f(x, fmt=".2f") -> str:
    return "–" if x is None else format(x, fmt)


def render(doc: dict) -> str:
    b, mb, ma = doc["bench"], doc["machine_before"], doc["machine_after"]
    lk = b["lockstep"]
    cost = lk["auth"]["cost_us"]
    rows = [
        f"Machine: {mb['cpu']}, {mb['cores']} cores shared with other work; load average "
        f"(1/5/15 min) {', '.join(f'{x:.1f}' for x in mb['loadavg_1_5_15'])} before and "
        f"{', '.join(f'{x:.1f}' for x in ma['loadavg_1_5_15'])} after; {mb['date_utc']} UTC; Python "
        f"{mb['python']}, python-can {mb['python_can']}, transport `remote`, both nodes as OS processes, "
        f"MPC with the predicted preview, authentication on unless said. Written by "
        f"`python benchmarks/hil_measured.py` (data: `docs/bench_hil.json`); figures move by tens of "
        f"per cent between runs on a shared machine, ratios are taken in the same session.",
        "",
        "| | figure |",
        "|---|---|",
        f"| lockstep, {lk['n_stages']} stages | {lk['wall_s']:.1f} s = **{lk['speed_x_realtime']:.0f}× real "
        f"time** (target ≥ 200×); in-process `simulate` of the same spec: {lk['inprocess_wall_s']:.1f} s "
        f"(warm caches; CAN / in-process = {lk['can_over_inprocess']:.2f}); again later: "
        f"{doc['lockstep_auth_on_again']['speed_x_realtime']:.0f}× |",
        f"| lockstep, `--auth off` | {doc['lockstep_auth_off']['wall_s']:.1f} s = "
        f"{doc['lockstep_auth_off']['speed_x_realtime']:.0f}× real time (auth on / off wall time: "
        f"{lk['wall_s'] / doc['lockstep_auth_off']['wall_s']:.2f}) |",
        "| authenticated lockstep = `--link dbc` | "
        + ("bit-identical (every metric but the wall-clock ones)" if doc["auth_on_equals_dbc_link"]
           else f"DIFFERENT: {', '.join(doc['auth_on_vs_dbc_link_differing_metrics'])}")
        + f"; fuel {doc['fuel_g']['auth_on_lockstep']:.3f} g against {doc['fuel_g']['dbc_link']:.3f} g |",
    ]
    per_frame = lk["auth"].get("cost_us_per_frame")
    for what, c in (("authenticator", cost), ("frame", per_frame)):
        if not c:
            continue
        rows.append(
            f"| SecOC per {what}, p99 (median) | plant signs {_f(c['plant_sign']['p99'], '.1f')} µs "
            f"({_f(c['plant_sign']['median'], '.1f')}), verifies {_f(c['plant_verify']['p99'], '.1f')} µs "
            f"({_f(c['plant_verify']['median'], '.1f')}); controller signs "
            f"{_f(c['controller_sign']['p99'], '.1f')} µs "
            f"({_f(c['controller_sign']['median'], '.1f')}), verifies {_f(c['controller_verify']['p99'], '.1f')} µs "
            f"({_f(c['controller_verify']['median'], '.1f')}) |")
    cpu = lk.get("cpu_s")
    if cpu and cpu.get("plant") is not None:
        n = lk["n_stages"]
        rows.append(f"| CPU time per lockstep stage | plant process {cpu['plant'] / n * 1e3:.2f} ms (its hub "
                    f"threads included), controller process {cpu['controller'] / n * 1e3:.2f} ms (its MPC "
                    f"included) |")
    for r in b["realtime"]:
        if "failed" in r:
            rows.append(f"| real time {r['period_ms']:g} ms, {r['n_stages']} stages | failed: {r['failed']} |")
            continue
        t, j = r["timing_ms"], r["jitter_ms"]
        rows.append(
            f"| real time {r['period_ms']:g} ms, {r['n_stages']} stages | **{r['deadline_misses']} misses**; "
            f"controller step median {_f(t['controller_step']['median'])} / p99 {_f(t['controller_step']['p99'])} / "
            f"max {_f(t['controller_step']['max'])} ms; strategy step median {_f(t['strategy_step']['median'])} ms; "
            f"transport round trip median {_f(t['transport_rtt']['median'], '.3f')} ms; period jitter p50 "
            f"{_f(j['median'], '.3f')} / p99 {_f(j['p99'], '.3f')} / max {_f(j['max'], '.3f')} ms |")
    zero = b["smallest_period_zero_misses_ms"]
    rows.append("| smallest period tested with zero misses | "
                + (f"**{zero:g} ms** |" if zero is not None else "none of those tested |"))
    f = doc["faults"]
    classes = ", ".join(f"{k} {v['detected']}/{v['injected']}" for k, v in f["faults"].items())
    rp, cmd = f["replay"], f["command"]
    rows += ["", f"`emt hil run --faults every-class --log faults.blf` (lockstep, whole cycle, "
             f"authenticated): {f['wall_s']:.1f} s; detected/injected per class: {classes} "
             f"(`faults_ok` {str(f['faults_ok']).lower()}); the plant's own policy on "
             f"{sum(f['misses_by_reason'].values())} stages ({f['misses_by_reason']}), {f['held']} held "
             f"commands; `EMS_Command` {cmd['sent']} on the bus, {cmd['received']} received. "
             f"`emt hil replay faults.blf --faults every-class`: {rp['commands_equal']} of "
             f"{rp['commands_recorded']} recorded commands reproduced "
             f"({'identical' if rp['identical'] else 'DIFFERENT'}, log "
             f"{'complete' if rp['complete'] else 'INCOMPLETE'}, authenticators {rp['auth']})."]
    return "\n".join(rows)


def update() -> None:
    from emtmpc.io import write_atomic

    doc = json.loads(DATA.read_text())
    text = DOC.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC}: no {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    write_atomic(DOC, head + BEGIN + "\n" + render(doc) + "\n" + END + tail)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true")
    ap.add_argument("--update", action="store_true")
    ap.add_argument("--stages", type=int, default=1485, help="real-time stages per period (1485: the whole cycle)")
    ap.add_argument("--periods", default="50,20,10")
    args = ap.parse_args()
    if args.run:
        doc = run(args.stages, tuple(float(p) for p in args.periods.split(",")))
        from emtmpc.io import write_atomic

        write_atomic(DATA, json.dumps(doc, indent=1) + "\n")
    if args.update or args.run:
        update()


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "hil_measured")
