"""What the comparison says (issue 21): the objective's own measure against the DP first, the
sentences at the top of the report, no signed zero. Built on hand-made results documents, whose
figures are chosen here, so every expected text is known independently of the code."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from emtmpc.report import comparison_table, dp_gaps, fmt_number, story


def _doc(objective: str = "paper", ecms_sustains: bool = True) -> dict:
    strategies = {
        "dp": {"fuel_g": 53274.0, "fuel_l": 63.80, "fuel_equiv_g": 53151.0, "delta_soc": 0.0099,
               "cost_v": -845.27, "charge_sustaining": True, "charge_value_g_per_kwh": 211.4,
               "shortfall_energy_kwh": 0.0, "controller_errors": 0,
               "step_time_ms": {"median": 0.1, "p99": 1.0}},
        "ecms": {"fuel_g": 45284.0, "fuel_l": 54.23, "fuel_equiv_g": 45252.0,
                 "delta_soc": 0.0026 if ecms_sustains else -0.0300, "cost_v": -751.81,
                 "charge_sustaining": ecms_sustains, "charge_value_g_per_kwh": 211.4,
                 "shortfall_energy_kwh": 0.0, "controller_errors": 0,
                 "step_time_ms": {"median": 0.07, "p99": 0.5}},
    }
    return {"cycle": "reference", "ahp": "paper", "options": {"objective": objective},
            "strategies": strategies, **dp_gaps(strategies)}


def test_gaps_against_an_independent_computation():
    g = dp_gaps(_doc()["strategies"])
    # by hand: (45252 - 53151) / 53151 = -14.861 %; (-751.81 + 845.27) / 845.27 = +11.057 %
    assert g["fuel_equiv_vs_dp_pct"]["ecms"] == pytest.approx(-14.861, abs=1e-3)   # 3 decimals shown above
    assert g["cost_v_vs_dp_pct"]["ecms"] == pytest.approx(11.057, abs=1e-3)
    assert g["cost_v_vs_dp_pct"]["dp"] == 0.0
    assert dp_gaps({"rule": {"cost_v": -1.0}})["cost_v_vs_dp_pct"] == {"rule": None}     # no DP


@pytest.mark.parametrize("objective,lead", [("paper", ["V-cost", "V vs DP %"]),
                                            ("fuel", ["corr. fuel g", "corr. vs DP %"])])
def test_the_objectives_own_measure_leads(objective, lead):
    headers, _rows, _ = comparison_table(_doc(objective), wide=False)
    assert headers[:4] == ["strategy", "fuel L", *lead]
    assert not any("step" in h or h == "fuel g" for h in headers)       # timing only with --wide
    wide, _, _ = comparison_table(_doc(objective), wide=True)
    assert "step median ms" in wide and "fuel g" in wide


def test_not_charge_sustaining_is_marked():
    _, rows, _ = comparison_table(_doc(ecms_sustains=False), wide=False)
    assert [r[0] for r in rows] == ["dp", "ecms *"]


@pytest.mark.parametrize("value,fmt,text", [(-0.0, "+.1f", "0.0"), (-0.04, "+.1f", "0.0"),
                                            (0.04, "+.1f", "0.0"), (-0.06, "+.1f", "-0.1"),
                                            (0.0, "+.4f", "0.0000"), (-3.0, ".0f", "-3"),
                                            (12.5, "+.2f", "+12.50")])
def test_no_signed_zero(value, fmt, text):
    assert fmt_number(value, fmt) == text


def test_story_under_paper():
    lines = story(_doc())
    assert 2 <= len(lines) <= 3
    text = " ".join(lines)
    assert text.startswith("Objective paper")
    assert "V-cost -845.27" in text and "53151 g" in text
    assert "ecms +11.06 % (-14.86 % corrected fuel)" in text        # own measure first
    assert "without beating it" in text                            # why corrected fuel is lower
    assert "Every run sustains charge" in text
    assert "λ = 211.4 g/kWh" in text and "fuel-optimal DP" in text


def test_story_under_fuel_names_who_does_not_sustain_charge():
    text = " ".join(story(_doc("fuel", ecms_sustains=False)))
    assert text.startswith("Objective fuel")
    assert "SOC-corrected fuel: ecms -14.86 % (+11.06 % V-cost)" in text
    assert "without beating it" not in text
    assert "Not charge-sustaining" in text and "ecms (ΔSOC -0.0300)" in text


def test_story_without_a_dp():
    doc = _doc()
    del doc["strategies"]["dp"]
    lines = story({**doc, **dp_gaps(doc["strategies"])})
    assert "no DP ran" in lines[0] and len(lines) == 2


def test_compare_table_is_a_table_at_80_columns(monkeypatch, capsys):
    """Six strategies, one not charge-sustaining, at 80 columns: still a table (not the
    transposed or key/value layout), no line wider than 80."""
    from emtmpc.cli import _common
    from emtmpc.cli.compare import _table

    monkeypatch.setenv("COLUMNS", "80")
    doc = _doc()
    for name in ("mpc", "mpc-oracle", "rule", "rule-paper"):
        doc["strategies"][name] = dict(doc["strategies"]["ecms"])
    doc["strategies"]["mpc-oracle"]["charge_sustaining"] = False
    doc.update(dp_gaps(doc["strategies"]))
    doc["reference"] = {"paper_dp_l": 68.69, "paper_rule_l": 81.38, "paper_saving_pct": 15.59}
    buf = io.StringIO()
    used = []
    real = _common.print_table

    def spy(*a, **k):
        k["console"] = Console(file=buf, width=80, color_system=None)
        used.append(real(*a, **k))

    monkeypatch.setattr("emtmpc.cli.compare.print_table", spy)
    _table(doc, "reference: 1486 stages, vehicle heavy_tracked, estimator truth, objective paper")
    assert used == ["compact"] or used == ["wide"], used
    assert max(len(line) for line in buf.getvalue().splitlines()) <= 80
    assert "mpc-oracle *" in buf.getvalue()
    text = capsys.readouterr().out                 # the sentences and notes below the table
    assert "Objective paper" in text and "λ = 211.4 g/kWh" in text
    assert max(len(line) for line in text.splitlines()) <= 80


@pytest.mark.parametrize("width", range(40, 81))
def test_wrapped_text_never_splits_a_number_from_its_unit(monkeypatch, capsys, width):
    from emtmpc.cli._common import echo_wrapped

    monkeypatch.setenv("COLUMNS", str(width))
    line = ("Against the DP in V-cost: mpc +0.02 % (-0.14 % corrected fuel), mpc-oracle +0.01 % "
            "(+0.13 % corrected fuel); fuel 63.80 L, 53151 g, λ = 211.4 g/kWh, SOC-corrected fuel")
    echo_wrapped(line)
    out = capsys.readouterr().out.splitlines()
    assert all(len(x) <= width for x in out)
    assert not any(x.strip().split()[0] in ("%", "L", "g", "g/kWh") for x in out)   # unit alone
    assert " ".join(x.strip() for x in out) == line            # nothing lost, no hyphen break
