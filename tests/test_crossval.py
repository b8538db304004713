"""emt crossval's training sets are keyed by content (issue 19, item 4), not by name."""

from __future__ import annotations

from pathlib import Path

from emtmpc.cli.crossval import content_hash, training_set
from emtmpc.resources import resolve, shipped_names


def test_training_set_excludes_the_test_cycle_by_content(tmp_path):
    shipped = shipped_names("cycles")
    text = resolve("cycles", "us06_tracked").read_text()
    # the same cycle under another name, reformatted (t_s 0 -> 0.0, CRLF line ends): same content
    lines = text.splitlines()
    lines[1] = "0.0" + lines[1][lines[1].index(","):]
    copy = tmp_path / "my_trip.csv"
    copy.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    assert copy.read_bytes() != resolve("cycles", "us06_tracked").read_bytes()
    assert content_hash(copy) == content_hash("us06_tracked")
    names = [n for n, _ in training_set(copy)]
    assert names == [n for n in shipped if n != "us06_tracked"]
    # a cycle that is not shipped at all trains on every shipped cycle
    other = tmp_path / "other.csv"
    other.write_text("t_s,speed_kmh,resistance_coeff\n0,0,0.1\n1,1,0.1\n")
    assert [n for n, _ in training_set(other)] == shipped


def test_shipped_cycles_have_distinct_content():
    hashes = [content_hash(n) for n in shipped_names("cycles")]
    assert len(set(hashes)) == len(hashes)


def test_crossval_trains_on_the_pool_it_is_given(tmp_path):
    """``pool`` replaces the shipped cycles as the training set: each row trains on the pool's
    other cycles (a pool cycle of the test cycle's content left out), the MPC and A-ECMS alike,
    and the result depends on the pool (here: two short pieces of the reference cycle as the
    only training data, against the shipped cycles)."""
    from emtmpc.cli.crossval import crossval

    header, *rows = resolve("cycles", "reference").read_text().splitlines()

    def piece(path, first: int, n: int):           # rows first..first+n, timed from 0 again
        body = [f"{k}{r[r.index(','):]}" for k, r in enumerate(rows[first:first + n + 1])]
        path.write_text("\n".join([header, *body]) + "\n")
        return path

    a, b, test = (piece(tmp_path / "a.csv", 0, 300), piece(tmp_path / "b.csv", 600, 300),
                  piece(tmp_path / "test.csv", 1200, 200))
    pool = [str(a), str(b), str(test)]
    doc = crossval([str(test)], "fuel", strategies=("dp", "mpc", "ecms"), pool=pool)
    row = doc["rows"][0]
    assert doc["training_pool"] == pool
    assert [t["cycle"] for t in row["trained_on"]] == [str(a), str(b)]
    assert not row["test_cycle_in_training"]
    shipped = crossval([str(test)], "fuel", strategies=("dp", "ecms"))["rows"][0]
    # the shipped pool: every shipped cycle but the reference, of which the test cycle is a piece
    assert [t["cycle"] for t in shipped["trained_on"]] == [n for n in shipped_names("cycles")
                                                           if n != "reference"]
    # A-ECMS tuned on 600 s of the reference cycle is not A-ECMS tuned on ten cycles
    assert row["metrics"]["ecms"]["fuel_g"] != shipped["metrics"]["ecms"]["fuel_g"]
    # the command: --train and --strategies reach the same comparison, the DP always runs
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "crossval",
                        "--objective", "fuel", "--cycles", str(test), "--train", ",".join(pool),
                        "--strategies", "ecms", "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    cli = json.loads(r.stdout)
    assert cli["strategies"] == ["dp", "ecms"] and cli["training_pool"] == pool
    assert cli["rows"][0]["metrics"]["ecms"]["fuel_g"] == row["metrics"]["ecms"]["fuel_g"]
    # docs/results_schema.md documents every key of the document and of a row
    import re

    text = (Path(__file__).resolve().parent.parent / "docs" / "results_schema.md").read_text()
    section = text[text.index("## The document of `emt crossval --json`"):]
    documented = set(re.findall(r"^\| `(\w+)` \|", section, flags=re.M))
    assert set(doc) | set(row) <= documented, (set(doc) | set(row)) - documented
