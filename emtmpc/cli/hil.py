"""``emt hil ...``: CAN hardware-in-the-loop (docs/hil.md).

* ``run``: bus and both nodes as OS processes, stopped cleanly at the end, on Ctrl-C, on
  SIGTERM and when either side dies; the metrics of ``emt simulate`` plus the HIL figures.
* ``plant`` / ``controller``: one node each, on python-can's own bus arguments (``--interface``,
  ``--channel``, ``--bus-kwargs``), so that any python-can node can stand in for either side.
* ``replay``: a log's PLANT frames fed to a controller node.
* ``bench``: the timing figures.
* ``vm``: one command in a throwaway VM whose kernel has ``vcan0`` (``hil/vm.py``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from emtmpc.cli._common import dumps
from emtmpc.errors import ConfigError

hil_app = typer.Typer(help="CAN hardware-in-the-loop: plant and controller on a bus.",
                      no_args_is_help=True)

#: how a parent starts ``emt hil ...`` in a child process (the same interpreter and code)
CHILD = [sys.executable, "-c", "from emtmpc.cli import main; main()", "hil"]


def _note(msg: str) -> None:
    typer.echo(msg, err=True)


def _spec(spec_file: Path | None, **options: Any):
    from emtmpc.cli.compare import build_spec

    return build_spec(spec_file, **options)


def _interrupted(exc, log: Path | None = None) -> None:
    """The stop path (SIGINT/SIGTERM here or to a child; everything closed by then): one line
    with what the log holds, exit 128 + the signal (130 SIGINT, 143 SIGTERM)."""
    from hil.record import log_summary

    saved = f"; {log_summary(log)}" if log is not None and "log " not in str(exc) else ""
    _note(f"emt: stopped ({exc}); buses closed{saved}")
    raise typer.Exit(exc.exit_code)


CLOCKS = ("lockstep", "realtime")
AUTH_MODES = ("on", "off")
#: --transport of emt hil run; emt hil bench runs its nodes as processes (no virtual)
RUN_TRANSPORTS = ("remote", "socketcan", "virtual", "udp_multicast")
BENCH_TRANSPORTS = ("remote", "socketcan", "udp_multicast")


def _choice(option: str, value: str, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of ``allowed``; else one ConfigError naming the option, the value,
    the choices and the nearest one. Every command checks its choices first, before it prints
    or starts anything."""
    if value in allowed:
        return value
    import difflib

    close = difflib.get_close_matches(value, allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ConfigError(f"{option} {value!r}: choose one of {', '.join(allowed)}{hint}")


def _check_options(*, clock: str | None = None, auth: str | None = None,
                   transport: tuple[str, tuple[str, ...]] | None = None,
                   interface: str | None = None, faults: str | None = None,
                   log: Path | None = None) -> None:
    """The choice-like options of an ``emt hil`` command, all checked before any work."""
    if clock is not None:
        _choice("--clock", clock, CLOCKS)
    if auth is not None:
        _choice("--auth", auth, AUTH_MODES)
    if transport is not None:
        _choice("--transport", transport[0], transport[1])
    if interface is not None:
        from can.interfaces import VALID_INTERFACES

        _choice("--interface", interface, tuple(sorted(VALID_INTERFACES)))
    if faults:
        _profile(faults)
    if log is not None:
        from hil.record import check_log_path

        check_log_path(log)


def _key(auth: str, key_file: Path | None) -> bytes | None:
    """The SecOC key of a standalone node: from --key-file, or None with --auth off."""
    from hil.secoc import load_key

    if auth == "off":
        if key_file is not None:
            raise ConfigError("--key-file with --auth off: give one or the other")
        return None
    if auth != "on":
        raise ConfigError(f"--auth {auth!r}: choose on or off")
    if key_file is None:
        raise ConfigError("--auth on needs --key-file FILE (16 bytes, or 32 hex digits, mode 0600; "
                          "the same file for both nodes), or --auth off for the unauthenticated "
                          "protocol")
    return load_key(key_file)


class _Bar:
    """Progress on stderr, in and out of a terminal: a line every ``every`` stages."""

    def __init__(self, label: str, every: int = 100) -> None:
        self.label, self.every = label, every

    def __call__(self, k: int, n: int) -> None:
        if k == n or k % self.every == 0:
            _note(f"{self.label}: stage {k}/{n}")


def _node_report(doc: dict[str, Any], stats: Path | None, as_json: bool,
                 summary: Callable[[], str]) -> None:
    """A node's report: to ``--stats`` (for the ``hil run`` parent), as JSON on stdout with
    ``--json``, else its one summary line when nothing else was asked for."""
    from hil.process import write_json

    if stats is not None:
        write_json(stats, doc)
    if as_json:
        typer.echo(dumps(doc))
    elif stats is None:
        typer.echo(summary())


def _bus(interface: str | None, channel: str | None, bus_kwargs: list[str] | None):
    from hil.transport import BusConfig, parse_bus_kwargs

    if interface is None:
        return None
    return BusConfig(interface, channel, parse_bus_kwargs(bus_kwargs))


def _profile(faults: str | None):
    from hil.faults import load_profile

    return load_profile(faults) if faults else None


_SPEC = typer.Option(None, "--spec", help="A run spec (TOML or JSON); the options override it.")
_STRATEGY = typer.Option(None, "--strategy", help="Strategy (default mpc).")
_CYCLE = typer.Option(None, "--cycle", help="Cycle: a shipped name or a CSV path (default reference).")
_ESTIMATOR = typer.Option(None, "--estimator", help="truth (default), ekf, ukf or fused.")
_IFACE = typer.Option(None, "--interface", "-i",
                      help="python-can interface (remote, socketcan, virtual, udp_multicast).")
_CHANNEL = typer.Option(None, "--channel", "-c", help="python-can channel (ws://127.0.0.1:PORT/, vcan0, ...).")
_KWARGS = typer.Option(None, "--bus-kwargs", help="More python-can bus arguments, key=value (repeatable).")
_FAULTS = typer.Option(None, "--faults", help="Fault profile: a shipped name (every-class) or a TOML path.")
_CLOCK = typer.Option("lockstep", "--clock", help="lockstep (deterministic) or realtime.")
_PERIOD = typer.Option(100.0, "--period-ms", min=1.0, max=60000.0, help="Real-time clock: wall time per stage [ms].")
_TIMEOUT = typer.Option(1000.0, "--timeout-ms", min=10.0, max=600000.0, help="Lockstep: longest wait for a reply [ms].")
_JSON = typer.Option(False, "--json", help="Print the JSON document on stdout.")
_AUTH = typer.Option("on", "--auth", help="on: SecOC-authenticated frames (AES-128-CMAC); off: the "
                     "unauthenticated protocol (configs/can/PROTOCOL.md).")
_KEYFILE = typer.Option(None, "--key-file", help="The SecOC key: 16 bytes or 32 hex digits, mode "
                        "0600, the same for both nodes (--auth on).")


def _strategy_default(spec_file: Path | None, strategy: str | None) -> str | None:
    return strategy if strategy is not None or spec_file is not None else "mpc"


@hil_app.command("run")
def run_command(
    strategy: str | None = _STRATEGY, cycle: str | None = _CYCLE,
    estimator: str | None = _ESTIMATOR, spec_file: Path | None = _SPEC,
    transport: str = typer.Option("remote", "--transport",
        help="remote (user-space hub, default), socketcan (vcan0), virtual (one process) or "
             "udp_multicast (opt-in, see docs/hil.md)."),
    channel: str | None = typer.Option(None, "--channel",
        help="socketcan: the interface (vcan0); udp_multicast: the group."),
    clock: str = _CLOCK, period_ms: float = _PERIOD, timeout_ms: float = _TIMEOUT,
    faults: str | None = _FAULTS,
    log: Path | None = typer.Option(None, "--log", help="Log every frame (FILE.asc, FILE.blf or FILE.mf4)."),
    auth: str = typer.Option("on", "--auth", help="on: a key drawn for this run, handed to both "
                             "nodes in a 0600 file; off: the unauthenticated protocol."),
    junit: Path | None = typer.Option(None, "--junit", help="Write the run's verdicts as JUnit "
                                         "XML here (one test case per verdict)."),
    as_json: bool = _JSON,
) -> None:
    """Run a closed loop over CAN: the bus and both nodes as processes."""
    from hil.link import Interrupted
    from hil.process import ControllerLost, RunOptions, run_hil

    _check_options(clock=clock, auth=auth, transport=(transport, RUN_TRANSPORTS), faults=faults,
                   log=log)
    if junit is not None and not junit.parent.exists():
        raise ConfigError(f"--junit {junit}: folder {junit.parent} does not exist")

    spec = _spec(spec_file, strategy=_strategy_default(spec_file, strategy), cycle=cycle,
                 estimator=estimator)
    opts = RunOptions(transport=transport, channel=channel, clock=clock, period_ms=period_ms,
                      timeout_ms=timeout_ms, faults=faults, log_path=log, auth=auth == "on")
    _note(f"hil run: {spec.label} on {spec.cycle}, {transport}, {clock}"
          + (f" {period_ms:g} ms" if clock == "realtime" else "") + (f", faults {faults}" if faults else ""))
    try:
        doc = run_hil(spec, opts, CHILD, progress=_Bar("plant"))
    except Interrupted as exc:
        _interrupted(exc, log)
    except ControllerLost as exc:
        _note(f"emt: {exc}")
        raise typer.Exit(ControllerLost.exit_code) from None
    if junit is not None:
        from hil.junit import write_junit

        ref = None
        if clock == "lockstep" and not faults:
            from emtmpc.sim.loop import simulate

            ref = float(simulate(spec).metrics["fuel_g"])
        write_junit(junit, doc, ref)
    if as_json:
        typer.echo(dumps(doc))
        return
    m, h = doc["metrics"], doc["hil"]
    t = h["timing_ms"]
    typer.echo(f"{doc['strategy']} on {doc['cycle']} over {h['transport']} ({h['clock']}): "
               f"fuel {m['fuel_g']:.1f} g ({m['fuel_l']:.2f} L), SOC {m['soc_initial']:.3f} -> "
               f"{m['soc_final']:.4f}, {m['n_stages']} stages in {h['wall_s']:.1f} s "
               f"({h['speed_x_realtime']:.1f}x real time), deadline misses {h['deadline_misses']}")
    cs, rtt = t["controller_step"], t["transport_rtt"]
    if cs["n"]:
        typer.echo(f"controller step median {cs['median']:.2f} ms, p99 {cs['p99']:.2f} ms; "
                   f"transport round trip median {rtt['median']:.3f} ms")
    if faults:
        for k, v in h["faults"].items():
            typer.echo(f"  {k:16s} injected {v['injected']:4d}  detected {v['detected']:4d}")
    if h["log"]:
        typer.echo(f"log: {h['log']} ({h['log_frames']} frames)")


@hil_app.command("plant")
def plant_command(
    spec_file: Path = typer.Option(..., "--spec", help="The run spec (TOML or JSON)."),
    interface: str | None = _IFACE, channel: str | None = _CHANNEL,
    bus_kwargs: list[str] | None = _KWARGS,
    serve: str | None = typer.Option(None, "--serve",
        help="Embed the remote hub on [HOST:]PORT (0: any free port; HOST 127.0.0.1) on the "
             "virtual channel --channel."),
    allow_non_loopback: bool = typer.Option(False, "--allow-non-loopback",
        help="Let --serve listen on an address other than 127.0.0.1 (no authentication!)."),
    port_file: Path | None = typer.Option(None, "--port-file", help="Write the hub's URL here."),
    wait_clients: int = typer.Option(1, "--wait-clients", min=0,
        help="With --serve: hub clients to wait for before stage 0 (late clients miss frames)."),
    clock: str = _CLOCK, period_ms: float = _PERIOD, timeout_ms: float = _TIMEOUT,
    faults: str | None = _FAULTS,
    log: Path | None = typer.Option(None, "--log", help="Log every frame (FILE.asc, FILE.blf or FILE.mf4)."),
    start_timeout_s: float = typer.Option(600.0, "--start-timeout-s", min=1.0,
        help="Longest wait for the controller's EMS_Alive."),
    stats: Path | None = typer.Option(None, "--stats", help="Write the plant's report (JSON) here."),
    parent_pid: int | None = typer.Option(None, "--parent-pid", hidden=True),
    auth: str = _AUTH, key_file: Path | None = _KEYFILE,
    as_json: bool = _JSON,
) -> None:
    """The plant node (vehicle side) on a CAN bus. Exit 4 if the controller went silent and
    never came back (the plant's own policy ran the rest of the cycle)."""
    from emtmpc.sim.spec import RunSpec
    from hil.link import Interrupted
    from hil.process import PlantOptions, plant_main

    _check_options(clock=clock, auth=auth, interface=interface, faults=faults, log=log)
    spec = RunSpec.load(spec_file)
    key = _key(auth, key_file)
    bus = _bus(interface, channel, bus_kwargs)
    where = None
    if serve is not None:
        host, _, port = serve.rpartition(":")
        try:
            where = (host or "127.0.0.1", int(port))
        except ValueError:
            raise ConfigError(f"--serve {serve!r}: expected [HOST:]PORT") from None
        if bus is not None and bus.interface != "virtual":
            raise ConfigError("--serve bridges a virtual channel: use --interface virtual (or none)")
    elif bus is None:
        raise ConfigError("give --interface/--channel, or --serve PORT to embed the hub")
    opts = PlantOptions(bus=bus, serve=where, allow_non_loopback=allow_non_loopback, clock=clock,
                        period_ms=period_ms, timeout_ms=timeout_ms, faults=_profile(faults),
                        log_path=log, start_timeout_s=start_timeout_s, min_clients=wait_clients,
                        port_file=port_file, parent_pid=parent_pid, key=key)
    try:
        doc = plant_main(spec, opts, progress=_Bar("plant"),
                         on_hub=lambda hub: _note(f"hub: {hub.url}"))
    except Interrupted as exc:
        _interrupted(exc, log)
    _node_report(doc, stats, as_json, lambda: _plant_line(doc["plant"], doc["metrics"]))
    lost = doc["plant"]["controller_lost"]
    if lost is not None:
        from hil.process import ControllerLost

        _note(f"emt: the controller went silent at stage {lost['since_stage']} and never came "
              f"back: the plant ran the last {lost['stages']} stage(s) on its own policy")
        raise typer.Exit(ControllerLost.exit_code)


def _plant_line(p: dict[str, Any], m: dict[str, Any]) -> str:
    return (f"plant: {p['n_stages']} stages ({p['clock']}) in {p['wall_s']:.1f} s, fuel "
            f"{m['fuel_g']:.1f} g, deadline misses {sum(p['deadline_misses'].values())}, "
            f"faults detected {p['detected'] or 'none'}")


@hil_app.command("controller")
def controller_command(
    spec_file: Path = typer.Option(..., "--spec", help="The run spec (TOML or JSON)."),
    interface: str = typer.Option("remote", "--interface", "-i", help="python-can interface."),
    channel: str | None = _CHANNEL, bus_kwargs: list[str] | None = _KWARGS,
    faults: str | None = _FAULTS,
    idle_timeout_s: float = typer.Option(600.0, "--idle-timeout-s", min=1.0,
        help="Give up when nothing comes from the plant for this long."),
    warm: bool = typer.Option(False, "--warm-up",
        help="Real-time runs: a few steps on a made-up status before announcing the node, so "
             "its one-off costs (compiled code, solver set-up) are not paid in stage 0."),
    stats: Path | None = typer.Option(None, "--stats", help="Write the controller's report (JSON) here."),
    parent_pid: int | None = typer.Option(None, "--parent-pid", hidden=True),
    auth: str = _AUTH, key_file: Path | None = _KEYFILE,
    setup_file: Path | None = typer.Option(None, "--setup",
        help="The prepared controller setup (emt hil setup): the run's length and calibration, "
             "so this process never opens the cycle file. Without it: a strategy that needs no "
             "calibration (rule, rule-paper), with the run's length from the plant's PLANT_RunInfo."),
    as_json: bool = _JSON,
) -> None:
    """The controller node (EMS) on a CAN bus."""
    from emtmpc.sim.spec import RunSpec
    from hil.link import Interrupted
    from hil.process import ControllerOptions, controller_main

    _check_options(auth=auth, interface=interface, faults=faults)
    spec = RunSpec.load(spec_file)
    key = _key(auth, key_file)
    bus = _bus(interface, channel, bus_kwargs)
    try:
        doc = controller_main(spec, ControllerOptions(bus=bus, faults=_profile(faults),
                                                      idle_timeout_s=idle_timeout_s,
                                                      parent_pid=parent_pid, warm_up=warm,
                                                      key=key, setup_file=setup_file))
    except Interrupted as exc:
        _interrupted(exc)
    _node_report(doc, stats, as_json, lambda: (
        f"controller: run {doc['end']}; {doc['answered']} stages answered, "
        f"{doc['held']} held, {doc['restarts']} restart(s), faults detected "
        f"{doc['detected'] or 'none'}"))


@hil_app.command("setup")
def setup_command(
    spec_file: Path = typer.Option(..., "--spec", help="The run spec (TOML or JSON)."),
    out: Path = typer.Option(..., "--out", help="Write the controller setup (JSON) here."),
    as_json: bool = _JSON,
) -> None:
    """Prepare the controller's setup (calibration, run length) where the cycle is, for
    ``emt hil controller --setup FILE`` (which then never opens the cycle file)."""
    from emtmpc.sim.build import write_controller_setup
    from emtmpc.sim.spec import RunSpec

    doc = write_controller_setup(RunSpec.load(spec_file), out)
    if as_json:
        typer.echo(dumps(doc))
        return
    typer.echo(f"controller setup: {out} ({doc['n_stages']} stages; calibration "
               f"{', '.join(doc['calibration']) or 'none'}{'; oracle input' if doc['oracle'] else ''})")


@hil_app.command("replay")
def replay_command(
    log: Path = typer.Argument(..., help="A bus log of emt hil run (ASC or BLF)."),
    strategy: str | None = _STRATEGY, cycle: str | None = _CYCLE,
    estimator: str | None = _ESTIMATOR, spec_file: Path | None = _SPEC,
    faults: str | None = typer.Option(None, "--faults",
        help="The run's fault profile (re-enacts the controller's own stops and injections)."),
    key_file: Path | None = typer.Option(None, "--key-file",
        help="The run's SecOC key, to verify the log's authenticators (default: LOG.key if there)."),
    as_json: bool = _JSON,
) -> None:
    """Feed the recorded PLANT frames to a controller node and compare its commands.

    Exit 0: identical and the log complete; 1: the commands differ; 3: the log is incomplete
    (the run did not finish: no PLANT_Run finished in it)."""
    from hil.replay import replay

    _check_options(faults=faults)
    spec = _spec(spec_file, strategy=_strategy_default(spec_file, strategy), cycle=cycle,
                 estimator=estimator)
    doc = replay(log, spec, _profile(faults), key_file=key_file)
    if as_json:
        typer.echo(dumps(doc))
    else:
        verdict = "identical" if doc["identical"] else "DIFFERENT"
        typer.echo(f"{doc['commands_replayed']} commands replayed against {doc['commands_recorded']} "
                   f"recorded: {verdict} ({doc['commands_equal']} equal)"
                   + ("" if doc["spec_matches_log"] else "; the spec differs from the logged run's")
                   + ("" if doc["complete"] else f"; the log is INCOMPLETE (the run "
                      f"{'was aborted' if doc['end'] == 'aborted' else 'did not finish'})")
                   + (f"; {doc['commands_beyond_log']} replayed after the log's last recorded "
                      f"command, not compared" if doc.get("commands_beyond_log") else "")
                   + f"; authenticators {doc['auth']}")
    if not doc["identical"]:
        first = doc["first_difference"]
        where = f" first at stage {first['stage']}" if first else " (their numbers differ)"
        _note(f"emt: replay: the commands differ{where}")
        raise typer.Exit(1)
    if not doc["complete"]:
        _note("emt: replay: the log is incomplete: the commands match as far as it goes")
        raise typer.Exit(3)


@hil_app.command("export")
def export_command(
    log: Path = typer.Argument(..., help="A bus log (ASC, BLF or MF4)."),
    mf4: Path = typer.Option(..., "--mf4", help="Write the decoded signals (with units) here, ASAM MDF 4."),
    key_file: Path | None = typer.Option(None, "--key-file",
        help="The run's SecOC key: export only frames that verify (default: LOG.key if there)."),
    as_json: bool = _JSON,
) -> None:
    """Decode a bus log with the DBC into signals with units, written as an MF4 measurement file."""
    from hil.export import export_mf4
    from hil.secoc import load_key

    beside = [Path(str(log) + ".key")]
    if log.name.endswith(".mf4.blf"):          # an MF4 log's crash-safe copy: the run's key
        beside.append(log.with_name(log.name[:-len(".blf")] + ".key"))
    if key_file is None:
        key_file = next((k for k in beside if k.is_file()), None)
    doc = export_mf4(log, mf4, load_key(key_file) if key_file is not None else None)
    if doc["note"]:
        _note(f"emt: {doc['note']}")
    if as_json:
        typer.echo(dumps(doc))
        return
    typer.echo(f"{doc['mf4']}: {doc['signals']} signals of {len(doc['messages'])} messages "
               f"({sum(doc['messages'].values())} frames; {doc['frames_left_out']} left out: "
               f"authenticators and frames failing their checks)")


@hil_app.command("bench")
def bench_command(
    strategy: str | None = _STRATEGY, cycle: str | None = _CYCLE,
    spec_file: Path | None = _SPEC,
    stages: int = typer.Option(1200, "--stages", min=10, help="Real-time stages per period."),
    periods: str = typer.Option("100,50,20", "--periods", help="Real-time periods to test [ms], comma-separated."),
    transport: str = typer.Option("remote", "--transport", help="remote (default), socketcan or udp_multicast."),
    auth: str = typer.Option("on", "--auth", help="on (default) or off: the runs' authentication."),
    png: Path = typer.Option(Path("hil-latency.png"), "--png", help="Latency histogram (PNG)."),
    as_json: bool = _JSON,
) -> None:
    """Timing: controller step latency, round trip, deadline misses per period, lockstep speed."""
    from hil.bench import run_bench
    from hil.link import Interrupted

    _check_options(auth=auth, transport=(transport, BENCH_TRANSPORTS))
    try:
        ps = tuple(float(p) for p in periods.split(",") if p.strip())
    except ValueError:
        raise ConfigError(f"--periods {periods!r}: expected numbers in ms, e.g. 100,50,20") from None
    if not ps or min(ps) <= 0:
        raise ConfigError(f"--periods {periods!r}: periods must be positive")
    spec = _spec(spec_file, strategy=_strategy_default(spec_file, strategy), cycle=cycle)
    try:
        doc = run_bench(spec, child=CHILD, stages=stages, periods_ms=ps, transport=transport,
                        png=png, note=_note, auth=auth == "on")
    except Interrupted as exc:
        _interrupted(exc)
    if as_json:
        typer.echo(dumps(doc))
        return
    lk = doc["lockstep"]
    typer.echo(f"lockstep: {lk['n_stages']} stages in {lk['wall_s']:.1f} s = "
               f"{lk['speed_x_realtime']:.1f}x real time ({lk['can_over_inprocess']:.2f}x the "
               f"in-process run's {lk['inprocess_wall_s']:.1f} s)")
    if lk["auth"]["mode"] == "on":
        for what, key in (("authenticator", "cost_us"), ("frame", "cost_us_per_frame")):
            c = lk["auth"][key]
            typer.echo(f"SecOC per {what} [us] p99: " + ", ".join(
                f"{k.replace('_', ' ')} {v['p99']:.1f}" for k, v in c.items() if v and v["n"]))
    for r in doc["realtime"]:
        if "failed" in r:
            typer.echo(f"period {r['period_ms']:g} ms: {r['failed']}")
            continue
        t = r["timing_ms"]
        typer.echo(f"period {r['period_ms']:g} ms: {r['deadline_misses']} misses in "
                   f"{r['n_stages']} stages; step median {t['controller_step']['median']:.2f} / p99 "
                   f"{t['controller_step']['p99']:.2f} / max {t['controller_step']['max']:.2f} ms; "
                   f"round trip median {t['transport_rtt']['median']:.3f} ms; period jitter "
                   f"p50 {r['jitter_ms']['median']:.3f} / p99 {r['jitter_ms']['p99']:.3f} / max "
                   f"{r['jitter_ms']['max']:.3f} ms")
    typer.echo(f"smallest period with zero misses: {doc['smallest_period_zero_misses_ms']} ms; "
               f"histogram {doc.get('histogram_png')}")


@hil_app.command("vm", context_settings={"allow_interspersed_args": False})
def vm_command(
    command: list[str] = typer.Argument(..., metavar="COMMAND...",
        help="The command to run in the VM (after --)."),
    kernel: Path | None = typer.Option(None, "--kernel",
        help="The kernel image (default: the newest /boot/vmlinuz-* with its modules installed)."),
    modules: Path | None = typer.Option(None, "--modules",
        help="The kernel's modules folder (default /lib/modules/VERSION)."),
    timeout_s: float = typer.Option(1800.0, "--timeout-s", min=1.0, max=86400.0,
        help="Stop the VM when the command has not finished after this long [s]."),
    force: bool = typer.Option(False, "--force", help="Boot the VM even where this host has vcan0."),
    console: bool = typer.Option(False, "--console", help="Show the guest kernel's console on stderr."),
) -> None:
    """Run COMMAND in a throwaway VM with vcan0 up (no network); exit with its exit code."""
    import subprocess

    from hil.link import Interrupted
    from hil.process import stop_on_signals
    from hil.vm import VMError, host_has_vcan, run_in_vm

    if host_has_vcan() and not force:
        _note("hil vm: this host has vcan0, the VM is not needed: running the command here "
              "(--force boots the VM anyway)")
        try:
            with stop_on_signals():
                proc = subprocess.Popen(command)
                try:
                    raise typer.Exit(proc.wait())
                finally:
                    if proc.poll() is None:
                        proc.terminate()
                        proc.wait()
        except FileNotFoundError:
            _note(f"emt: error: command {command[0]!r} not found")
            raise typer.Exit(127) from None
        except Interrupted as exc:
            _interrupted(exc)
    try:
        with stop_on_signals():
            code = run_in_vm(command, kernel=kernel, modules=modules, timeout_s=timeout_s,
                             stdout=sys.stdout.buffer, stderr=sys.stderr.buffer,
                             console=sys.stderr.buffer if console else None, note=_note)
    except Interrupted as exc:
        _interrupted(exc)
    except VMError as exc:
        if exc.exit_code == 2:
            raise
        _note(f"emt: error: {exc}")
        raise typer.Exit(exc.exit_code) from None
    raise typer.Exit(code)


def register(app: typer.Typer) -> None:
    app.add_typer(hil_app, name="hil")
