"""The messages of :mod:`emtmpc.messages` as frames of ``configs/can/emt.dbc``, and back.

One place converts SI (inside) to the DBC's edge units (km/h, rpm, kN, kW, ms) and back; cantools
does every bit of packing; :func:`hil.dbc.protect` writes the E2E CRC. The mapping, field by
field:

=====================  ==================  =====================================
message field          DBC message         signal
=====================  ==================  =====================================
PlantStatus.k          every PLANT_*       <Message>_Stage
PlantStatus.v          PLANT_Speed         VehSpeed_kmh
PlantStatus.w_e        PLANT_Speed         EngSpeed_rpm
PlantStatus.speed_valid  PLANT_Speed       SpeedValid
PlantStatus.w_a, w_b   PLANT_Machine       MachASpeed_rpm, MachBSpeed_rpm
PlantStatus.i_batt     PLANT_Battery       BattCurrent_A
PlantStatus.v_batt     PLANT_Battery       BattVoltage_V
PlantStatus.batt_valid   PLANT_Battery     BattValid
DriverDemand.v, a      PLANT_Demand        DemSpeed_kmh, DemAccel_m_s2
DriverDemand.force     PLANT_DemandForce   DemForce_kN
DriverDemand.p_d       PLANT_DemandForce   DemPower_kW
DriverDemand.p_c       PLANT_DemandElec    DemElecPower_kW
DriverDemand.resistance_coeff  PLANT_DemandElec  ResistanceCoeff
DriverDemand.grade_pct PLANT_Grade         Grade_pct
PlantStatus.soc_true   PLANT_Oracle        SocTrue (frame sent only when not None)
PlantStatus.t          PLANT_Clock         Time_s (+ SetMask; the set's last frame)
Command.k              EMS_Command         EMS_Command_Stage
Command.w_e, t_e       EMS_Command         EngSpeedReq_rpm, EngTorqueReq_Nm
Command.source         EMS_Command         CmdSource (code = index in messages.SOURCES)
ControllerDiag.*       EMS_Diag            Stage, SocEst, Pattern, StepTime_ms, DiagSource
=====================  ==================  =====================================

A value outside its signal's [minimum, maximum] is sent saturated at the bound (and counted:
a receiver rejects frames whose values lie outside, which only a faulty or foreign sender
produces). A source name outside ``SOURCES`` is sent as code 0 ("unknown") and decodes as "".
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, cast

import can
import cantools

from emtmpc.errors import CANError
from emtmpc.messages import SOURCES, Command, ControllerDiag, DriverDemand, PlantStatus
from emtmpc.units import KMH_TO_M_S, KW, M_S_TO_KMH, rad_s_to_rpm, rpm_to_rad_s
from hil.dbc import (
    ALIVE,
    CLOCK,
    COMMAND,
    COUNTER_MODULO,
    DIAG,
    RUN,
    RUN_INFO,
    STATUS_SET,
    Database,
    load_database,
    protect,
)

log = logging.getLogger(__name__)

_SOURCE_CODE = {name: i for i, name in enumerate(SOURCES)}
RUN_STATES = ("waiting", "running", "finished", "aborted")
EMS_STATES = ("ready", "running", "stopped")
SPEC_HASH_BITS = 28


def spec_hash28(spec_hash_hex: str) -> int:
    """The low 28 bits of a spec's SHA-256 (what EMS_Alive and PLANT_Run carry)."""
    return int(spec_hash_hex, 16) & ((1 << SPEC_HASH_BITS) - 1)


@dataclass(frozen=True)
class Decoded:
    """One decoded frame: header fields apart, the other signals in DBC units."""

    name: str
    frame_id: int
    counter: int
    stage: int
    values: dict[str, float]


#: per message: the cantools message, its payload signals (name, minimum, maximum) and the names
#: of its CRC, counter and stage signals
_Layout = tuple[cantools.database.can.Message, list[tuple[str, float, float]], tuple[str, str, str]]


class Codec:
    """Encode and decode frames of one node; keeps that node's E2E alive counters.

    ``sender`` is the node this codec transmits for ("EMS" or "PLANT"); its counters start at 0
    and :meth:`restart` sets them back (a restarted node starts over, and announces it with a new
    boot counter so that receivers reset their sequence state).
    """

    def __init__(self, db: Database | None = None, sender: str = "PLANT") -> None:
        self.db = db or load_database()
        self.sender = sender
        self._counter: dict[str, int] = {}
        self.saturated: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self._layouts: dict[str, _Layout] = {}
        #: per frame ID: the cantools message and the names of its CRC, counter and stage
        self._decoders: dict[int, tuple[cantools.database.can.Message, str, str, str]] = {}

    def restart(self) -> None:
        self._counter.clear()

    # ------------------------------------------------------------------ raw frames
    def _layout(self, name: str) -> _Layout:
        """Per message, computed once: the cantools message, its payload signals with their
        ranges, and the names of its three header signals (the hot path builds no strings)."""
        lay = self._layouts.get(name)
        if lay is None:
            m = self.db.message(name)
            head = (f"{name}_CRC", f"{name}_Counter", f"{name}_Stage")
            sigs = [(s.name, -math.inf if s.minimum is None else float(s.minimum),
                     math.inf if s.maximum is None else float(s.maximum))
                    for s in m.signals if s.name not in head]
            lay = self._layouts[name] = (m, sigs, head)
        return lay

    def frame(self, name: str, stage: int, values: dict[str, float], *,
              counter: int | None = None) -> can.Message:
        """One protected frame of message ``name`` for ``stage`` (values in DBC units). The
        alive counter advances unless ``counter`` is given.

        Every value is checked here (finite, inside the signal's range, else saturated and
        counted; the stage and counter inside their fields), so cantools encodes with
        ``strict=False``: its own check of the same ranges cost two thirds of the encoding
        (``benchmarks/hil_micro.py``), and the bytes are the same."""
        m, sigs, (crc_name, counter_name, stage_name) = self._layout(name)
        if not 0 <= int(stage) <= 0xFFFF:
            raise CANError(f"{name}: stage {stage} outside the 16-bit stage counter (0..65535)")
        if counter is None:
            counter = self._counter.get(name, 0)
            self._counter[name] = (counter + 1) % COUNTER_MODULO
        elif not 0 <= int(counter) <= 0xF:
            raise CANError(f"{name}: counter {counter} outside the 4-bit alive counter (0..15)")
        data: dict[str, float] = {crc_name: 0, counter_name: counter, stage_name: int(stage)}
        for sname, lo, hi in sigs:
            v = float(values.get(sname, 0))
            if not math.isfinite(v):
                raise CANError(f"{name}.{sname} of stage {stage} is {v}: not encodable")
            if v < lo or v > hi:
                self.saturated[name] += 1
                if sum(self.saturated.values()) <= 5:
                    log.warning("stage %d: %s.%s = %g outside %g..%g: sent saturated", stage, name,
                                sname, v, lo, hi)
                v = min(max(v, lo), hi)
            data[sname] = v
        payload = bytearray(m.encode(data, strict=False))
        protect(payload, m.frame_id)
        self.sent[name] += 1
        return can.Message(arbitration_id=m.frame_id, data=payload, is_extended_id=False)

    def decode(self, msg: can.Message) -> Decoded:
        """Decode ``msg`` (known ID, 8 bytes; checks nothing else: see :mod:`hil.receive`)."""
        fid = msg.arbitration_id
        known = self._decoders.get(fid)
        if known is None:
            m = self.db.by_id.get(fid)
            if m is None:
                raise CANError(f"frame 0x{fid:X} is not in {self.db.path.name}")
            known = self._decoders[fid] = (m, *self._layout(m.name)[2])
        m, crc_name, counter_name, stage_name = known
        if len(msg.data) != m.length:
            raise CANError(f"{m.name}: {len(msg.data)} bytes, expected {m.length}")
        vals = cast("dict[str, Any]", m.decode_simple(bytes(msg.data), False, True))
        counter = int(vals.pop(counter_name))
        stage = int(vals.pop(stage_name))
        del vals[crc_name]
        return Decoded(name=m.name, frame_id=fid, counter=counter, stage=stage, values=vals)

    # ------------------------------------------------------------------ plant status
    def status_frames(self, status: PlantStatus) -> list[can.Message]:
        """The status set of stage ``status.k``: the frames of ``STATUS_SET`` that apply, then
        PLANT_Clock (its SetMask names the frames sent before it)."""
        k, d = status.k, status.demand
        values = {
            "PLANT_Speed": {"VehSpeed_kmh": status.v * M_S_TO_KMH,
                            "EngSpeed_rpm": rad_s_to_rpm(status.w_e),
                            "SpeedValid": int(bool(status.speed_valid))},
            "PLANT_Machine": {"MachASpeed_rpm": rad_s_to_rpm(status.w_a),
                              "MachBSpeed_rpm": rad_s_to_rpm(status.w_b)},
            "PLANT_Battery": {"BattCurrent_A": status.i_batt, "BattVoltage_V": status.v_batt,
                              "BattValid": int(bool(status.batt_valid))},
            "PLANT_Demand": {"DemSpeed_kmh": d.v * M_S_TO_KMH, "DemAccel_m_s2": d.a},
            "PLANT_DemandForce": {"DemForce_kN": d.force / 1000.0, "DemPower_kW": d.p_d / KW},
            "PLANT_DemandElec": {"DemElecPower_kW": d.p_c / KW,
                                 "ResistanceCoeff": d.resistance_coeff},
            "PLANT_Grade": {"Grade_pct": d.grade_pct},
        }
        if status.soc_true is not None:
            values["PLANT_Oracle"] = {"SocTrue": float(status.soc_true)}
        frames, mask = [], 0
        for bit, name in enumerate(STATUS_SET):
            if name in values:
                frames.append(self.frame(name, k, values[name]))
                mask |= 1 << bit
        frames.append(self.frame(CLOCK, k, {"Time_s": status.t, "SetMask": mask}))
        return frames

    @staticmethod
    def expected_set(mask: int) -> frozenset[str]:
        return frozenset(name for bit, name in enumerate(STATUS_SET) if mask >> bit & 1)

    @staticmethod
    def status_from(parts: dict[str, Decoded], clock: Decoded) -> PlantStatus:
        """The status of one complete set (``parts`` holds every frame SetMask names)."""
        sp, ma, ba = (parts[n].values for n in ("PLANT_Speed", "PLANT_Machine", "PLANT_Battery"))
        de, df, dl, gr = (parts[n].values for n in ("PLANT_Demand", "PLANT_DemandForce",
                                                    "PLANT_DemandElec", "PLANT_Grade"))
        oracle = parts.get("PLANT_Oracle")
        demand = DriverDemand(v=de["DemSpeed_kmh"] * KMH_TO_M_S, a=de["DemAccel_m_s2"],
                              force=df["DemForce_kN"] * 1000.0, p_d=df["DemPower_kW"] * KW,
                              p_c=dl["DemElecPower_kW"] * KW, grade_pct=gr["Grade_pct"],
                              resistance_coeff=dl["ResistanceCoeff"])
        return PlantStatus(k=clock.stage, t=clock.values["Time_s"],
                           v=sp["VehSpeed_kmh"] * KMH_TO_M_S, w_e=rpm_to_rad_s(sp["EngSpeed_rpm"]),
                           w_a=rpm_to_rad_s(ma["MachASpeed_rpm"]),
                           w_b=rpm_to_rad_s(ma["MachBSpeed_rpm"]),
                           i_batt=ba["BattCurrent_A"], v_batt=ba["BattVoltage_V"],
                           batt_valid=bool(ba["BattValid"]), speed_valid=bool(sp["SpeedValid"]),
                           demand=demand,
                           soc_true=None if oracle is None else oracle.values["SocTrue"])

    # ------------------------------------------------------------------ controller reply
    def reply_frames(self, command: Command, diag: ControllerDiag | None) -> list[can.Message]:
        """EMS_Command, then EMS_Diag (the controller's end-of-step marker) when given."""
        frames = [self.frame(COMMAND, command.k, {
            "EngSpeedReq_rpm": rad_s_to_rpm(command.w_e), "EngTorqueReq_Nm": command.t_e,
            "CmdSource": self._source_code(command.source)})]
        if diag is not None:
            soc = diag.soc_est if math.isfinite(diag.soc_est) else 0.0
            frames.append(self.frame(DIAG, diag.k, {
                "SocEst": soc, "Pattern": int(diag.pattern),
                "DiagSource": self._source_code(diag.source),
                "StepTime_ms": diag.step_time_s * 1e3 if math.isfinite(diag.step_time_s) else 0.0}))
        return frames

    def _source_code(self, source: str) -> int:
        code = _SOURCE_CODE.get(source)
        if code is None:
            self.saturated["source"] += 1
            return 0
        return code

    @staticmethod
    def command_from(dec: Decoded) -> Command:
        v = dec.values
        return Command(w_e=rpm_to_rad_s(v["EngSpeedReq_rpm"]), t_e=v["EngTorqueReq_Nm"],
                       source=SOURCES[int(v["CmdSource"])], k=dec.stage)

    @staticmethod
    def diag_from(dec: Decoded) -> ControllerDiag:
        v = dec.values
        return ControllerDiag(k=dec.stage, soc_est=v["SocEst"], pattern=int(v["Pattern"]),
                              step_time_s=v["StepTime_ms"] * 1e-3,
                              source=SOURCES[int(v["DiagSource"])])

    # ------------------------------------------------------------------ life cycle
    def run_frame(self, state: str, stage: int, *, boot: int, realtime: bool,
                  spec_hash: int) -> can.Message:
        return self.frame(RUN, stage, {"RunState": RUN_STATES.index(state), "PlantBoot": boot % 16,
                                       "RealtimeClock": int(realtime), "PlantSpecHash": spec_hash})

    def run_info_frame(self, stage: int, *, n_stages: int, dt: float) -> can.Message:
        """PLANT_RunInfo: the run's number of stages and its stage length [s] (sent in ms)."""
        ms = float(dt) * 1e3
        whole = round(ms) if abs(ms - round(ms)) < 1e-6 and 1 <= round(ms) <= 0xFFFF else 0
        return self.frame(RUN_INFO, stage, {"RunStages": int(n_stages), "StageTime_ms": whole})

    def alive_frame(self, state: str, stage: int, *, boot: int, sends_diag: bool,
                    spec_hash: int) -> can.Message:
        return self.frame(ALIVE, stage, {"EmsState": EMS_STATES.index(state), "EmsBoot": boot % 16,
                                         "SendsDiag": int(sends_diag), "EmsSpecHash": spec_hash})


@dataclass
class FrameCounts:
    """Per message: frames received, accepted, rejected, lost (counter gaps)."""

    received: Counter[str] = field(default_factory=Counter)
    accepted: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    lost: Counter[str] = field(default_factory=Counter)
