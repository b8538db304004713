"""The HTML report (issue 15): one self-contained file, checked in a real browser.

The report is built from a short closed-loop run (the first 200 s of the reference cycle, the
rule-based strategy) and its results.json document. Headless Chromium (Debian's ``chromium``,
installed by ``.ci/run``) loads it through playwright with the network cut off; the test is
skipped, with the reason, where Chromium or playwright cannot be found.
"""

from __future__ import annotations

import io
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from _util import short_cycle

from emtmpc.context import make_context
from emtmpc.report import (
    OBJECTIVES,
    PLOT_IDS,
    comparison_table,
    j_per_pattern,
    provenance,
    render_report,
)
from emtmpc.sim.loop import run_on_context

CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """`emt compare --report` as a user runs it, on the first 200 s of the reference cycle; the
    report is the one the command wrote, results.json its own."""
    from emtmpc.cli import main

    cyc = short_cycle(tmp_path_factory.mktemp("cyc"), 200)
    out = tmp_path_factory.mktemp("report")
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--cycle", str(cyc), "--strategies", "rule", "--out", str(out), "--report"])
    assert exc.value.code == 0
    ctx = make_context(cyc)
    results = {"rule": run_on_context(ctx, "rule")}
    doc = json.loads((out / "results.json").read_text())
    for png in ("soc.png", "powers.png", "engine_map.png"):   # the quick-look PNGs beside it
        (out / png).unlink()
    return {"ctx": ctx, "results": results, "doc": doc, "path": out / "report.html", "dir": out}


# ------------------------------------------------------------------------ without a browser
def test_report_is_one_file_without_external_references(run):
    import plotly.offline

    text = run["path"].read_text(encoding="utf-8")
    assert sorted(p.name for p in run["dir"].iterdir()) == ["report.html", "results.json"]
    bundle = plotly.offline.get_plotlyjs()
    assert text.count(bundle) == 1            # plotly.js inside, once
    own = text.replace(bundle, "")            # (the bundle names its CDN in unused defaults)
    # nothing loaded from elsewhere: no script/link/img with a src or href, no URL at all
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)\s*=", own, re.IGNORECASE)
    assert not re.search(r"https?://", own), re.search(r".{60}https?://.{60}", own)
    for pid in PLOT_IDS:
        assert f'id="{pid}"' in text


def test_j_per_pattern_accepts_the_list_and_the_named_form():
    bare = {"j_mean_per_pattern": {"low": [0.1, -0.7, -0.8], "medium": None, "high": [0.2, -0.6, -0.9]}}
    named = {"j_mean_per_pattern": {"low": {"J1": 0.1, "J2": -0.7, "J3": -0.8}, "medium": None,
                                    "high": {"J1": 0.2, "J2": -0.6, "J3": -0.9}}}
    expected = {"low": {"J1": 0.1, "J2": -0.7, "J3": -0.8}, "high": {"J1": 0.2, "J2": -0.6, "J3": -0.9}}
    assert j_per_pattern(bare) == expected
    assert j_per_pattern(named) == expected
    assert [k for k, _ in OBJECTIVES] == ["J1", "J2", "J3"]


def test_comparison_table_leaves_out_what_no_strategy_has(run):
    headers, rows, cols = comparison_table(run["doc"])
    keys = [c.key for c in cols]
    # no DP among the runs: the "vs DP" columns have no figure and are left out
    assert "fuel_vs_dp_pct" not in keys and "fuel_equiv_vs_dp_pct" not in keys
    assert {"fuel_g", "fuel_l", "fuel_equiv_g", "cost_v", "step_median_ms"} <= set(keys)
    assert rows[0][0] == "rule" and len(rows[0]) == len(headers)


def test_figures_the_lead_may_add_are_rendered(run):
    doc = dict(run["doc"])
    doc["provenance"] = {"version": "9.9.9", "commit": "abc123", "spec_hash": "feedbeef42",
                         "created_utc": "2030-01-02T03:04:05Z"}
    doc["some_new_block"] = {"answer_key": 42}
    doc["strategies"] = {"rule": {**doc["strategies"]["rule"], "startup_ms": 1234.5}}
    text = render_report(doc, run["results"], model=run["ctx"].model)
    for needle in ("feedbeef42", "2030-01-02T03:04:05Z", "some_new_block", "answer_key",
                   "1234.5"):
        assert needle in text, needle
    # provenance is taken from results.json when present, not recomputed
    assert "results.json has no provenance block" not in text


def test_provenance_fields():
    import datetime as dt

    from emtmpc import __version__

    p = provenance(spec_hash="x1")
    assert p["version"] == __version__ and p["spec_hash"] == "x1"
    when = dt.datetime.strptime(p["created_utc"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.UTC)
    # written just now: within a minute of the test's clock (generous for a loaded machine)
    assert abs((dt.datetime.now(dt.UTC) - when).total_seconds()) < 60
    assert p["commit"] is None or re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", p["commit"])


# ----------------------------------------------------------------------------- in a browser
def _chromium() -> str:
    path = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
    if path is None:
        pytest.skip("headless Chromium not found (Debian package 'chromium'; .ci/run installs it)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install '.[test]')")
    return path


def _nonblank(png: bytes) -> tuple[float, int]:
    """Share of pixels that differ from the most common colour, and the number of colours."""
    from matplotlib.image import imread

    img = imread(io.BytesIO(png), format="png")[..., :3]
    flat = np.round(img.reshape(-1, 3) * 255).astype(np.int32)
    codes = flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]
    values, counts = np.unique(codes, return_counts=True)
    return 1.0 - counts.max() / codes.size, values.size


@pytest.fixture(scope="module")
def page(run):
    exe = _chromium()
    from playwright.sync_api import sync_playwright

    url = run["path"].resolve().as_uri()
    events = {"console": [], "pageerror": [], "requests": []}
    with sync_playwright() as pw:
        # playwright gives every launch a fresh temporary profile (its own --user-data-dir)
        browser = pw.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_FLAGS)
        try:
            pg = browser.new_page(viewport={"width": 1400, "height": 1000})
            pg.on("console", lambda m: events["console"].append((m.type, m.text)))
            pg.on("pageerror", lambda e: events["pageerror"].append(str(e)))

            def route(r):          # offline: the report file only, every other request refused
                if r.request.url == url:
                    r.continue_()
                else:
                    events["requests"].append(r.request.url)
                    r.abort()

            pg.route("**/*", route)
            pg.goto(url, wait_until="load", timeout=120_000)
            pg.wait_for_function(
                "ids => ids.every(id => { const g = document.getElementById(id);"
                " return g && g._fullLayout && g.querySelector('.main-svg'); })",
                arg=list(PLOT_IDS), timeout=60_000)
            yield pg, events
        finally:
            browser.close()


def test_browser_no_console_errors_and_no_network(page):
    _, events = page
    errors = [text for kind, text in events["console"] if kind == "error"]
    assert errors == [] and events["pageerror"] == []
    assert events["requests"] == []


@pytest.mark.parametrize("pid", PLOT_IDS)
def test_browser_each_plot_rendered(page, pid):
    pg, _ = page
    el = pg.locator(f"#{pid}")
    assert el.count() == 1
    n_traces = pg.evaluate(f"document.getElementById('{pid}')._fullData.length")
    assert n_traces >= 1
    box = el.bounding_box()
    assert box is not None and box["width"] > 300 and box["height"] > 200
    share, colours = _nonblank(el.screenshot())
    # a rendered plot has axes, grid, traces and text: well over 1 % of its pixels off the
    # background and dozens of colours (anti-aliasing); an empty div is one flat colour
    assert share > 0.01 and colours > 20, (share, colours)


def test_browser_table_shows_the_figures_of_results_json(page, run):
    pg, _ = page
    doc = json.loads((run["dir"] / "results.json").read_text())
    m = doc["strategies"]["rule"]
    expected = {  # key in the table -> (value from results.json, decimals printed)
        "fuel_g": (m["fuel_g"], 0), "fuel_l": (m["fuel_l"], 2), "fuel_equiv_g": (m["fuel_equiv_g"], 0),
        "delta_soc": (m["delta_soc"], 4), "cost_v": (m["cost_v"], 2),
        "shortfall_energy_kwh": (m["shortfall_energy_kwh"], 3),
        "controller_errors": (m["controller_errors"], 0),
        "step_median_ms": (m["step_time_ms"]["median"], 2), "step_p99_ms": (m["step_time_ms"]["p99"], 2),
    }
    row = pg.locator("#comparison-table tbody tr", has_text="rule")
    assert row.count() == 1
    for key, (value, decimals) in expected.items():
        cell = row.locator(f'td[data-key="{key}"]').inner_text().strip()
        assert "…" not in cell
        # the printed figure is the results.json value rounded to its printed decimals:
        # within half a unit of the last digit (plus float noise)
        assert math.isclose(float(cell), value, abs_tol=0.5 * 10 ** -decimals + 1e-9), (key, cell, value)
    # the definitions of V-cost and SOC-corrected fuel are on the page, with their direction
    text = pg.locator("#comparison").inner_text()
    assert "comprehensive objective V" in text and "lower is better" in text
    # SOC-corrected fuel defined as computed: the DP's marginal value of charge, its figure
    assert "marginal value of charge of the fuel-optimal DP" in text and "γ1" not in text
    lam = doc["strategies"]["rule"]["charge_value_g_per_kwh"]
    assert f"λ = {lam:.1f} g/kWh" in text


def test_report_opens_with_the_story_and_the_objective(run):
    """The sentences generated from the results come first, before any table (issue 21)."""
    from emtmpc.report import story

    text = run["path"].read_text(encoding="utf-8")
    body = text.split("<body>", 1)[1]
    assert body.index('id="story"') < body.index('id="comparison"') < body.index('id="provenance"')
    assert "objective <b>paper</b>" in body
    import html as _html

    for sentence in story(run["doc"]):
        assert _html.escape(sentence, quote=True) in body
