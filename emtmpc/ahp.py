"""Analytic hierarchy process (paper §4): judgment matrices, priority vectors, consistency.

A judgment matrix ``A`` is a positive reciprocal matrix on Saaty's 1-9 scale: ``a_ij > 0``,
``a_ji = 1/a_ij``, ``a_ii = 1``, where ``a_ij`` says how much more important criterion ``i`` is
than criterion ``j``. From it this module derives

* a priority (weight) vector by one of four methods (:data:`METHODS`):

  ``eigen``
      the principal (Perron) eigenvector of ``A`` from :func:`numpy.linalg.eig`, normalised to
      sum 1 -- Saaty's definition, paper eq (7);
  ``sum``
      the paper's 和法 (§4.2.3 steps a-c): normalise every column to sum 1, sum the rows,
      normalise;
  ``geometric``
      方根法: the geometric mean of every row, normalised;
  ``power``
      幂法: power iteration ``x <- A x / sum(A x)`` from the uniform vector until the largest
      change of a component is below :data:`POWER_TOL` (at most :data:`POWER_MAX_ITER` steps);

* ``lambda_max``: for ``eigen`` the Perron eigenvalue itself; for the other methods the paper's
  step e, ``lambda = mean_i (A w)_i / w_i`` evaluated at the method's own vector (this is
  ``>= n`` for every positive ``w``, with equality only for a consistent matrix);
* ``CI = (lambda_max - n) / (n - 1)`` (eq 8) and ``CR = CI / RI(n)`` (eq 9) with the paper's
  random index table (Table 2, :data:`RI_PAPER`); ``CR = 0`` for ``n <= 2``, where every
  reciprocal matrix is consistent. The matrix counts as consistent when ``CR < 0.1``
  (:data:`CR_LIMIT`, eq 9).

Note on RI: the paper's Table 2 is one of several published random-index tables, and other
sources and AHP libraries use other ones. Saaty (1980) gives 0.58, 0.90, 1.12, 1.24, 1.32, 1.41,
1.45, 1.49 for orders 3-10 (the same as the paper there); tables simulated later (e.g. Alonso &
Lamata 2006, RI(3) = 0.5247, RI(4) = 0.8816) and extensions beyond order 10 differ in the second
decimal. The CR computed here is comparable with the paper's, not necessarily with another tool's.

The total (hierarchy) ranking of §4.2.3 2) is :func:`compose`. :func:`parse_matrix` reads the
compact text form ``"1,1/5,1/9;5,1,1/7;9,7,1"`` used in configuration files and on the CLI.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, get_args

import numpy as np
from pydantic import AfterValidator, Field, ValidationError, model_validator

from emtmpc.config import _Frozen, format_validation, read_toml
from emtmpc.errors import AHPError, ConfigError, EmtError
from emtmpc.resources import resolve

log = logging.getLogger(__name__)

Method = Literal["eigen", "sum", "geometric", "power"]
METHODS: tuple[str, ...] = get_args(Method)

#: Mean random consistency index RI for orders 1..15, paper Table 2 (index 0 is order 1).
RI_PAPER: tuple[float, ...] = (0.0, 0.0, 0.58, 0.9, 1.12, 1.24, 1.32, 1.41, 1.45, 1.49,
                               1.52, 1.54, 1.56, 1.58, 1.59)
#: Consistency is accepted when CR is below this (paper eq 9).
CR_LIMIT = 0.1
#: Default relative tolerance of the reciprocal and unit-diagonal checks.
RECIPROCAL_RTOL = 1e-3
#: Power iteration stops when no component changes by more than this ...
POWER_TOL = 1e-12
#: ... or fails after this many iterations.
POWER_MAX_ITER = 10_000
#: Tolerance on "sums to 1" for weight vectors handed to :func:`compose`.
SUM_TOL = 1e-6


@dataclass(frozen=True)
class AHPResult:
    """Priority vector of one judgment matrix and its consistency figures."""

    weights: np.ndarray
    lambda_max: float
    ci: float
    cr: float
    consistent: bool
    method: str

    @property
    def n(self) -> int:
        return int(self.weights.shape[0])


def _fmt(x: float) -> str:
    """A judgment value as a short string: 5, 1/7, 0.25."""
    if x > 0 and np.isfinite(x):
        if abs(x - round(x)) < 1e-9:
            return str(round(x))
        inv = 1.0 / x
        if abs(inv - round(inv)) < 1e-9:
            return f"1/{round(inv)}"
    return f"{x:.6g}"


def _parse_token(token: str, row: int, col: int, where: str) -> float:
    tok = token.strip()
    bad = (f"{where}: row {row}, column {col}: token {token.strip()!r} is not a number or a "
           f"fraction such as 1/7")
    if not tok:
        raise AHPError(f"{where}: row {row}, column {col}: empty entry")
    parts = tok.split("/")
    if len(parts) > 2:
        raise AHPError(bad)
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise AHPError(bad) from None
    if not all(np.isfinite(v) for v in nums):
        raise AHPError(f"{where}: row {row}, column {col}: token {tok!r} is not finite")
    if len(nums) == 2:
        if nums[1] == 0:
            raise AHPError(f"{where}: row {row}, column {col}: token {tok!r} divides by zero")
        return nums[0] / nums[1]
    return nums[0]


def parse_matrix(text: str, where: str = "matrix") -> np.ndarray:
    """Parse ``"1,1/5,1/9;5,1,1/7;9,7,1"`` into a float array (not yet validated).

    Rows are separated by ``;`` or newlines, entries by ``,``; an entry is a number or a
    fraction ``p/q``. ``where`` names the source in error messages (a config key, ``--matrix``).
    """
    if not isinstance(text, str):
        raise AHPError(f"{where}: expected a string like '1,1/5;5,1', got {type(text).__name__}")
    # blank rows (a trailing ';', the line breaks of a multi-line TOML string) are skipped
    rows_txt = [ln for ln in text.replace("\n", ";").split(";") if ln.strip()]
    if not rows_txt:
        raise AHPError(f"{where}: empty matrix {text!r}")
    rows = [[_parse_token(tok, r, c, where) for c, tok in enumerate(line.split(","), start=1)]
            for r, line in enumerate(rows_txt, start=1)]
    n = len(rows)
    for r, row in enumerate(rows, start=1):
        if len(row) != n:
            raise AHPError(f"{where}: row {r} has {len(row)} entries but there are {n} rows; "
                           f"a judgment matrix must be square")
    return np.asarray(rows, dtype=float)


def validate_matrix(a: object, rtol: float = RECIPROCAL_RTOL, where: str = "matrix") -> np.ndarray:
    """Check that ``a`` is a square, finite, positive reciprocal matrix with unit diagonal.

    ``a_ji`` must equal ``1/a_ij`` within relative tolerance ``rtol`` (so a decimal 0.333 for
    1/3 passes the default 1e-3 but 0.33 does not). Returns the matrix as a float array.
    Errors name the entry 1-based as ``(i, j)``, its value and the expected value.
    """
    if isinstance(a, str):
        a = parse_matrix(a, where)
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise AHPError(f"{where}: not a numeric matrix (ragged rows or non-numbers)") from None
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise AHPError(f"{where}: a judgment matrix must be square, got shape {arr.shape}")
    n = arr.shape[0]
    if n == 0:
        raise AHPError(f"{where}: empty matrix")
    if not rtol > 0:
        raise AHPError(f"{where}: reciprocal tolerance must be > 0, got {rtol}")
    for i in range(n):
        for j in range(n):
            v = arr[i, j]
            if not np.isfinite(v):
                raise AHPError(f"{where}: entry ({i + 1}, {j + 1}) = {v} is not finite")
            if v <= 0:
                raise AHPError(f"{where}: entry ({i + 1}, {j + 1}) = {v:g} must be positive "
                               f"(Saaty scale 1/9..9)")
    for i in range(n):
        if abs(arr[i, i] - 1.0) > rtol:
            raise AHPError(f"{where}: diagonal entry ({i + 1}, {i + 1}) = {_fmt(arr[i, i])}, "
                           f"expected 1 (relative tolerance {rtol:g})")
    for i in range(n):
        for j in range(i + 1, n):
            expected = 1.0 / arr[i, j]
            if abs(arr[j, i] - expected) > rtol * expected:
                raise AHPError(f"{where}: entry ({j + 1}, {i + 1}) = {_fmt(arr[j, i])} is not the "
                               f"reciprocal of entry ({i + 1}, {j + 1}) = {_fmt(arr[i, j])}: "
                               f"expected {_fmt(expected)} (relative tolerance {rtol:g})")
    return arr


def random_index(n: int) -> float:
    """RI of order ``n`` from the paper's Table 2 (orders 1-15)."""
    if not 1 <= n <= len(RI_PAPER):
        raise AHPError(f"matrix order n={n} is outside the paper's RI table (orders 1-"
                       f"{len(RI_PAPER)}); CR cannot be computed")
    return RI_PAPER[n - 1]


def _normalise(w: np.ndarray) -> np.ndarray:
    return w / w.sum()


def _eigen(a: np.ndarray) -> tuple[np.ndarray, float]:
    vals, vecs = np.linalg.eig(a)
    k = int(np.argmax(vals.real))
    lam = vals[k]
    scale = max(1.0, abs(lam))
    if abs(lam.imag) > 1e-9 * scale:
        raise AHPError(f"principal eigenvalue {lam} is not real; not a positive matrix?")
    v = vecs[:, k].real
    v = v if v.sum() > 0 else -v
    # Perron-Frobenius: the principal eigenvector of a positive matrix is strictly positive;
    # components below -1e-12 relative would mean the eigensolver returned something else.
    if v.min() < -1e-12 * np.abs(v).max():
        raise AHPError(f"principal eigenvector {v} has mixed signs; not a positive matrix?")
    return _normalise(np.abs(v)), float(lam.real)


def _sum_method(a: np.ndarray) -> np.ndarray:
    cols = a / a.sum(axis=0, keepdims=True)   # step a: normalise each column
    return _normalise(cols.sum(axis=1))       # steps b, c: row sums, normalised


def _geometric(a: np.ndarray) -> np.ndarray:
    return _normalise(np.exp(np.log(a).mean(axis=1)))


def _power(a: np.ndarray, tol: float = POWER_TOL, max_iter: int = POWER_MAX_ITER) -> np.ndarray:
    n = a.shape[0]
    x = np.full(n, 1.0 / n)
    change = np.inf
    for k in range(1, max_iter + 1):
        y = a @ x
        y /= y.sum()
        change = float(np.abs(y - x).max())
        x = y
        if change <= tol:
            log.debug("power iteration converged in %d steps (change %.3g)", k, change)
            return x
    raise AHPError(f"power iteration did not converge: largest change {change:.3g} after "
                   f"{max_iter} iterations, tolerance {tol:g}")


def lambda_estimate(a: np.ndarray, weights: np.ndarray) -> float:
    """The paper's step e: ``mean_i (A w)_i / w_i``."""
    return float(np.mean((a @ weights) / weights))


def consistency(lambda_max: float, n: int) -> tuple[float, float]:
    """``(CI, CR)`` from eq (8)-(9) with the paper's RI table; both 0 for ``n <= 2``."""
    ri = random_index(n)
    if n <= 2:
        return 0.0, 0.0
    ci = (lambda_max - n) / (n - 1)
    return ci, ci / ri


def priority_vector(a: object, method: str = "sum") -> np.ndarray:
    """Weights of a judgment matrix by ``method``; see :func:`analyse`."""
    return analyse(a, method).weights


def analyse(a: object, method: str = "sum", rtol: float = RECIPROCAL_RTOL,
            where: str = "matrix") -> AHPResult:
    """Validate ``a`` and return its priority vector, lambda_max, CI, CR and verdict.

    ``a`` may be an array-like or a string for :func:`parse_matrix`. ``method`` is one of
    :data:`METHODS`; ``sum`` is the paper's.
    """
    if method not in METHODS:
        raise AHPError(f"unknown AHP method {method!r}; choose one of {', '.join(METHODS)}")
    arr = validate_matrix(a, rtol=rtol, where=where)
    n = arr.shape[0]
    random_index(n)  # fail early for orders outside the table
    if method == "eigen":
        w, lam = _eigen(arr)
    else:
        w = {"sum": _sum_method, "geometric": _geometric, "power": _power}[method](arr)
        lam = lambda_estimate(arr, w)
    ci, cr = consistency(lam, n)
    res = AHPResult(weights=w, lambda_max=lam, ci=ci, cr=cr, consistent=bool(cr < CR_LIMIT),
                    method=method)
    log.debug("%s (%s): weights %s, lambda_max %.6f, CI %.6f, CR %.6f", where, method,
              np.array2string(w, precision=4), lam, ci, cr)
    return res


def _check_weight_vector(w: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(w)):
        raise AHPError(f"{what} has non-finite entries: {w.tolist()}")
    if w.min() < 0:
        i = int(np.argmin(w))
        raise AHPError(f"{what} entry {i + 1} = {w[i]:g} is negative; weights must be >= 0")
    s = float(w.sum())
    if abs(s - 1.0) > SUM_TOL:
        raise AHPError(f"{what} sums to {s:.9g}; it must sum to 1 within {SUM_TOL:g}")


def compose(parent_weights: object, local_weights: object) -> np.ndarray:
    """Total ranking of §4.2.3 2): ``b_i = sum_j a_j * b_i^j``.

    ``parent_weights`` is ``a`` (shape ``(m,)``), the weights of the ``m`` elements of the upper
    layer; ``local_weights`` is ``B`` (shape ``(n, m)``), whose column ``j`` holds the single-
    layer ranking ``b^j`` of the ``n`` lower elements under upper element ``j`` (0 where an
    element is not associated). Every vector must be nonnegative and sum to 1.
    """
    a = np.asarray(parent_weights, dtype=float)
    b = np.asarray(local_weights, dtype=float)
    if a.ndim != 1:
        raise AHPError(f"parent weights must be a vector, got shape {a.shape}")
    if b.ndim != 2:
        raise AHPError(f"local weights must be a matrix (n lower x m upper), got shape {b.shape}")
    if b.shape[1] != a.shape[0]:
        raise AHPError(f"local weights have {b.shape[1]} columns but there are {a.shape[0]} "
                       f"parent weights; shape must be (n, {a.shape[0]})")
    _check_weight_vector(a, "parent weight vector")
    for j in range(b.shape[1]):
        _check_weight_vector(b[:, j], f"local weight column {j + 1}")
    return b @ a


# --------------------------------------------------------------------------------------------
# Configuration: configs/ahp/<name>.toml -> AHPConfig -> per-pattern weights for controllers
# --------------------------------------------------------------------------------------------

PATTERNS: tuple[str, ...] = ("low", "medium", "high")
Pattern = Literal["low", "medium", "high"]
_CRITERIA_DEFAULT = ["J1 fuel economy", "J2 power reserve", "J3 generating reserve"]


def _matrix_value(v: object) -> str | list[list[float]]:
    """A judgment matrix as written in TOML: a string for :func:`parse_matrix` or rows."""
    try:
        validate_matrix(v)
    except AHPError as exc:
        raise ValueError(str(exc)) from None
    return v  # type: ignore[return-value]


def _weight_value(v: list[float]) -> list[float]:
    try:
        _check_weight_vector(np.asarray(v, dtype=float), "weight vector")
    except AHPError as exc:
        raise ValueError(str(exc)) from None
    return v


MatrixSpec = Annotated[str | list[list[float]], AfterValidator(_matrix_value)]
WeightSpec = Annotated[list[float], AfterValidator(_weight_value)]


class PaperFigures(_Frozen):
    """Figures printed in the source for one matrix: for comparison only, never used as weights."""

    lambda_max: float | None = None
    eigenvector: list[float] | None = None
    ci_printed: float | None = None
    cr_printed: float | None = None


class AHPConfig(_Frozen):
    """An AHP weight preset (see ``configs/ahp/paper.toml`` for the meaning of every key)."""

    source: Literal["matrix", "reported"] = "reported"
    method: Method = "sum"
    allow_inconsistent: bool = False
    criteria: list[str] = Field(default_factory=lambda: list(_CRITERIA_DEFAULT))
    matrix: dict[Pattern, MatrixSpec] = Field(default_factory=dict)
    reported: dict[Pattern, WeightSpec] = Field(default_factory=dict)
    paper_figures: dict[Pattern, PaperFigures] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> AHPConfig:
        n = len(self.criteria)
        section = self.matrix if self.source == "matrix" else self.reported
        missing = [p for p in PATTERNS if p not in section]
        if missing:
            raise ValueError(f"source = {self.source!r} needs [{self.source}] entries for every "
                             f"pattern {', '.join(PATTERNS)}; missing: {', '.join(missing)}")
        for p, m in self.matrix.items():
            k = validate_matrix(m).shape[0]
            if k != n:
                raise ValueError(f"matrix.{p} has order {k} but there are {n} criteria")
        for p, w in self.reported.items():
            if len(w) != n:
                raise ValueError(f"reported.{p} has {len(w)} weights but there are {n} criteria")
        for p, f in self.paper_figures.items():
            if f.eigenvector is not None and len(f.eigenvector) != n:
                raise ValueError(f"paper_figures.{p}.eigenvector has {len(f.eigenvector)} "
                                 f"entries but there are {n} criteria")
        return self

    def analyse(self, pattern: str, method: str | None = None) -> AHPResult:
        """AHP result of the matrix of ``pattern`` (by ``method``, default the config's)."""
        if pattern not in self.matrix:
            raise ConfigError(f"ahp config has no matrix for pattern {pattern!r} "
                              f"(has: {', '.join(self.matrix) or 'none'})")
        spec = self.matrix[pattern]
        return analyse(spec, method or self.method, where=f"matrix.{pattern}")

    def weights(self) -> dict[str, np.ndarray]:
        """Same as :func:`pattern_weights` (``cfg.weights()``)."""
        return pattern_weights(self)


def pattern_weights(cfg: AHPConfig) -> dict[str, np.ndarray]:
    """The weights controllers use: ``{"low": w, "medium": w, "high": w}``, each shape (3,).

    With ``source = "reported"`` these are the preset's printed weights; with ``"matrix"`` the
    priority vectors of the judgment matrices by ``cfg.method``, refused (ConfigError) when a
    matrix has CR >= 0.1 unless ``allow_inconsistent``. Returns fresh arrays on every call.
    """
    out: dict[str, np.ndarray] = {}
    for p in PATTERNS:
        if cfg.source == "reported":
            out[p] = np.asarray(cfg.reported[p], dtype=float)  # type: ignore[index]
            continue
        res = cfg.analyse(p)
        if not res.consistent:
            if not cfg.allow_inconsistent:
                raise ConfigError(
                    f"matrix.{p}: CR = {res.cr:.4f} (method {res.method}, RI = "
                    f"{random_index(res.n)}) is not below the limit {CR_LIMIT}; revise the "
                    f"judgments, use source = \"reported\" or set allow_inconsistent = true")
            log.warning("matrix.%s: CR = %.4f >= %s, used anyway (allow_inconsistent = true)",
                        p, res.cr, CR_LIMIT)
        out[p] = res.weights
    return out


def load_ahp(name_or_path: str | Path = "paper", enforce_consistency: bool = True) -> AHPConfig:
    """Load and validate an AHP preset (a shipped name such as ``paper`` or a path).

    With ``enforce_consistency`` (the default) the weights are computed once so that a
    ``source = "matrix"`` preset with an inconsistent matrix is refused here, at load time.
    ``emt ahp`` passes False to be able to show such a matrix's CR.
    """
    path = resolve("ahp", name_or_path)
    data = read_toml(path)
    try:
        cfg = AHPConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        if not err["loc"]:  # cross-field check of AHPConfig._check
            raise ConfigError(f"{path}: {err['msg'].removeprefix('Value error, ')}") from None
        raise ConfigError(format_validation(path, exc, data, AHPConfig)) from None
    if enforce_consistency:
        try:
            pattern_weights(cfg)
        except EmtError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    log.info("loaded AHP preset %s (source %s, method %s)", path, cfg.source, cfg.method)
    return cfg
