"""CAN database, codec, E2E and the receivers' verdicts (issue 11, items 1 and 6), without nodes.

Reference values come from independent computations: the E2E profile 1 CRC from a bit-wise
CRC-8 (SAE J1850) written here, quantisation bounds from the DBC's scale (half a step), fault
counts from the profile.
"""

from __future__ import annotations

import itertools
import math

import can
import pytest

from emtmpc.errors import CANError, ConfigError
from emtmpc.messages import SOURCES, Command, DriverDemand, PlantStatus
from emtmpc.units import KMH_TO_M_S, RPM_TO_RAD_S
from hil.codec import Codec
from hil.dbc import CLOCK, COMMAND, COUNTER_MODULO, EMS, PLANT, STATUS_SET, crc_ok, load_database
from hil.faults import FaultProfile, FrameFaults, NodeStop, TxFaults, schedule
from hil.receive import FRAME_FAULTS, Receiver


def crc8_sae_j1850(data: bytes, crc: int = 0x00) -> int:
    """Bit-wise CRC-8, polynomial 0x1D: E2E profile 1 runs it over data ID low byte, data ID
    high byte (E2E_P01_DATAID_BOTH) and the frame without its CRC byte, start value 0."""
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _status(k: int = 7, soc: float | None = 0.5123456) -> PlantStatus:
    d = DriverDemand(v=12.345, a=-0.678, force=-45678.9, p_d=-563_890.0, p_c=123_456.0,
                     grade_pct=-2.78, resistance_coeff=0.0262)
    return PlantStatus(k=k, t=float(k), v=12.3, w_e=300.0, w_a=-456.7, w_b=234.5, i_batt=-321.09,
                       v_batt=667.89, batt_valid=True, speed_valid=True, demand=d, soc_true=soc)


def test_dbc_follows_the_e2e_convention():
    db = load_database()
    assert {n.name for n in db.db.nodes} == {EMS, PLANT}
    for m in db.db.messages:
        if m.frame_id in db.auth_ids:       # the SecOC authenticators: no E2E (the MAC covers them)
            continue
        sig = {s.name: s for s in m.signals}
        assert (sig[f"{m.name}_CRC"].start, sig[f"{m.name}_CRC"].length) == (0, 8)
        assert (sig[f"{m.name}_Counter"].start, sig[f"{m.name}_Counter"].length) == (8, 4)
        assert sig[f"{m.name}_Stage"].length >= 16      # 1486+ stages on the reference cycle
    # the source value tables are messages.SOURCES (code 0 = "" sent as "unknown")
    for name, sig in (("EMS_Command", "CmdSource"), ("EMS_Diag", "DiagSource")):
        choices = db.message(name).get_signal_by_name(sig).choices
        assert [str(choices[i]) for i in range(len(SOURCES))] == ["unknown", *SOURCES[1:]]


def test_ranges_cover_the_vehicle_limits():
    """The vehicle's limits (configs/vehicle/heavy_tracked.toml) fit inside the DBC ranges."""
    from emtmpc.config import load_vehicle

    v = load_vehicle("heavy_tracked")
    db = load_database()

    def rng(msg, sig):
        s = db.message(msg).get_signal_by_name(sig)
        return s.minimum, s.maximum

    assert rng("EMS_Command", "EngSpeedReq_rpm")[1] >= v.engine.n_max_rpm
    assert rng("EMS_Command", "EngTorqueReq_Nm")[1] >= max(v.engine.full_load_torque_nm)
    assert rng("PLANT_Speed", "VehSpeed_kmh")[1] >= v.vehicle.max_speed_kmh
    assert rng("PLANT_Machine", "MachASpeed_rpm")[1] >= v.machine_a.n_max_rpm
    assert rng("PLANT_Machine", "MachBSpeed_rpm")[1] >= v.machine_b.n_max_rpm
    assert rng("PLANT_Battery", "BattCurrent_A")[1] >= v.battery.i_max_a
    assert rng("PLANT_Battery", "BattVoltage_V")[1] >= max(v.battery.ocv_v)
    lo, hi = rng("PLANT_Demand", "DemAccel_m_s2")
    assert lo <= -v.vehicle.max_decel_m_s2 and hi >= v.vehicle.max_accel_m_s2


def test_crc_is_e2e_profile1_over_the_whole_frame():
    codec = Codec(sender=PLANT)
    for f in codec.status_frames(_status()):
        fid = f.arbitration_id
        data = bytes(f.data)
        expect = crc8_sae_j1850(bytes([fid & 0xFF, fid >> 8]) + data[1:])
        assert data[0] == expect
        assert crc_ok(f.data, fid)
        assert not crc_ok(f.data, fid + 1)     # the data ID is in the CRC (masquerading)


def test_status_round_trip_within_half_a_quantum():
    codec = Codec(sender=PLANT)
    st = _status()
    frames = codec.status_frames(st)
    assert [codec.db.by_id[f.arbitration_id].name for f in frames] == [*STATUS_SET, CLOCK]
    dec = {codec.db.by_id[f.arbitration_id].name: codec.decode(f) for f in frames}
    clock = dec.pop(CLOCK)
    got = codec.status_from(dec, clock)
    # half a quantum of each signal, in SI (scale from the DBC; conversions from emtmpc.units)
    q = lambda msg, sig: codec.db.message(msg).get_signal_by_name(sig).scale / 2 * (1 + 1e-9)
    assert got.k == st.k and got.t == st.t
    assert abs(got.v - st.v) <= q("PLANT_Speed", "VehSpeed_kmh") * KMH_TO_M_S
    assert abs(got.w_e - st.w_e) <= q("PLANT_Speed", "EngSpeed_rpm") * RPM_TO_RAD_S
    assert abs(got.w_a - st.w_a) <= q("PLANT_Machine", "MachASpeed_rpm") * RPM_TO_RAD_S
    assert abs(got.i_batt - st.i_batt) <= q("PLANT_Battery", "BattCurrent_A")
    assert abs(got.demand.force - st.demand.force) <= q("PLANT_DemandForce", "DemForce_kN") * 1e3
    assert abs(got.demand.p_d - st.demand.p_d) <= q("PLANT_DemandForce", "DemPower_kW") * 1e3
    assert abs(got.demand.resistance_coeff - 0.0262) <= q("PLANT_DemandElec", "ResistanceCoeff")
    assert abs(got.soc_true - st.soc_true) <= q("PLANT_Oracle", "SocTrue")
    assert got.batt_valid and got.speed_valid


def test_no_oracle_frame_without_soc_true():
    codec = Codec(sender=PLANT)
    frames = codec.status_frames(_status(soc=None))
    names = [codec.db.by_id[f.arbitration_id].name for f in frames]
    assert "PLANT_Oracle" not in names
    mask = int(codec.decode(frames[-1]).values["SetMask"])
    assert codec.expected_set(mask) == set(names[:-1])


def test_command_saturates_and_unknown_source_maps_to_empty():
    codec = Codec(sender=EMS)
    cmd = Command(w_e=6000 * RPM_TO_RAD_S, t_e=1234.56, source="some-strategy", k=3)
    f, = codec.reply_frames(cmd, None)
    back = codec.command_from(codec.decode(f))
    assert back.w_e == pytest.approx(5000 * RPM_TO_RAD_S, rel=1e-12)   # the DBC's maximum
    assert abs(back.t_e - 1234.56) <= 0.05 + 1e-9     # half of the 0.1 N*m quantum
    assert back.source == "" and back.k == 3
    assert codec.saturated[COMMAND] == 1 and codec.saturated["source"] == 1
    with pytest.raises(CANError, match="not encodable"):
        codec.reply_frames(Command(w_e=math.nan, t_e=0.0, k=0), None)


def test_counter_runs_modulo_15():
    codec = Codec(sender=EMS)
    counters = [codec.decode(codec.reply_frames(Command(w_e=100.0, t_e=1.0, k=k), None)[0]).counter
                for k in range(32)]
    assert counters == [k % COUNTER_MODULO for k in range(32)]


# --------------------------------------------------------------------------- receiver verdicts
def _commands(n: int) -> tuple[Codec, list[can.Message]]:
    codec = Codec(sender=EMS)
    return codec, [codec.reply_frames(Command(w_e=100.0 + k, t_e=10.0, k=k), None)[0]
                   for k in range(n)]


def test_receiver_verdicts_by_hand():
    _codec, frames = _commands(8)
    rx = Receiver(Codec(sender=PLANT), EMS)
    kinds = [rx.check(frames[0], -1).kind, rx.check(frames[1], 0).kind,
             rx.check(frames[1], 1).kind,                      # same frame again
             rx.check(frames[3], 2).kind]                      # frame 2 never came
    bad = bytearray(frames[4].data)
    bad[5] ^= 0x10
    kinds.append(rx.check(can.Message(arbitration_id=frames[4].arbitration_id, data=bad,
                                      is_extended_id=False), 3).kind)
    kinds.append(rx.check(frames[5], 3).kind)                  # after the corrupted one: no loss
    kinds.append(rx.check(frames[2], 5).kind)                  # an old frame again
    kinds.append(rx.check(frames[6], 6).kind)                  # in sequence but stage closed
    assert kinds == ["ok", "ok", "duplicated", "ok", "corrupted", "ok", "replayed", "late"]
    assert dict(rx.detected) == {"duplicated": 1, "lost": 1, "corrupted": 1, "replayed": 1,
                                 "delayed": 1}


def test_out_of_range_is_protected_but_rejected():
    codec, frames = _commands(3)
    profile = FaultProfile()
    tx = TxFaults(events=[], node=EMS, codec=codec, messages=profile.messages("ems_to_plant"))
    bad = tx._out_of_range(frames[1], 0)
    assert crc_ok(bad.data, bad.arbitration_id)
    rx = Receiver(Codec(sender=PLANT), EMS)
    assert rx.check(frames[0], -1).kind == "ok"
    v = rx.check(bad, 0)
    assert v.kind == "out_of_range" and "EngSpeedReq_rpm" in v.detail
    assert rx.check(frames[2], 1).kind == "ok" and rx.detected["lost"] == 0


# --------------------------------------------------------------------------- fault schedule
def test_schedule_places_every_injection_apart():
    prof = FaultProfile(seed=5, gap_stages=4, plant_to_ems=FrameFaults(lost=3, corrupted=2),
                        ems_to_plant=FrameFaults(delayed=2), plant_stop=NodeStop(count=2, stages=3),
                        controller_stop=NodeStop(count=1, stages=2))
    ev = schedule(prof, 400)
    assert len(ev) == prof.injections() == 10
    assert ev == schedule(prof, 400)                     # the seed fixes it
    assert ev != schedule(prof.model_copy(update={"seed": 6}), 400)
    for a, b in itertools.pairwise(ev):
        assert b.stage >= a.stage + a.stages + prof.gap_stages
    assert ev[0].stage >= prof.skip_stages and ev[-1].stage + ev[-1].stages <= 400 - prof.skip_stages
    with pytest.raises(ConfigError, match="injections need"):
        schedule(prof, 60)


def test_every_class_profile_fits_the_reference_cycle():
    from hil.faults import load_profile

    prof = load_profile("every-class")
    for d in ("plant_to_ems", "ems_to_plant"):
        for c in FRAME_FAULTS:
            assert getattr(getattr(prof, d), c) >= 10
    assert prof.plant_stop.count >= 10 and prof.controller_stop.count >= 10
    assert len(schedule(prof, 1486)) == prof.injections()


def test_profile_errors_name_the_problem(tmp_path):
    from hil.faults import load_profile

    p = tmp_path / "bad.toml"
    p.write_text("[plant_to_ems]\nlots = 3\n")
    with pytest.raises(ConfigError, match="lots"):
        load_profile(p)
    p.write_text('[ems_to_plant]\nmessages = ["PLANT_Speed"]\n')
    with pytest.raises(ConfigError, match="sent by PLANT"):
        load_profile(p)
    with pytest.raises(ConfigError, match="every-class"):
        load_profile("no-such-profile")


# --------------------------------------------------------------------------- DBC attributes
def test_every_message_declares_what_tools_read():
    """Read with cantools alone (not hil.dbc): every protected message has its cycle time,
    timeout, E2E data ID (= its frame ID), CRC and counter placement (= where its signals
    are) and its authenticator; every signal but the E2E header has a start value inside its
    range; the not-available / invalid codes lie outside the range."""
    import cantools

    from emtmpc.resources import resolve

    db = cantools.database.load_file(str(resolve("can", "emt")), strict=True)
    auths = {"EMS_Auth", "PLANT_Auth"}
    assert auths <= {m.name for m in db.messages}
    for m in db.messages:
        a = {k: v.value for k, v in m.dbc.attributes.items()}
        if m.name in auths:
            sig = m.get_signal_by_name(f"{m.name}_Mac")
            assert a["SecOCMacLength"] == sig.length >= 24, m.name      # the minimum
            assert a["SecOCFreshnessLength"] == m.get_signal_by_name(f"{m.name}_Freshness").length
            continue
        assert m.cycle_time == a["GenMsgCycleTime"] > 0, m.name
        assert a["GenMsgTimeoutTime"] >= a["GenMsgCycleTime"], m.name
        assert a["E2EProfile"] == "P01" and a["E2EDataId"] == m.frame_id, m.name
        crc = m.get_signal_by_name(f"{m.name}_CRC")
        counter = m.get_signal_by_name(f"{m.name}_Counter")
        assert (a["E2ECrcStartBit"], crc.length) == (crc.start, 8), m.name
        assert (a["E2ECounterStartBit"], a["E2ECounterLength"]) == (counter.start, counter.length)
        assert a["SecOCAuthenticator"] == f"{m.senders[0]}_Auth" in auths, m.name
        for s in m.signals:
            if s.name.startswith(m.name + "_"):
                continue
            assert s.raw_initial is not None, (m.name, s.name)
            assert s.minimum <= s.raw_initial * s.scale + s.offset <= s.maximum, (m.name, s.name)
            for attr in ("GenSigNotAvailableValue", "GenSigInvalidValue"):
                code = s.dbc.attributes.get(attr)
                if code is not None:
                    phys = code.value * s.scale + s.offset
                    assert not s.minimum <= phys <= s.maximum, (m.name, s.name, attr)


def test_a_dbc_lacking_an_attribute_is_refused_naming_the_message(tmp_path):
    from emtmpc.resources import resolve

    text = resolve("can", "emt").read_text()
    for line in ('BA_ "GenMsgTimeoutTime" BO_ 256 1000;', 'BA_ "E2EDataId" BO_ 528 528;'):
        assert line in text
    bad = tmp_path / "no_timeout.dbc"
    bad.write_text(text.replace('BA_ "GenMsgTimeoutTime" BO_ 256 1000;\n', ""))
    with pytest.raises(CANError, match=r"message EMS_Command lacks the attribute GenMsgTimeoutTime"):
        load_database(bad)
    wrong = tmp_path / "wrong_id.dbc"
    wrong.write_text(text.replace('BA_ "E2EDataId" BO_ 528 528;', 'BA_ "E2EDataId" BO_ 528 529;'))
    with pytest.raises(CANError, match=r"message PLANT_Speed: attribute E2EDataId is 529, expected 528"):
        load_database(wrong)
