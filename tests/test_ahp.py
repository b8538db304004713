"""AHP (paper §4): priority vectors, consistency, presets, speed-blended weights, `emt ahp`.

References are independent of the code under test: scipy's eigensolver, the closed form of the
3x3 eigenvalue, published textbook figures (Saaty 1990), matrices built consistent by
construction, and hand computation.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from emtmpc.ahp import (
    CR_LIMIT,
    METHODS,
    RI_PAPER,
    AHPConfig,
    analyse,
    compose,
    load_ahp,
    parse_matrix,
    pattern_weights,
    validate_matrix,
)
from emtmpc.cli import main as cli_main
from emtmpc.errors import AHPError, ConfigError, EmtError
from emtmpc.objectives import blended_weights

# no example database on disk (the working tree is shared), no per-example deadline (CI noise);
# a local settings object rather than a global profile, so other test files are unaffected
HYP = settings(database=None, deadline=None)

A1 = "1,1/5,1/9;5,1,1/7;9,7,1"        # paper §4.2.2, low speed
A2 = "1,5,9;1/5,1,3;1/9,1/3,1"        # medium speed
A3 = "1,1/9,1/3;9,1,7;3,1/7,1"        # high speed
EQ15 = {"low": [0.05, 0.29, 0.66], "medium": [0.67, 0.27, 0.06], "high": [0.15, 0.78, 0.07]}
SAATY = [1 / 9, 1 / 8, 1 / 7, 1 / 6, 1 / 5, 1 / 4, 1 / 3, 1 / 2, 1, 2, 3, 4, 5, 6, 7, 8, 9]


def scipy_perron(a: np.ndarray) -> tuple[np.ndarray, float]:
    """Independent reference: principal eigenpair from scipy.linalg.eig (LAPACK geev)."""
    vals, vecs = scipy.linalg.eig(a)
    k = int(np.argmax(vals.real))
    v = np.abs(vecs[:, k].real)
    return v / v.sum(), float(vals[k].real)


def reciprocal_from_upper(n: int, upper: list[float]) -> np.ndarray:
    a = np.eye(n)
    a[np.triu_indices(n, 1)] = upper
    low = np.tril_indices(n, -1)
    a[low] = 1.0 / a.T[low]
    return a


# --------------------------------------------------------------------------------------------
# parsing and validation
# --------------------------------------------------------------------------------------------


def test_parse_fractions_and_whitespace() -> None:
    a = parse_matrix(" 1, 1/5 ,1/9 ;5,1,1/7\n9, 7, 1 ;")
    expected = np.array([[1, 1 / 5, 1 / 9], [5, 1, 1 / 7], [9, 7, 1]])
    # 1/5 parsed as 1.0/5.0 is the same IEEE division as the reference: only rounding-level error
    np.testing.assert_allclose(a, expected, rtol=1e-15, atol=0)


@pytest.mark.parametrize("text, where", [
    ("1,1/5,x;5,1,1/7;9,7,1", "row 1, column 3: token 'x'"),
    ("1,2;1/2,1/", "row 2, column 2: token '1/'"),
    ("1,2;1/2,1/0", "row 2, column 2: token '1/0' divides by zero"),
    ("1,2;nan,1", "row 2, column 1: token 'nan' is not finite"),
    ("1,2;1/2,", "row 2, column 2: empty entry"),
    ("1,2;1/2,1,3", "row 2 has 3 entries but there are 2 rows"),
    ("1,1/2/3;2,1", "row 1, column 2: token '1/2/3'"),
])
def test_parse_rejects_bad_tokens(text: str, where: str) -> None:
    with pytest.raises(AHPError, match="^matrix: ") as exc:
        parse_matrix(text)
    assert where in str(exc.value)


def test_rejects_non_reciprocal_naming_entry_and_expected_value() -> None:
    with pytest.raises(AHPError) as exc:
        validate_matrix("1,1/5,1/9;4,1,1/7;9,7,1")
    msg = str(exc.value)
    assert "entry (2, 1) = 4" in msg and "entry (1, 2) = 1/5" in msg and "expected 5" in msg


@pytest.mark.parametrize("matrix, fragment", [
    ([[1, -2], [-0.5, 1]], "entry (1, 2) = -2 must be positive"),
    ([[1, 0], [0, 1]], "entry (1, 2) = 0 must be positive"),
    ([[1, np.inf], [0, 1]], "entry (1, 2) = inf is not finite"),
    ([[1, 2, 3], [0.5, 1, 1]], "must be square, got shape (2, 3)"),
    ([1, 2, 3], "must be square, got shape (3,)"),
    ([[2, 2], [0.5, 1]], "diagonal entry (1, 1) = 2, expected 1"),
])
def test_rejects_invalid_matrices(matrix: list, fragment: str) -> None:
    with pytest.raises(AHPError) as exc:
        validate_matrix(matrix)
    assert fragment in str(exc.value)


def test_reciprocal_tolerance_is_relative_and_configurable() -> None:
    # 0.333 * 3 = 0.999: relative error 1e-3, just inside the default 1e-3
    validate_matrix([[1, 3], [0.3333, 1]])
    with pytest.raises(AHPError, match=r"entry \(2, 1\) = 0.33 .* expected 1/3"):
        validate_matrix([[1, 3], [0.33, 1]])        # 1% off
    validate_matrix([[1, 3], [0.33, 1]], rtol=0.02)


def test_unknown_method_and_order_beyond_ri_table() -> None:
    with pytest.raises(AHPError, match="unknown AHP method 'lsq'"):
        analyse(A2, "lsq")
    with pytest.raises(AHPError, match="n=16 is outside the paper's RI table"):
        analyse(np.ones((16, 16)))


# --------------------------------------------------------------------------------------------
# eigen method against scipy, and all methods on consistent matrices
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text", [A1, A2, A3])
def test_eigen_matches_scipy_and_closed_form_on_paper_matrices(text: str) -> None:
    a = parse_matrix(text)
    res = analyse(a, "eigen")
    w_ref, lam_ref = scipy_perron(a)
    # two LAPACK eigen drivers on a well-conditioned 3x3: agreement to ~1e-15; 1e-12 is margin
    np.testing.assert_allclose(res.weights, w_ref, rtol=0, atol=1e-12)
    assert res.lambda_max == pytest.approx(lam_ref, rel=1e-12)
    # closed form for a 3x3 reciprocal matrix: lambda = 1 + k^(1/3) + k^(-1/3), k = a12 a23 / a13
    k = a[0, 1] * a[1, 2] / a[0, 2]
    assert res.lambda_max == pytest.approx(1 + k ** (1 / 3) + k ** (-1 / 3), rel=1e-12)


@settings(HYP, max_examples=80)
@given(n=st.integers(2, 12), data=st.data())
def test_eigen_matches_scipy_on_random_reciprocal(n: int, data: st.DataObject) -> None:
    upper = data.draw(st.lists(st.sampled_from(SAATY), min_size=n * (n - 1) // 2,
                               max_size=n * (n - 1) // 2))
    a = reciprocal_from_upper(n, upper)
    res = analyse(a, "eigen")
    w_ref, lam_ref = scipy_perron(a)
    # same problem, two eigensolver front ends; entries within 1/81..81 keep the Perron
    # eigenvalue well separated, so agreement is at rounding level (1e-10 leaves 4 decades)
    np.testing.assert_allclose(res.weights, w_ref, rtol=0, atol=1e-10)
    assert res.lambda_max == pytest.approx(lam_ref, rel=1e-12)
    assert res.lambda_max >= n - 1e-9 * n   # Perron root of a positive reciprocal matrix >= n


@settings(HYP, max_examples=100)
@given(logw=st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=15))
def test_consistent_matrix_returns_its_generating_weights(logw: list[float]) -> None:
    w = np.exp(np.asarray(logw))
    w /= w.sum()
    a = np.outer(w, 1.0 / w)          # a_ij = w_i / w_j: consistent by construction
    n = len(w)
    for method in METHODS:
        res = analyse(a, method)
        # exact in exact arithmetic; rounding of a_ij (1e-16 relative) and of the eigensolver
        # on a rank-one matrix stays far below 1e-9
        np.testing.assert_allclose(res.weights, w, rtol=0, atol=1e-9, err_msg=method)
        assert res.lambda_max == pytest.approx(n, abs=1e-9 * n), method
        assert abs(res.cr) <= 1e-9, method
        assert res.consistent


# --------------------------------------------------------------------------------------------
# agreement of the four methods on inconsistent matrices
# --------------------------------------------------------------------------------------------

# Empirical bound, established before writing this test: for 3 <= n <= 15 and perturbed
# consistent matrices (random weights spread up to e^10, log-normal perturbations of all
# entries with sigma 1e-6..3, single/double perturbed entries, random Saaty-scale matrices;
# ~100k samples plus local maximisation), max_i |w_method,i - w_eigen,i| / CR peaked at
# 0.14 (n=3), 0.37 (n=4), 0.98 (n=6), 1.64 (n=8), 2.26 (n=10), 3.98 (n=15): ~0.27 n. The
# ratio stays bounded as CR -> 0 (the sum, geometric and eigen vectors agree to first order in
# the perturbation, and CI is second order), so a linear-in-CR bound is honest. The asserted
# constant 0.5 n leaves a factor ~2 margin. (For n = 3 eigen and geometric coincide exactly.)
def _agreement_bound(n: int, cr: float) -> float:
    return 0.5 * n * cr + 1e-9


@settings(HYP, max_examples=150)
@given(n=st.integers(2, 12), data=st.data())
def test_methods_agree_within_bound_that_shrinks_with_cr(n: int, data: st.DataObject) -> None:
    m = n * (n - 1) // 2
    logw = np.asarray(data.draw(st.lists(st.floats(-2.5, 2.5), min_size=n, max_size=n)))
    sigma = 10.0 ** data.draw(st.floats(-6.0, 0.3))
    eps = np.asarray(data.draw(st.lists(st.floats(-1.0, 1.0), min_size=m, max_size=m)))
    upper = np.exp(logw[:, None] - logw[None, :])[np.triu_indices(n, 1)] * np.exp(sigma * eps)
    a = reciprocal_from_upper(n, list(upper))
    ref = analyse(a, "eigen")
    for method in ("sum", "geometric"):
        res = analyse(a, method)
        diff = float(np.abs(res.weights - ref.weights).max())
        assert diff <= _agreement_bound(n, ref.cr), (method, diff, ref.cr)
        # step-e lambda is >= n for any positive vector (sum of x + 1/x terms)
        assert res.lambda_max >= n - 1e-9 * n
    # power iteration converges to the same Perron vector; stop tolerance 1e-12 per step
    # with contraction |lambda2/lambda1| < 1 leaves an error far below 1e-9
    res = analyse(a, "power")
    np.testing.assert_allclose(res.weights, ref.weights, rtol=0, atol=1e-9)
    assert res.lambda_max == pytest.approx(ref.lambda_max, rel=1e-9)


@settings(HYP, max_examples=60)
@given(n=st.integers(3, 9), data=st.data())
def test_methods_agree_on_random_saaty_scale_matrices(n: int, data: st.DataObject) -> None:
    upper = data.draw(st.lists(st.sampled_from(SAATY), min_size=n * (n - 1) // 2,
                               max_size=n * (n - 1) // 2))
    a = reciprocal_from_upper(n, upper)
    ref = analyse(a, "eigen")
    for method in ("sum", "geometric"):
        diff = float(np.abs(analyse(a, method).weights - ref.weights).max())
        assert diff <= _agreement_bound(n, ref.cr), (method, diff, ref.cr)


# --------------------------------------------------------------------------------------------
# textbook references: Saaty (1990)
# --------------------------------------------------------------------------------------------

# T. L. Saaty, "How to make a decision: The Analytic Hierarchy Process", European Journal of
# Operational Research 48 (1990) 9-26, Table 2: the eight criteria of buying a house (size,
# transportation, neighbourhood, age, yard, modern facilities, general condition, financing).
# Published: priority vector 0.173 0.054 0.188 0.018 0.031 0.036 0.167 0.333,
# lambda_max = 9.669, CI = 0.238, CR = 0.169 (RI(8) = 1.41, the same in the paper's Table 2).
SAATY_HOUSE = ("1,5,3,7,6,6,1/3,1/4; 1/5,1,1/3,5,3,3,1/5,1/7; 1/3,3,1,6,3,4,6,1/5;"
               "1/7,1/5,1/6,1,1/3,1/4,1/7,1/8; 1/6,1/3,1/3,3,1,1/2,1/5,1/6;"
               "1/6,1/3,1/4,4,2,1,1/5,1/6; 3,5,1/6,7,5,5,1,1/2; 4,7,5,8,6,6,2,1")
SAATY_HOUSE_W = [0.173, 0.054, 0.188, 0.018, 0.031, 0.036, 0.167, 0.333]


@pytest.mark.parametrize("method", ["eigen", "power"])
def test_saaty_1990_house_criteria(method: str) -> None:
    res = analyse(SAATY_HOUSE, method)
    # printed to 3 decimals: rounding error <= 0.0005; 0.0006 allows for the half-unit case
    # (0.0175 printed as 0.018) plus float noise
    np.testing.assert_allclose(res.weights, SAATY_HOUSE_W, rtol=0, atol=6e-4)
    assert res.lambda_max == pytest.approx(9.669, abs=6e-4)   # printed to 3 decimals
    assert res.ci == pytest.approx(0.238, abs=6e-4)
    assert res.cr == pytest.approx(0.169, abs=6e-4)
    assert not res.consistent


def test_compose_saaty_1990_table_4() -> None:
    # Saaty (1990) Table 4: criteria weights (Table 2) composed with the houses' local
    # priorities (Table 3) give A 0.396, B 0.341, C 0.263. The printed local columns are
    # rounded (some sum to 0.999 or 1.001), so they are renormalised first; that moves each
    # entry by <= 0.001, and the composite by <= 0.001.
    local = np.array([[0.754, 0.233, 0.754, 0.333, 0.674, 0.747, 0.200, 0.072],
                      [0.181, 0.055, 0.065, 0.333, 0.101, 0.060, 0.400, 0.650],
                      [0.065, 0.713, 0.181, 0.333, 0.226, 0.193, 0.400, 0.278]])
    local /= local.sum(axis=0)
    parent = np.asarray(SAATY_HOUSE_W) / sum(SAATY_HOUSE_W)
    total = compose(parent, local)
    # printed to 3 decimals (0.0005) + renormalisation (<= 0.001)
    np.testing.assert_allclose(total, [0.396, 0.341, 0.263], rtol=0, atol=1.5e-3)
    assert total.sum() == pytest.approx(1.0, abs=1e-12)   # convex combination of unit columns


def test_compose_hand_example_and_validation() -> None:
    # b = 0.25 * (1, 0) + 0.75 * (0.2, 0.8) = (0.4, 0.6), by hand
    total = compose([0.25, 0.75], [[1.0, 0.2], [0.0, 0.8]])
    np.testing.assert_allclose(total, [0.4, 0.6], rtol=0, atol=1e-15)   # exact binary fractions
    with pytest.raises(AHPError, match="local weight column 2 sums to 0.9"):
        compose([0.5, 0.5], [[1.0, 0.2], [0.0, 0.7]])
    with pytest.raises(AHPError, match="2 columns but there are 3 parent weights"):
        compose([0.2, 0.3, 0.5], [[1.0, 0.2], [0.0, 0.8]])
    with pytest.raises(AHPError, match="parent weight vector entry 1 = -0.5 is negative"):
        compose([-0.5, 1.5], [[1.0, 0.2], [0.0, 0.8]])


# --------------------------------------------------------------------------------------------
# the paper's matrices: facts stated in docs/ahp.md
# --------------------------------------------------------------------------------------------


def test_ri_table_is_the_papers() -> None:
    assert RI_PAPER == (0, 0, 0.58, 0.9, 1.12, 1.24, 1.32, 1.41, 1.45, 1.49, 1.52, 1.54, 1.56,
                        1.58, 1.59)


def test_paper_matrices_consistency_as_computed() -> None:
    low, med, high = (analyse(t, "eigen") for t in (A1, A2, A3))
    # A1 as printed fails the paper's own rule (eq 9): CR ~ 0.18, not the printed 0.069
    assert low.cr > CR_LIMIT and low.cr == pytest.approx(0.1797, abs=1e-4)
    # A2 and A3 pass; A3's CR reproduces the printed 0.069, A2's 0.025 the printed "0.026"
    # up to the rounding of lambda to 3.03 (0.03 / 2 / 0.58 = 0.0259); abs 5e-4 covers that
    assert med.consistent and med.cr == pytest.approx(0.026, abs=1.5e-3)
    assert high.consistent and high.cr == pytest.approx(0.069, abs=5e-4)
    # printed lambda 3.03 and 3.08 for A2, A3: two decimals -> 0.005
    assert med.lambda_max == pytest.approx(3.03, abs=5e-3)
    assert high.lambda_max == pytest.approx(3.08, abs=5e-3)
    # A1 ranks J3 > J2 > J1, agreeing with eq (15) in order, not with the printed eigenvector
    assert low.weights[2] > low.weights[1] > low.weights[0]


def test_paper_a3_reproduces_eq15_with_j1_j3_exchanged() -> None:
    w = analyse(A3, "sum").weights
    # eq (15) printed to 2 decimals -> 0.005
    np.testing.assert_allclose(w[[2, 1, 0]], EQ15["high"], rtol=0, atol=5e-3)
    assert abs(w[0] - EQ15["high"][0]) > 0.05       # as printed, J1 differs by ~0.08


def test_matrices_that_reproduce_the_printed_figures() -> None:
    # docs/ahp.md: candidate matrices found by exhaustive search over the 1-9 scale.
    # eq (15) is printed to 2 decimals -> |w - printed| <= 0.005; lambda to 2 decimals.
    low = analyse("1,1/7,1/9;7,1,1/3;9,3,1", "eigen")
    np.testing.assert_allclose(low.weights, EQ15["low"], rtol=0, atol=5e-3)
    assert low.lambda_max == pytest.approx(3.08, abs=5e-3)
    assert low.ci == pytest.approx(0.04, abs=5e-4) and low.cr == pytest.approx(0.069, abs=5e-4)
    med = analyse("1,3,9;1/3,1,5;1/9,1/5,1", "sum")       # A2 with a12, a23 exchanged
    np.testing.assert_allclose(med.weights, EQ15["medium"], rtol=0, atol=5e-3)
    # the Perron root depends only on k = a12 a23 / a13, unchanged by the exchange
    # (the sum method's step-e estimate depends on the vector too, so compare eigen values)
    lam_swapped = analyse("1,3,9;1/3,1,5;1/9,1/5,1", "eigen").lambda_max
    assert lam_swapped == pytest.approx(analyse(A2, "eigen").lambda_max, rel=1e-12)


def test_docs_table_matches_the_tool() -> None:
    doc = (Path(__file__).resolve().parent.parent / "docs" / "ahp.md").read_text()
    for pattern, text in (("low", A1), ("medium", A2), ("high", A3)):
        for method in METHODS:
            r = analyse(text, method)
            row = (f"| {pattern} | {method} | " + " | ".join(f"{x:.4f}" for x in r.weights)
                   + f" | {r.lambda_max:.4f} | {r.ci:.4f} | {r.cr:.4f} | "
                   + ("pass" if r.consistent else "fail") + " |")
            assert row in doc, row        # the figures in the docs are the tool's, to 4 decimals


# --------------------------------------------------------------------------------------------
# presets: configs/ahp/paper.toml
# --------------------------------------------------------------------------------------------


def test_paper_preset_uses_reported_weights() -> None:
    cfg = load_ahp("paper")
    assert cfg.source == "reported" and cfg.method == "sum" and not cfg.allow_inconsistent
    w = pattern_weights(cfg)
    assert set(w) == {"low", "medium", "high"}
    for p, expected in EQ15.items():
        # a TOML float read back and copied: bit-identical
        np.testing.assert_array_equal(w[p], expected)
        assert w[p].shape == (3,)
    w["low"][0] = 99.0                                      # fresh arrays: caller may mutate
    assert pattern_weights(cfg)["low"][0] == 0.05
    # the matrices are kept as printed
    np.testing.assert_allclose(validate_matrix(cfg.matrix["low"]), parse_matrix(A1),
                               rtol=1e-15, atol=0)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "ahp.toml"
    path.write_text(text)
    return path


MATRICES = f'[matrix]\nlow = "{A1}"\nmedium = "{A2}"\nhigh = "{A3}"\n'


def test_inconsistent_matrix_refused_unless_allowed(tmp_path: Path) -> None:
    path = _write(tmp_path, 'source = "matrix"\n' + MATRICES)
    with pytest.raises(ConfigError) as exc:
        load_ahp(path)
    msg = str(exc.value)
    assert str(path) in msg and "matrix.low" in msg and "CR = 0.1889" in msg
    assert "limit 0.1" in msg and "allow_inconsistent" in msg
    cfg = load_ahp(path, enforce_consistency=False)          # as `emt ahp` does
    with pytest.raises(ConfigError, match="matrix.low"):
        pattern_weights(cfg)

    path = _write(tmp_path, 'source = "matrix"\nallow_inconsistent = true\n' + MATRICES)
    w = pattern_weights(load_ahp(path))
    # the 和法 weights of A1 by hand: column sums 15, 41/5, 79/63, so the normalised columns
    # are (1/15, 1/3, 3/5), (1/41, 5/41, 35/41), (7/79, 9/79, 63/79); mean of each row
    ref = np.array([1 / 15 + 1 / 41 + 7 / 79,
                    1 / 3 + 5 / 41 + 9 / 79,
                    3 / 5 + 35 / 41 + 63 / 79]) / 3
    np.testing.assert_allclose(w["low"], ref, rtol=1e-12)   # exact fractions vs float: rounding


def test_consistent_matrix_preset_loads(tmp_path: Path) -> None:
    path = _write(tmp_path, 'source = "matrix"\nmethod = "eigen"\ncriteria = ["a", "b", "c"]\n'
                  '[matrix]\nlow = "1,1/2,1/4;2,1,1/2;4,2,1"\nmedium = [[1, 2], [0.5, 1]]\n'
                  'high = "1,3,1/2;1/3,1,1/6;2,6,1"\n')
    with pytest.raises(ConfigError, match="matrix.medium has order 2 but there are 3 criteria"):
        load_ahp(path)
    path = _write(tmp_path, 'source = "matrix"\nmethod = "eigen"\n[matrix]\n'
                  'low = "1,1/2,1/4;2,1,1/2;4,2,1"\n'
                  'medium = [[1, 2, 4], [0.5, 1, 2], [0.25, 0.5, 1]]\n'
                  'high = "1,3,1/2;1/3,1,1/6;2,6,1"\n')
    w = pattern_weights(load_ahp(path))
    # consistent matrices from weights (1,2,4)/7, (4,2,1)/7, (3,1,6)/10: exact up to rounding
    np.testing.assert_allclose(w["low"], np.array([1, 2, 4]) / 7, atol=1e-12)
    np.testing.assert_allclose(w["medium"], np.array([4, 2, 1]) / 7, atol=1e-12)
    np.testing.assert_allclose(w["high"], np.array([3, 1, 6]) / 10, atol=1e-12)


REST = "medium = [0.67, 0.27, 0.06]\nhigh = [0.15, 0.78, 0.07]"


@pytest.mark.parametrize("body, fragment", [
    (f"[reported]\nlow = [0.05, 0.29, 0.67]\n{REST}", "reported.low"),
    (f"[reported]\nlow = [-0.05, 0.39, 0.66]\n{REST}", "is negative"),
    (f"[reported]\nlow = [0.5, 0.5]\n{REST}", "reported.low has 2 weights but there are 3"),
    ('[reported]\nlow = [0.05, 0.29, 0.66]\nmedium = [0.67, 0.27, 0.06]',
     "missing: high"),
    ('colour = "red"\n[reported]\nlow = [0.05, 0.29, 0.66]', "unknown key 'colour'"),
    ('method = "lsq"', "method"),
    ('[matrix]\nlow = "1,2;1/3,1"', "entry (2, 1) = 1/3"),
    ('[matrix]\nfast = "1,2;1/2,1"', "fast"),
])
def test_bad_presets_are_config_errors(tmp_path: Path, body: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_ahp(_write(tmp_path, body + "\n"))
    assert fragment in str(exc.value)
    assert "\n" not in str(exc.value)


def test_reported_sum_tolerance_is_1e_6(tmp_path: Path) -> None:
    ok = ('[reported]\nlow = [0.05, 0.29, 0.6600005]\nmedium = [0.67, 0.27, 0.06]\n'
          'high = [0.15, 0.78, 0.07]\n')
    load_ahp(_write(tmp_path, ok))                              # off by 5e-7: accepted
    with pytest.raises(ConfigError, match="sums to 1.000002"):
        load_ahp(_write(tmp_path, ok.replace("0.6600005", "0.660002")))   # off by 2e-6


def test_config_analyse_unknown_pattern() -> None:
    cfg = AHPConfig(reported=EQ15)
    with pytest.raises(ConfigError, match="no matrix for pattern 'low'"):
        cfg.analyse("low")


# --------------------------------------------------------------------------------------------
# weights blended over speed (emtmpc.objectives.blended_weights)
# --------------------------------------------------------------------------------------------

W = {k: np.asarray(v) for k, v in EQ15.items()}


def test_step_boundaries_follow_paper() -> None:
    v = np.array([0.0, 34.999, 35.0, 47.0, 60.0, 60.001, 90.0, -10.0])
    got = blended_weights(v, W)
    expected = [W["low"], W["low"], W["medium"], W["medium"], W["medium"], W["high"], W["high"],
                W["low"]]
    # a step selects one stored vector: bit-identical up to 0*x + 1*y arithmetic
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


def test_blend_is_vectorised_and_linear() -> None:
    v = np.array([[30.0, 35.0, 40.0], [55.0, 60.0, 65.0]])
    got = blended_weights(v, W, width_kmh=10.0)
    assert got.shape == (2, 3, 3)
    mid = 0.5 * (W["low"] + W["medium"])
    # ramp endpoints and midpoint, by hand: 30 = 35 - 5 -> low, 35 -> mean, 40 -> medium
    np.testing.assert_allclose(got[0], [W["low"], mid, W["medium"]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[1], [W["medium"], 0.5 * (W["medium"] + W["high"]), W["high"]],
                               rtol=0, atol=1e-15)
    q = blended_weights(32.5, W, width_kmh=10.0)             # a quarter into the ramp
    np.testing.assert_allclose(q, 0.75 * W["low"] + 0.25 * W["medium"], rtol=0, atol=1e-15)
    assert blended_weights(50.0, W).shape == (3,)


@settings(HYP, max_examples=100)
@given(v=st.lists(st.floats(-150, 150), min_size=1, max_size=20), width=st.floats(0, 80))
def test_blend_is_convex_for_any_width(v: list[float], width: float) -> None:
    got = blended_weights(np.asarray(v), W, width_kmh=width)
    # a convex combination of unit-sum nonnegative vectors: sum 1 up to rounding (1e-12),
    # entries >= 0 up to rounding and within the componentwise range of the three vectors
    np.testing.assert_allclose(got.sum(axis=-1), 1.0, rtol=0, atol=1e-12)
    stack = np.stack(list(W.values()))
    assert np.all(got >= stack.min(axis=0) - 1e-12) and np.all(got <= stack.max(axis=0) + 1e-12)


def test_blend_rejects_bad_input() -> None:
    with pytest.raises(EmtError, match="non-finite value nan at flat index 1"):
        blended_weights([10.0, np.nan], W)
    with pytest.raises(AHPError, match=r"weights\['medium'\] sums to 1.1;"):
        blended_weights(10.0, {**W, "medium": np.array([0.7, 0.3, 0.1])})
    with pytest.raises(AHPError, match="no entry 'high'"):
        blended_weights(10.0, {"low": W["low"], "medium": W["medium"]})
    with pytest.raises(ConfigError, match="0 < low_max_kmh < medium_max_kmh"):
        blended_weights(10.0, W, low_max_kmh=60, medium_max_kmh=35)
    with pytest.raises(ConfigError, match="width_kmh must be >= 0"):
        blended_weights(10.0, W, width_kmh=-1)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        cli_main(args)
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def test_cli_json_keys_and_values(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["ahp", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert list(data) == ["low", "medium", "high"]
    for e in data.values():
        assert {"weights", "lambda_max", "ci", "cr", "consistent", "reported_weights",
                "weight_diff"} <= set(e)
        # the diff is computed minus reported; float subtraction only
        np.testing.assert_allclose(np.subtract(e["weights"], e["reported_weights"]),
                                   e["weight_diff"], rtol=0, atol=1e-15)
    assert data["low"]["consistent"] is False and data["medium"]["consistent"] is True
    # matches the library (sum method by default); same computation -> tight tolerance
    assert data["high"]["cr"] == pytest.approx(analyse(A3, "sum").cr, rel=1e-12)


def test_cli_method_and_matrix(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["ahp", "--json", "--method", "eigen", "--matrix", A2], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert list(data) == ["matrix"]
    w_ref, lam_ref = scipy_perron(parse_matrix(A2))
    np.testing.assert_allclose(data["matrix"]["weights"], w_ref, rtol=0, atol=1e-12)
    assert data["matrix"]["lambda_max"] == pytest.approx(lam_ref, rel=1e-12)


def test_cli_table(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["ahp"], capsys)
    assert code == 0, err
    assert "FAIL" in out and "pass" in out and "eq (15)" in out


@pytest.mark.parametrize("args, fragment", [
    (["ahp", "--matrix", "1,1/5,x;5,1,1/7;9,7,1"], "row 1, column 3: token 'x'"),
    (["ahp", "--matrix", "1,2;1/3,1"], "entry (2, 1) = 1/3"),
    (["ahp", "--method", "lsq"], "--method 'lsq' is not one of eigen, sum, geometric, power"),
    (["ahp", "--config", "nosuch"], "ahp 'nosuch': no such file"),
])
def test_cli_bad_input_one_line_exit_2(args: list[str], fragment: str,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(args, capsys)
    assert code == 2
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err
    assert out == ""


def test_cli_bad_matrix_in_a_real_process() -> None:
    proc = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "ahp",
                           "--matrix", "1,1/5;5,one"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "emt: error: --matrix: row 2, column 2: token 'one' is not a number or a fraction "
        "such as 1/7"]
