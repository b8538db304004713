#!/usr/bin/env python3
"""A minimal third-party controller (EMS) for `emt hil plant`, written from
configs/can/emt.dbc and configs/can/PROTOCOL.md alone.

It imports only python-can, cantools, autosar-e2e (``import e2e``) and, for SecOC, cryptography:
nothing of emtmpc. Its strategy is a plain load-following rule (the engine covers the driving
demand above a threshold at a fixed speed band; the battery does the rest). The tests run it
over a whole short cycle against ``emt hil plant``, authenticated and with ``--auth off``.

    python examples/third_party_ems.py --channel ws://127.0.0.1:PORT/ --spec spec.json \
        [--key-file run.key | --auth off] [--dbc configs/can/emt.dbc]

Exit 0 when the plant finishes the run, 1 when it aborts it, 2 on bad input.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from collections import deque
from pathlib import Path

import can
import cantools
import e2e
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

HERE = Path(__file__).resolve().parent
DEFAULT_DBC = HERE.parent / "configs" / "can" / "emt.dbc"
STATUS_SET = ("PLANT_Speed", "PLANT_Machine", "PLANT_Battery", "PLANT_Demand",
              "PLANT_DemandForce", "PLANT_DemandElec", "PLANT_Grade", "PLANT_Oracle")
EMS_STATES = {"ready": 0, "running": 1, "stopped": 2}
RUN_STATES = ("waiting", "running", "finished", "aborted")
CMD_SOURCE_FOREIGN = 0     # PROTOCOL.md: a strategy that is none of emtmpc's sends "unknown"
CMD_SOURCE_HOLD = 9


def spec_hash28(spec_file: Path) -> int:
    """PROTOCOL.md's spec-hash rule: SHA-256 of the spec's canonical JSON (keys sorted, no
    spaces), low 28 bits."""
    canonical = json.dumps(json.loads(spec_file.read_text()), sort_keys=True, separators=(",", ":"))
    return int(hashlib.sha256(canonical.encode()).hexdigest(), 16) & ((1 << 28) - 1)


class SecOC:
    """PROTOCOL.md, "Authentication": one authenticator after each group of frames sent at
    once, covering them all."""

    def __init__(self, key: bytes, db) -> None:
        self.alg = algorithms.AES(key)
        self.tx_auth = db.get_message_by_name("EMS_Auth")
        self.rx_auth = db.get_message_by_name("PLANT_Auth")
        self.tx_fv = 0                      # authenticators sent
        self.rx_fv = 0                      # freshness of the last group accepted
        self.pending: deque = deque(maxlen=64)   # PLANT frames waiting for their authenticator
        self.rejected = 0

    def mac(self, fv: int, frames: list) -> int:
        c = cmac.CMAC(self.alg)
        c.update(fv.to_bytes(8, "big") + len(frames).to_bytes(1, "big")
                 + b"".join(m.arbitration_id.to_bytes(2, "big") + bytes(m.data) for m in frames))
        return int.from_bytes(c.finalize()[:4], "big")

    def authenticator(self, frames: list) -> can.Message:
        """The authenticator of ``frames`` (sent right before it, in this order)."""
        self.tx_fv += 1
        fv = self.tx_fv
        data = self.tx_auth.encode({"EMS_Auth_LinkId": frames[-1].arbitration_id,
                                    "EMS_Auth_Count": len(frames),
                                    "EMS_Auth_Freshness": fv & 0xFFFF,
                                    "EMS_Auth_Mac": self.mac(fv, frames)})
        return can.Message(arbitration_id=self.tx_auth.frame_id, data=data, is_extended_id=False)

    def accept(self, msg: can.Message) -> list:
        """The PLANT frames an authenticator verifies, in order (none meanwhile). This node
        tries only the plain group: the Count frames right before the newest one with ID
        LinkId (a frame another node slips in between costs it that group)."""
        if msg.arbitration_id != self.rx_auth.frame_id:
            self.pending.append(msg)
            return []
        v = self.rx_auth.decode(bytes(msg.data))
        link, count = v["PLANT_Auth_LinkId"], v["PLANT_Auth_Count"]
        tv, mac = v["PLANT_Auth_Freshness"], v["PLANT_Auth_Mac"]
        fv = (self.rx_fv & ~0xFFFF) | tv
        if fv <= self.rx_fv:
            fv += 0x10000
        q = list(self.pending)
        ends = [i for i in range(len(q) - 1, -1, -1) if q[i].arbitration_id == link]
        if ends and ends[0] + 1 >= count >= 1:
            end = ends[0]
            group = q[end + 1 - count:end + 1]
            if self.mac(fv, group) == mac:
                self.rejected += end + 1 - count          # older frames never authenticated
                self.pending = deque(q[end + 1:], maxlen=64)
                self.rx_fv = fv
                return group
        self.rejected += 1
        return []


class ThirdPartyEMS:
    def __init__(self, bus: can.BusABC, db, spec_hash: int, secoc: SecOC | None) -> None:
        self.bus, self.db, self.spec_hash, self.secoc = bus, db, spec_hash, secoc
        self.counter: dict[str, int] = {}
        self.plant_ids = {m.frame_id for m in db.messages if "PLANT" in m.senders}
        self.parts: dict[str, dict] = {}
        self.collecting = -1
        self.closed = -1
        self.started = False
        self.realtime = False
        self.end = ""
        self.last_cmd: tuple[float, float] | None = None
        self.answered = self.held = self.skipped = 0

    # -------------------------------------------------------------- frames out
    def send(self, *frames: tuple[str, int, dict]) -> None:
        """Each (message, stage, values): cantools encodes every value, the alive counter
        included, with CRC 0; then the E2E profile 1 CRC is written over it
        (increment_counter=False: the counter is already encoded). The frames go out in order;
        with SecOC one authenticator follows, covering them all."""
        msgs = [self.frame(*f) for f in frames]
        for msg in msgs:
            self.bus.send(msg)
        if self.secoc is not None:
            self.bus.send(self.secoc.authenticator(msgs))

    def frame(self, name: str, stage: int, values: dict) -> can.Message:
        m = self.db.get_message_by_name(name)
        c = self.counter.get(name, 0)
        self.counter[name] = (c + 1) % 15
        data = {f"{name}_CRC": 0, f"{name}_Counter": c, f"{name}_Stage": stage}
        data.update({s.name: 0 for s in m.signals if s.name not in data})
        data.update(values)
        payload = bytearray(m.encode(data))
        e2e.p01.e2e_p01_protect(payload, m.frame_id, data_id_mode=e2e.p01.E2E_P01_DATAID_BOTH,
                                increment_counter=False)
        return can.Message(arbitration_id=m.frame_id, data=payload, is_extended_id=False)

    def alive(self, state: str, stage: int) -> None:
        self.send(("EMS_Alive", stage, {"EmsState": EMS_STATES[state], "EmsBoot": 0,
                                        "SendsDiag": 1, "EmsSpecHash": self.spec_hash}))

    # -------------------------------------------------------------- frames in
    def checked(self, msg: can.Message) -> dict | None:
        """PROTOCOL.md's checks: a PLANT frame of the DBC's length passing its E2E CRC, with
        a counter below 15, whose values lie within the DBC ranges; else None."""
        if msg.arbitration_id not in self.plant_ids:
            return None
        m = self.db.get_message_by_frame_id(msg.arbitration_id)
        if len(msg.data) != m.length or not e2e.p01.e2e_p01_check(
                bytearray(msg.data), m.frame_id, data_id_mode=e2e.p01.E2E_P01_DATAID_BOTH):
            return None
        v = m.decode(bytes(msg.data), decode_choices=False)
        if v[f"{m.name}_Counter"] == 15:
            return None
        for s in m.signals:
            half = s.scale / 2
            if not s.minimum - half <= v[s.name] <= s.maximum + half:
                return None
        return {"name": m.name, "stage": v[f"{m.name}_Stage"], **v}

    def on_frame(self, f: dict, newest_clock: int) -> None:
        name, k = f["name"], f["stage"]
        if name == "PLANT_RunInfo":
            return                              # the run's length: this node does not need it
        if name == "PLANT_Run":
            if f["PlantSpecHash"] != self.spec_hash:
                return                          # another run's plant: not this session
            state = RUN_STATES[f["RunState"]] if f["RunState"] < 4 else ""
            if state == "running":
                self.started, self.realtime = True, bool(f["RealtimeClock"])
            elif state in ("finished", "aborted") and self.started:
                self.end = state
            return
        if k <= self.closed:
            return                              # late: that stage is closed
        if k > self.collecting:
            self.collecting, self.parts = k, {}
        if name != "PLANT_Clock":
            self.parts[name] = f
            return
        need = {n for i, n in enumerate(STATUS_SET) if f["SetMask"] >> i & 1}
        self.closed = k
        if self.realtime and k < newest_clock:
            self.skipped += 1                   # overtaken by a newer set: past its deadline
            return
        if not need <= set(self.parts):
            if self.last_cmd is not None:       # incomplete: repeat the last command (hold)
                self.held += 1
                self.reply(k, *self.last_cmd, CMD_SOURCE_HOLD)
            return
        self.alive("running", k)                # "working on stage k"
        self.reply(k, *self.strategy(self.parts), CMD_SOURCE_FOREIGN)
        self.answered += 1

    @staticmethod
    def strategy(parts: dict) -> tuple[float, float]:
        """Engine speed [rpm] and torque [N m]: idle below 60 kW of demand, else the engine
        carries the demand (plus the electric load) at 1200-2000 rpm; below 45 % SOC (if the
        plant sends it) it carries 20 % more to recharge."""
        p_kw = parts["PLANT_DemandForce"]["DemPower_kW"] + parts["PLANT_DemandElec"]["DemElecPower_kW"]
        soc = parts.get("PLANT_Oracle", {}).get("SocTrue", 0.6)
        if soc < 0.45:
            p_kw *= 1.2
        if p_kw < 60.0:
            return 800.0, 0.0
        rpm = min(2000.0, 1200.0 + 1.2 * p_kw)
        torque = min(3000.0, p_kw * 1e3 / (rpm * math.pi / 30))
        return rpm, torque

    def reply(self, k: int, rpm: float, torque: float, source: int) -> None:
        self.last_cmd = (rpm, torque)
        self.send(("EMS_Command", k, {"EngSpeedReq_rpm": rpm, "EngTorqueReq_Nm": torque,
                                      "CmdSource": source}),
                  ("EMS_Diag", k, {"SocEst": 0.0, "Pattern": 0, "DiagSource": source,
                                   "StepTime_ms": 0.0}))

    # -------------------------------------------------------------- the loop
    def run(self, idle_timeout_s: float = 120.0) -> str:
        next_beat, last_heard = 0.0, time.monotonic()
        while not self.end:
            now = time.monotonic()
            if not self.started and now >= next_beat:
                self.alive("ready", 0)
                next_beat = now + 0.1
            batch = []
            msg = self.bus.recv(0.05)
            while msg is not None:
                frames = [msg]
                if self.secoc is not None:
                    frames = self.secoc.accept(msg) if msg.arbitration_id in self.plant_ids else []
                for m in frames:
                    f = self.checked(m)
                    if f is not None:
                        batch.append(f)
                msg = self.bus.recv(0.0)
            if batch:
                last_heard = time.monotonic()
            elif time.monotonic() - last_heard > idle_timeout_s:
                raise SystemExit(f"third_party_ems: nothing from the plant for {idle_timeout_s} s")
            newest = max([f["stage"] for f in batch if f["name"] == "PLANT_Clock"], default=-1)
            for f in batch:
                self.on_frame(f, newest)
        self.alive("stopped", max(self.closed, 0))
        return self.end


def load_key(path: Path) -> bytes:
    st = path.stat()
    if st.st_mode & 0o077:
        raise SystemExit(f"third_party_ems: --key-file {path}: readable by others (chmod 600)")
    raw = path.read_bytes()
    key = raw if len(raw) == 16 else bytes.fromhex(raw.decode().strip())
    if len(key) != 16:
        raise SystemExit(f"third_party_ems: --key-file {path}: not a 16-byte key")
    return key


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interface", default="remote")
    ap.add_argument("--channel", required=True)
    ap.add_argument("--spec", type=Path, required=True, help="the run spec in emtmpc's JSON form")
    ap.add_argument("--dbc", type=Path, default=DEFAULT_DBC)
    ap.add_argument("--auth", choices=("on", "off"), default="on")
    ap.add_argument("--key-file", type=Path)
    args = ap.parse_args(argv)
    if args.auth == "on" and args.key_file is None:
        print("third_party_ems: --auth on needs --key-file", file=sys.stderr)
        return 2
    db = cantools.database.load_file(str(args.dbc))
    secoc = SecOC(load_key(args.key_file), db) if args.auth == "on" else None
    with can.Bus(interface=args.interface, channel=args.channel) as bus:
        node = ThirdPartyEMS(bus, db, spec_hash28(args.spec), secoc)
        end = node.run()
    print(json.dumps({"end": end, "answered": node.answered, "held": node.held,
                      "skipped": node.skipped,
                      "unauthenticated": secoc.rejected if secoc is not None else None}))
    return 0 if end == "finished" else 1


if __name__ == "__main__":
    sys.exit(main())
