"""A HIL run's verdicts as JUnit XML (``emt hil run --junit FILE``), one test case per verdict,
so that a CI system shows a HIL run as tests.

The verdicts, each failed with the figures that make it fail:

* ``deadline_misses``: no stage without a valid command in time (the plant's own stops apart);
* ``faults.<class>``: detected as injected, for every fault class (under the real-time clock
  up to two more late frames per deadline miss for ``delayed``, as ``hil.faults_ok``);
* ``lost_frames``: frames lost on the bus (counter gaps) equal the injected losses;
* ``e2e_failures``: frames failing their E2E check equal the injected corruptions;
* ``authentication_failures``: no frame failed authentication (skipped with ``--auth off``);
* ``session_rejections``: no life-cycle frame inconsistent with the session;
* ``controller_errors``: the controller node reported no error;
* ``fuel_vs_inprocess``: lockstep without faults: the fuel within 0.1 % of the same spec's
  in-process run (what CAN quantisation may do, docs/hil.md), else skipped.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

#: the bound on what the DBC's quantisation may do to the fuel of a lockstep run (docs/hil.md)
FUEL_REL_TOL = 1e-3


def verdicts(doc: dict[str, Any], inprocess_fuel_g: float | None = None) -> list[tuple[str, str | None, str]]:
    """(name, failure message or None, "skipped" reason or "") per verdict."""
    h, m = doc["hil"], doc["metrics"]
    out: list[tuple[str, str | None, str]] = []
    own = h["misses_by_reason"].get("plant-stopped", 0)
    misses = h["deadline_misses"] - own
    injected = {k: v["injected"] for k, v in h["faults"].items()}
    expected_misses = sum(injected.values()) > 0
    out.append(("deadline_misses", None if misses == 0 or expected_misses else
                f"{misses} stage(s) without a valid command in time: {h['misses_by_reason']}",
                "faults injected: misses expected" if expected_misses and misses else ""))
    for k, v in h["faults"].items():
        ok = v["injected"] == v["detected"] or (
            k == "delayed" and h["clock"] == "realtime"
            and v["injected"] <= v["detected"] <= v["injected"] + 2 * h["misses_by_reason"].get("timeout", 0))
        out.append((f"faults.{k}", None if ok else
                    f"{v['detected']} detected, {v['injected']} injected", ""))
    lost = sum(x["lost"] for x in h["messages"].values())
    out.append(("lost_frames", None if lost == injected.get("lost", 0) else
                f"{lost} frame(s) lost, {injected.get('lost', 0)} injected", ""))
    crc = h["faults"]["corrupted"]["detected"]
    out.append(("e2e_failures", None if crc == injected.get("corrupted", 0) else
                f"{crc} frame(s) failed their E2E check, {injected.get('corrupted', 0)} injected", ""))
    auth = h.get("auth", {"mode": "off"})
    if auth["mode"] == "on":
        n = auth["unauthenticated_total"]
        out.append(("authentication_failures", None if n == 0 else
                    f"{n} frame(s) failed authentication: {auth['unauthenticated']}", ""))
    else:
        out.append(("authentication_failures", None, "--auth off"))
    sess = h.get("session_rejected", {})
    n_sess = sum(sum(v.values()) for v in sess.values())
    out.append(("session_rejections", None if n_sess == 0 else
                f"{n_sess} life-cycle frame(s) inconsistent with the session: {sess}", ""))
    errs = m.get("controller_errors", 0)
    out.append(("controller_errors", None if errs == 0 else f"{errs} controller error(s)", ""))
    if h["clock"] == "lockstep" and not expected_misses and inprocess_fuel_g is not None:
        rel = abs(m["fuel_g"] - inprocess_fuel_g) / abs(inprocess_fuel_g)
        out.append(("fuel_vs_inprocess", None if rel <= FUEL_REL_TOL else
                    f"fuel {m['fuel_g']:.3f} g against {inprocess_fuel_g:.3f} g in process: "
                    f"{rel:.2e} relative, limit {FUEL_REL_TOL:g}", ""))
    else:
        out.append(("fuel_vs_inprocess", None, "only for lockstep runs without faults"))
    return out


def write_junit(path: str | Path, doc: dict[str, Any], inprocess_fuel_g: float | None = None) -> Path:
    """The verdicts of ``doc`` (an ``emt hil run`` document) as JUnit XML at ``path``."""
    vs = verdicts(doc, inprocess_fuel_g)
    name = f"emt hil run {doc['strategy']} on {doc['cycle']} ({doc['hil']['clock']})"
    suite = ET.Element("testsuite", name=name, tests=str(len(vs)),
                       failures=str(sum(f is not None for _, f, _ in vs)),
                       skipped=str(sum(bool(s) and f is None for _, f, s in vs)),
                       time=f"{doc['hil']['wall_s']:.3f}")
    for case, failure, skipped in vs:
        tc = ET.SubElement(suite, "testcase", classname="emt.hil", name=case, time="0")
        if failure is not None:
            ET.SubElement(tc, "failure", message=failure).text = failure
        elif skipped:
            ET.SubElement(tc, "skipped", message=skipped)
    root = ET.Element("testsuites")
    root.append(suite)
    p = Path(path)
    ET.ElementTree(root).write(p, encoding="utf-8", xml_declaration=True)
    return p
