"""The sweep spec: a base :class:`~emtmpc.sim.spec.RunSpec`, cycles, strategies and parameter axes.

A sweep spec (TOML) expands into a list of runs, each one RunSpec::

    name = "battery"                       # label (default: the file's stem)
    cycles = ["reference", "udds_tracked"]
    strategies = ["rule", "mpc"]
    [base]                                 # any RunSpec key (or base_spec = "run.toml")
    objective = "paper"
    [axes]                                 # Cartesian product, named by dotted RunSpec paths
    "mpc.horizon" = [10, 20]
    "vehicle_overrides.battery.capacity_ah" = [60, 88]
    "ahp_weights.low" = { simplex = 4 }    # every (i, j, k) / 4 with i + j + k = 4
    [[runs]]                               # an explicit list of points (added to the product)
    ahp = "paper"

The runs are ``cycles x strategies x (product(axes) + runs)``; with neither axes nor runs, the
base alone. Every generated RunSpec is validated before any run starts, down to what the run
would load (the MPC and DP overrides, the vehicle with its overrides, the weights, the input
files), so a bad spec is one :class:`~emtmpc.errors.ConfigError` naming the file, the axis, the
value and the limit; an axis naming no field names the nearest one.

Per-pattern weight axes (``ahp_weights.low``) leave the other patterns at the run's preset
(``ahp``) weights: explicit weights need all three patterns, a sweep varies one at a time.

A run's key (:func:`run_key`) is the hash of its full spec, the code version and the hashes of
its input files: a finished run with the same key is never recomputed; any change of the code
or of an input file computes it again.
"""

from __future__ import annotations

import difflib
import functools
import hashlib
import itertools
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, ValidationError

from emtmpc.config import VehicleConfig, _Frozen, format_validation, read_toml
from emtmpc.errors import ConfigError, EmtError
from emtmpc.sim.spec import PATTERN_KEYS, PlantSpec, PlantTruth, RunSpec, apply_dotted, spec_from_dict

log = logging.getLogger(__name__)

#: RunSpec fields that are dicts of dotted sub-keys (see :func:`emtmpc.sim.spec.apply_dotted`)
DICT_FIELDS = ("mpc", "dp", "vehicle_overrides", "ahp_weights")
MAX_RUNS = 1_000_000


class Simplex(_Frozen):
    """A simplex grid of weight triples: every ``(i, j, k) / simplex`` with ``i + j + k = simplex``."""

    simplex: Annotated[int, Field(ge=1, le=100)]


class ParetoSpec(_Frozen):
    """The Pareto view of a weight sweep (:mod:`emtmpc.sweep.pareto`)."""

    #: patterns whose mean J2, J3 are traded against corrected fuel; default: the patterns whose
    #: weights vary across the runs of a group
    patterns: list[Annotated[str, Field(pattern="^(low|medium|high)$")]] | None = None
    #: differences below these count as ties (epsilon-dominance): a run dominates another only
    #: if it is better by more than the tolerance in one objective and worse by no more than the
    #: tolerance in any; 0 is exact dominance
    tolerance_fuel_g: Annotated[float, Field(ge=0)] = 0.0
    tolerance_j: Annotated[float, Field(ge=0)] = 0.0


class SweepSpec(_Frozen):
    """A sweep spec as written (see the module docstring)."""

    name: str = ""
    base: dict[str, Any] = Field(default_factory=dict)
    base_spec: str = ""
    cycles: Annotated[list[str], Field(min_length=1)] | None = None
    strategies: Annotated[list[str], Field(min_length=1)] | None = None
    axes: dict[str, Any] = Field(default_factory=dict)   # a list of values or {simplex = N}
    runs: list[dict[str, Any]] = Field(default_factory=list)
    pareto: ParetoSpec | None = None


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its position, the parameters that vary, its spec and key."""

    index: int
    params: dict[str, Any]     # dotted name -> the value in this run's spec (None: not set)
    spec: RunSpec
    key: str
    inputs: dict[str, str]     # role -> SHA-256 of the input file


@dataclass(frozen=True)
class Sweep:
    """An expanded sweep: its name, the source file, the parameter names, the runs."""

    name: str
    path: Path | None
    param_names: tuple[str, ...]
    runs: tuple[SweepRun, ...]
    code: str
    pareto: ParetoSpec | None

    def __len__(self) -> int:
        return len(self.runs)


# ---------------------------------------------------------------------------- code version
@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the package version and every source a run executes (the package without its
    CLI, sweep, plot, report and robustness modules, and ``dp_offline``): an edit of any of them recomputes."""
    import importlib.util

    import emtmpc

    h = hashlib.sha256(emtmpc.__version__.encode())
    pkg = Path(emtmpc.__file__).parent
    skip = {pkg / "cli", pkg / "sweep"}
    files = [(pkg.parent, f) for f in pkg.rglob("*.py")
             if not any(s in f.parents for s in skip) and f.name not in ("plots.py", "report.py", "robustness.py")]
    found = importlib.util.find_spec("dp_offline")      # located, not imported (numba is slow to import)
    if found is None or found.origin is None:
        raise EmtError("package dp_offline not found")
    dp = Path(found.origin).parent
    files += [(dp.parent, f) for f in dp.rglob("*.py")]
    for root, f in sorted(files, key=lambda rf: str(rf[1].relative_to(rf[0]))):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------------- inputs and keys
@functools.lru_cache(maxsize=4096)
def _hash_file(path: str, mtime_ns: int, size: int) -> str:
    from emtmpc.resources import file_hash

    return file_hash(Path(path))


def _hash_of(kind: str, name: str) -> str:
    from emtmpc.resources import resolve

    p = resolve(kind, name).resolve()
    st = p.stat()
    return _hash_file(str(p), st.st_mtime_ns, st.st_size)


def input_hashes(spec: RunSpec) -> dict[str, str]:
    """SHA-256 of every file the run reads, by role (a ConfigError when one does not resolve).

    A strategy whose registry entry may need a training calibration (the causal MPC without an
    exported cost-to-go, the A-ECMS) trains on the shipped cycles: their hashes are inputs too."""
    from emtmpc.control import strategy
    from emtmpc.resources import shipped_names

    entry = strategy(spec.strategy)
    out = {"cycle": _hash_of("cycles", spec.cycle), "vehicle": _hash_of("vehicle", spec.vehicle),
           "ahp": _hash_of("ahp", spec.ahp), "patterns": _hash_of("patterns", spec.patterns),
           "rule_config": _hash_of("controllers", spec.rule_config)}
    config_files = getattr(entry.options_from_spec(spec), "config_files", None)
    for role, (kind, name) in (config_files() if callable(config_files) else {}).items():
        out[role] = _hash_of(kind, name)
    trains = "ecms-tuning" in entry.calibration
    if "causal-costtogo" in entry.calibration:
        if spec.causal:
            p = Path(spec.causal)
            if not p.is_file():
                raise ConfigError(f"causal {spec.causal}: no such file")
            out["causal"] = _hash_file(str(p.resolve()), p.stat().st_mtime_ns, p.stat().st_size)
        else:
            trains = True
    if trains:
        for name in shipped_names("cycles"):
            out[f"train:{name}"] = _hash_of("cycles", name)
    if spec.estimator != "truth":
        out["estimator_config"] = _hash_of("estimator", spec.estimator_config)
    return out


def run_key(spec: RunSpec, code: str, inputs: dict[str, str]) -> str:
    """The run's identity: SHA-256 of its canonical spec, the code version and its inputs."""
    doc = {"spec": spec.to_dict(), "code": code, "inputs": dict(sorted(inputs.items()))}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# ---------------------------------------------------------------------------- axis names
def _nearest(name: str, choices: list[str] | tuple[str, ...]) -> str:
    best = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.0)
    return best[0] if best else ""


def _no_field(axis: str, owner: str, name: str, choices: list[str], prefix: str = "") -> ConfigError:
    near = _nearest(name, choices)
    return ConfigError(f"axis '{axis}': {owner} has no field '{name}'; the nearest field is "
                       f"'{prefix}{near}' (fields: {', '.join(sorted(choices))})")


def check_axis_name(axis: str) -> None:
    """A ConfigError unless ``axis`` names a field of a RunSpec (nested ones included)."""
    head, _, rest = axis.partition(".")
    fields = list(RunSpec.model_fields)
    if head not in RunSpec.model_fields:
        raise _no_field(axis, "RunSpec", head, fields)
    if not rest:
        return
    if head == "mpc":
        from emtmpc.control.mpc import MPCConfig

        names = [n for n in MPCConfig.model_fields if n != "osqp"]
        if rest not in names:
            raise _no_field(axis, "the MPC config (mpc.*)", rest, names, "mpc.")
    elif head == "dp":
        from dp_offline import DPSettings

        names = list(DPSettings.model_fields)
        if rest not in names:
            raise _no_field(axis, "the DP settings (dp.*)", rest, names, "dp.")
    elif head == "ahp_weights":
        if rest not in PATTERN_KEYS:
            raise _no_field(axis, "ahp_weights", rest, list(PATTERN_KEYS), "ahp_weights.")
    elif head == "plant":
        names = list(PlantSpec.model_fields)
        if rest not in names:
            raise _no_field(axis, "the plant options (plant.*)", rest, names, "plant.")
    elif head == "vehicle_overrides":
        section, _, key = rest.partition(".")
        sections = list(VehicleConfig.model_fields)
        if section not in sections:
            raise _no_field(axis, "the vehicle config", section, sections, "vehicle_overrides.")
        model = VehicleConfig.model_fields[section].annotation
        names = list(getattr(model, "model_fields", {}))
        if not key or key not in names:
            raise _no_field(axis, f"vehicle section '{section}'", key or "(none)", names,
                            f"vehicle_overrides.{section}.")
    else:
        raise ConfigError(f"axis '{axis}': RunSpec field '{head}' has no sub-fields; name it "
                          f"'{head}' alone")


def lookup(data: dict[str, Any], name: str) -> Any:
    """The value at dotted ``name`` in a spec dict (the inverse of ``apply_dotted``), None if unset."""
    head, _, rest = name.partition(".")
    node = data.get(head)
    if not rest:
        return node
    if head in DICT_FIELDS:
        return node.get(rest) if isinstance(node, dict) else None
    for part in rest.split("."):
        if not isinstance(node, dict):
            return None
        node = node.get(part)
    return node


def simplex_grid(divisions: int) -> list[list[float]]:
    """Every weight triple ``(i, j, k) / divisions`` with ``i + j + k = divisions``, J1 weight
    descending first."""
    n = divisions
    return [[i / n, j / n, (n - i - j) / n] for i in range(n, -1, -1) for j in range(n - i, -1, -1)]


# ---------------------------------------------------------------------------- loading
def load_sweep(path: str | Path) -> Sweep:
    """Read, validate and expand the sweep spec at ``path`` (one ConfigError on bad input)."""
    path = Path(path)
    data = read_toml(path)
    return expand(data, where=str(path), root=path.parent, default_name=path.stem, path=path)


def expand(data: dict[str, Any], *, where: str = "sweep", root: Path | None = None,
           default_name: str = "sweep", path: Path | None = None) -> Sweep:
    """Validate the sweep spec ``data`` and expand it into its runs."""
    try:
        sw = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation(where, exc, data, SweepSpec)) from None
    base = _base_dict(sw, where, root)
    for axis in sw.axes:
        try:
            check_axis_name(axis)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    for i, point in enumerate(sw.runs):
        for name in point:
            try:
                check_axis_name(name)
            except ConfigError as exc:
                raise ConfigError(f"{where}: runs[{i}]: {str(exc).replace('axis ', 'key ', 1)}") from None
    for field, given in (("cycle", sw.cycles), ("strategy", sw.strategies)):
        if given is not None and (field in sw.axes or any(field in p for p in sw.runs)):
            raise ConfigError(f"{where}: '{field}s' and an axis or run setting '{field}' both given; give one")

    axes: dict[str, list[Any]] = {}
    for axis, values in sw.axes.items():
        if isinstance(values, dict):
            if not axis.startswith("ahp_weights."):
                raise ConfigError(f"{where}: axis '{axis}' = {values!r}: a simplex grid is for a "
                                  f"per-pattern weight axis such as 'ahp_weights.low'")
            try:
                grid = Simplex.model_validate(values)
            except ValidationError as exc:
                raise ConfigError(format_validation(f"{where}: axis '{axis}'", exc, values, Simplex)) from None
            axes[axis] = simplex_grid(grid.simplex)
        elif isinstance(values, list):
            if not values:
                raise ConfigError(f"{where}: axis '{axis}' is empty: give at least 1 value")
            axes[axis] = list(values)
        else:
            raise ConfigError(f"{where}: axis '{axis}' = {values!r}: give a list of values (or "
                              f"{{simplex = N}} for a per-pattern weight axis)")
        for v in axes[axis]:     # each value alone on the base: the error names the axis and value
            _validated({axis: v}, base, f"{where}: axis '{axis}' value {v!r}")

    points: list[dict[str, Any]] = []
    names = list(axes)
    if axes or not sw.runs:
        points += [dict(zip(names, combo)) for combo in itertools.product(*axes.values())]
    points += [dict(p) for p in sw.runs]
    outer: list[dict[str, Any]] = [{}]
    if sw.cycles is not None:
        outer = [{**o, "cycle": c} for o in outer for c in sw.cycles]
    if sw.strategies is not None:
        outer = [{**o, "strategy": s} for o in outer for s in sw.strategies]
    total = len(outer) * len(points)
    if total > MAX_RUNS:
        raise ConfigError(f"{where}: {total} runs; the limit is {MAX_RUNS}")

    param_names: list[str] = []
    for o in outer[:1]:
        param_names += list(o)
    for n in names + [k for p in sw.runs for k in p]:
        if n not in param_names:
            param_names.append(n)

    code = code_version()
    runs: list[SweepRun] = []
    seen: dict[str, int] = {}
    for n_point, (o, p) in enumerate(itertools.product(outer, points)):
        changes = {**o, **p}
        label = ", ".join(f"{k}={v!r}" for k, v in changes.items()) or "the base"
        spec = _validated(changes, base, f"{where}: run {n_point} ({label})")
        try:
            inputs = input_hashes(spec)
        except ConfigError as exc:
            raise ConfigError(f"{where}: run ({label}): {exc}") from None
        key = run_key(spec, code, inputs)
        if key in seen:
            log.info("%s: run (%s) repeats run %d; run once", where, label, seen[key])
            continue
        seen[key] = len(runs)
        d = spec.to_dict()
        params = {n: lookup(d, n) for n in param_names}
        runs.append(SweepRun(index=len(runs), params=params, spec=spec, key=key, inputs=inputs))
    return Sweep(name=sw.name or default_name, path=path, param_names=tuple(param_names),
                 runs=tuple(runs), code=code, pareto=sw.pareto)


def _base_dict(sw: SweepSpec, where: str, root: Path | None) -> dict[str, Any]:
    data: dict[str, Any] = {}
    if sw.base_spec:
        p = Path(sw.base_spec)
        if not p.is_absolute() and root is not None and not p.is_file():
            p = root / p
        if not p.is_file():
            raise ConfigError(f"{where}: base_spec '{sw.base_spec}': no such file")
        data = RunSpec.load(p).to_dict()
    data = apply_dotted(data, _flat(sw.base))
    _validated({}, data, f"{where}: base")
    return data


def _flat(d: dict[str, Any]) -> dict[str, Any]:
    """Nested tables of ``[base]`` as the whole values they are (``plant = {...}`` merges key by key)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k == "plant" and isinstance(v, dict):
            out.update({f"plant.{kk}": vv for kk, vv in v.items()})
        else:
            out[k] = v
    return out


def _validated(changes: dict[str, Any], base: dict[str, Any], where: str) -> RunSpec:
    """The RunSpec of ``base`` with ``changes``, checked down to what the run will load."""
    data = apply_dotted(base, changes)
    _fill_weights(data, where)
    _absolute_paths(data)
    spec = spec_from_dict(data, where=where)
    try:
        _deep_check(spec)
    except EmtError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return spec


#: RunSpec fields that name an input file (a shipped name or a path)
FILE_FIELDS = ("cycle", "vehicle", "ahp", "patterns", "rule_config", "mpc_config",
               "estimator_config", "causal")


def _absolute_paths(data: dict[str, Any]) -> None:
    """A path (not a shipped name) made absolute: a worker's working folder is not the driver's."""
    for f in FILE_FIELDS:
        v = data.get(f)
        if isinstance(v, str) and v and Path(v).is_file():
            data[f] = str(Path(v).resolve())


def _fill_weights(data: dict[str, Any], where: str) -> None:
    """Patterns missing from explicit ``ahp_weights`` take the preset's weights."""
    aw = data.get("ahp_weights")
    if not isinstance(aw, dict) or all(p in aw for p in PATTERN_KEYS):
        return
    from emtmpc.ahp import load_ahp, pattern_weights

    try:
        preset = pattern_weights(load_ahp(data.get("ahp", "paper")))
    except EmtError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    for p in PATTERN_KEYS:
        if p not in aw:
            aw[p] = [float(x) for x in preset[p]]


def _deep_check(spec: RunSpec) -> None:
    """What the run will load, loaded once per distinct value (memoised); the MPC and DP
    modules (slow to import) only when the spec uses them."""
    _check_strategy(spec.strategy)
    _check_options(spec.strategy, _freeze(_strategy_fields(spec)))
    if spec.mpc:
        _check_mpc(spec.mpc_config, _freeze(spec.mpc))
    if spec.dp:
        _check_dp(_freeze(spec.dp))
    _check_vehicle(spec.vehicle, _freeze(spec.vehicle_overrides))
    if spec.plant.truth is not None:
        _check_truth(spec.vehicle, _freeze(spec.vehicle_overrides), _freeze(spec.plant.truth.model_dump()))
    if spec.ahp_weights is not None:
        _check_weights(_freeze({str(k): list(v) for k, v in spec.ahp_weights.items()}))
    else:
        _check_ahp(spec.ahp)


def _freeze(d: dict[str, Any]) -> str:
    return json.dumps(d, sort_keys=True)


@functools.lru_cache(maxsize=64)
def _check_strategy(name: str) -> None:
    from emtmpc.control import is_available

    ok, why = is_available(name)
    if not ok:
        raise ConfigError(why)


def _strategy_fields(spec: RunSpec) -> dict[str, Any]:
    from emtmpc.control import strategy

    return strategy(spec.strategy).spec_options(spec)


@functools.lru_cache(maxsize=1024)
def _check_options(name: str, raw: str) -> None:
    """The spec's strategy-specific fields, validated through the entry's options model."""
    from emtmpc.control import strategy

    strategy(name).make_options(json.loads(raw), where=f"strategy {name!r} (from the run spec)")


@functools.lru_cache(maxsize=1024)
def _check_mpc(config: str, overrides: str) -> None:
    from emtmpc.control.mpc import load_mpc_config

    load_mpc_config(config, **json.loads(overrides))    # a ConfigError naming the key and limit


@functools.lru_cache(maxsize=1024)
def _check_dp(overrides: str) -> None:
    from dp_offline import DPSettings

    DPSettings(**json.loads(overrides))      # a ConfigError naming the key, value and limit


@functools.lru_cache(maxsize=1024)
def _check_vehicle(vehicle: str, overrides: str) -> None:
    from emtmpc.config import load_vehicle

    load_vehicle(vehicle, json.loads(overrides) or None)


@functools.lru_cache(maxsize=1024)
def _check_truth(vehicle: str, overrides: str, truth: str) -> None:
    from emtmpc.config import load_vehicle
    from emtmpc.sim.plant import true_vehicle

    true_vehicle(load_vehicle(vehicle, json.loads(overrides) or None), PlantTruth(**json.loads(truth)))


@functools.lru_cache(maxsize=4096)
def _check_weights(weights: str) -> None:
    from emtmpc.context import explicit_weights

    explicit_weights(json.loads(weights))


@functools.lru_cache(maxsize=64)
def _check_ahp(name: str) -> None:
    from emtmpc.ahp import load_ahp, pattern_weights

    pattern_weights(load_ahp(name))
