"""The CAN layer's cost per frame and per stage, piece by piece, in one process (no bus).

    python benchmarks/hil_micro.py [--n 2000]

What a lockstep stage pays besides the strategy, measured here on one machine in one run (so
that the ratios hold even on a loaded machine; the absolute figures do not):

* cantools' encoding of one frame with ``strict=True`` (its own range check) and with
  ``strict=False`` (what :class:`hil.codec.Codec` uses: it checks and saturates every value
  itself), and its decoding;
* one protected frame (:meth:`hil.codec.Codec.frame`: values, E2E CRC), a stage's status set;
* the E2E profile 1 check; one AES-128-CMAC; the SecOC authenticator of a whole status set
  (:meth:`hil.secoc.SecOC.secure`) against one authenticator per frame (the earlier protocol);
  the receiver's verification of a status set;
* ``copy.deepcopy`` of a ``can.Message`` (what python-can's ``virtual`` bus does per receiver
  and frame);
* one whole lockstep stage through both endpoints with SecOC and no bus (the plant's status set
  signed, verified and taken by the controller endpoint, whose node is a stub answering at once;
  its acknowledgement and its command with diagnostics signed, verified and taken by the plant
  endpoint): the CAN layer's own CPU per stage, without the transport.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))


def per_call_us(f: Callable[[], object], n: int) -> float:
    f()
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="calls per figure")
    n = ap.parse_args().n

    from emtmpc.messages import DriverDemand, PlantStatus
    from hil.codec import Codec
    from hil.dbc import EMS, PLANT, crc_ok, load_database
    from hil.secoc import SecOC

    db = load_database()
    codec = Codec(sender=PLANT)
    demand = DriverDemand(v=8.0, a=0.3, force=30e3, p_d=240e3, p_c=40e3, grade_pct=0.5,
                          resistance_coeff=0.05)

    def status(k: int) -> PlantStatus:
        return PlantStatus(k=k, t=float(k), v=8.0, w_e=200.0, w_a=100.0, w_b=50.0, i_batt=10.0,
                           v_batt=650.0, batt_valid=True, speed_valid=True, demand=demand,
                           soc_true=None)

    frames = codec.status_frames(status(5))
    m0 = frames[0]
    msg = db.message("PLANT_Speed")
    values = {s.name: 0 for s in msg.signals}
    key = os.urandom(16)
    tx = SecOC(key, PLANT)
    rows = {
        "cantools encode, strict=True": per_call_us(lambda: msg.encode(values, strict=True), n),
        "cantools encode, strict=False": per_call_us(lambda: msg.encode(values, strict=False), n),
        "cantools decode": per_call_us(lambda: msg.decode(bytes(m0.data), decode_choices=False), n),
        "Codec.frame (values, encode, E2E CRC)": per_call_us(
            lambda: codec.frame("PLANT_Speed", 5, {"VehSpeed_kmh": 20, "EngSpeed_rpm": 1500}), n),
        f"status set ({len(frames)} frames)": per_call_us(lambda: codec.status_frames(status(5)), n),
        "E2E profile 1 check": per_call_us(lambda: crc_ok(m0.data, m0.arbitration_id), n),
        "AES-128-CMAC of one frame": per_call_us(
            lambda: tx.mac(1, [(m0.arbitration_id, bytes(m0.data))]), n),
        "SecOC: one authenticator for the status set": per_call_us(lambda: tx.secure(frames), n),
        "SecOC: one authenticator per frame of the set": per_call_us(
            lambda: [tx.secure([f]) for f in frames], n),
        "deepcopy of a can.Message": per_call_us(lambda: copy.deepcopy(m0), n),
    }
    rx = SecOC(key, EMS)
    sets = [tx.secure(codec.status_frames(status(k))) for k in range(n + 1)]
    it = iter(sets)

    def verify() -> None:
        for w in next(it):
            rx.accept(w)

    rows["SecOC: receiving and verifying a status set"] = per_call_us(verify, n)
    rows["one lockstep stage through both endpoints and SecOC, no bus"] = endpoints_stage_us(key, n)
    width = max(map(len, rows))
    print(f"load average {os.getloadavg()[0]:.1f}; microseconds per call, {n} calls each")
    for k, v in rows.items():
        print(f"{k:<{width}}  {v:8.1f}")


def endpoints_stage_us(key: bytes, n: int) -> float:
    """Microseconds of one lockstep stage through both endpoints with SecOC and no bus."""
    from emtmpc.messages import Command, ControllerDiag, DriverDemand, PlantStatus
    from hil.codec import Codec
    from hil.dbc import EMS, PLANT
    from hil.endpoints import ControllerEndpoint, PlantEndpoint
    from hil.secoc import SecOC

    class StubNode:                      # answers at once: only the CAN layer is timed
        last_diag: ControllerDiag | None = None
        realtime = False

        def reset(self) -> None:
            return None

        def step(self, st: PlantStatus) -> Command:
            self.last_diag = ControllerDiag(k=st.k, soc_est=0.6, pattern=1, step_time_s=1e-4,
                                            source="qp")
            return Command(w_e=200.0, t_e=300.0, source="qp", k=st.k)

    plant = PlantEndpoint(Codec(sender=PLANT), 123, authenticated=True)
    acks: list = []
    ctrl = ControllerEndpoint(StubNode(), Codec(sender=EMS), 123,  # type: ignore[arg-type]
                              send_now=acks.append, authenticated=True)
    tx_p, tx_c = SecOC(key, PLANT), SecOC(key, EMS)

    def to_plant(frames: list) -> None:
        for wire in tx_c.secure(frames):
            for f in tx_p.accept(wire):
                plant.on_frame(f)

    def to_controller(frames: list) -> None:
        for wire in tx_p.secure(frames):
            for f in tx_c.accept(wire):
                reply = ctrl.on_frame(f)
                if acks:
                    to_plant(list(acks))
                    acks.clear()
                if reply:
                    to_plant(reply)

    to_plant([ctrl.alive_frame("ready")])
    to_controller([plant.run_frame("running", 0)])
    demand = DriverDemand(v=8.0, a=0.3, force=30e3, p_d=240e3, p_c=40e3, grade_pct=0.5,
                          resistance_coeff=0.05)
    k = iter(range(10**9))

    def stage() -> None:
        i = next(k)
        to_controller(plant.begin(PlantStatus(k=i, t=float(i), v=8.0, w_e=200.0, w_a=100.0,
                                              w_b=50.0, i_batt=10.0, v_batt=650.0,
                                              batt_valid=True, speed_valid=True, demand=demand,
                                              soc_true=None)))
        assert plant.finish("none").command is not None

    return per_call_us(stage, n)


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "hil_micro")
