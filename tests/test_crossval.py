"""emt crossval's training sets are keyed by content (issue 19, item 4), not by name."""

from __future__ import annotations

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
