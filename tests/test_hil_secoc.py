"""SecOC-style frame authentication and the session (issue 23, items 1 and 2).

The MAC's reference is an AES-CMAC written here from RFC 4493 on the raw AES block cipher (itself
checked against the RFC's test vector), not the ``cryptography`` CMAC the code uses. A forged or
stray frame of every kind, sent mid-run by an outside node on the same bus, leaves the run bit
identical to the undisturbed one and is counted.
"""

from __future__ import annotations

import json
import os

import can
import numpy as np
import pytest
from _util import short_cycle
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from test_nodes import TIMING

from emtmpc.context import make_context
from emtmpc.errors import CANError
from emtmpc.messages import Command, DriverDemand, PlantStatus
from emtmpc.sim.loop import simulate
from emtmpc.sim.spec import RunSpec
from hil.codec import Codec, spec_hash28
from hil.dbc import ALIVE, AUTH, EMS, PLANT, RUN, load_database
from hil.endpoints import PlantEndpoint
from hil.link import make_dbc_link
from hil.local import can_link_factory
from hil.secoc import SecOC, load_key, new_key, write_key


# --------------------------------------------------------------------------- reference CMAC
def _aes(key: bytes, block: bytes) -> bytes:
    enc = Cipher(algorithms.AES(key), modes.ECB()).encryptor()
    return enc.update(block) + enc.finalize()


def _dbl(b: bytes) -> bytes:
    n = int.from_bytes(b, "big") << 1
    if n >> 128:
        n = (n & ((1 << 128) - 1)) ^ 0x87
    return n.to_bytes(16, "big")


def cmac_rfc4493(key: bytes, msg: bytes) -> bytes:
    k1 = _dbl(_aes(key, bytes(16)))
    k2 = _dbl(k1)
    blocks = [msg[i:i + 16] for i in range(0, len(msg), 16)] or [b""]
    last = blocks[-1]
    if len(last) == 16:
        last = bytes(a ^ b for a, b in zip(last, k1))
    else:
        padded = last + b"\x80" + bytes(15 - len(last))
        last = bytes(a ^ b for a, b in zip(padded, k2))
    x = bytes(16)
    for b in blocks[:-1]:
        x = _aes(key, bytes(p ^ q for p, q in zip(x, b)))
    return _aes(key, bytes(p ^ q for p, q in zip(x, last)))


def test_reference_cmac_matches_rfc4493():
    key = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
    assert cmac_rfc4493(key, b"").hex() == "bb1d6929e95937287fa37d129b756746"
    msg = bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")
    assert cmac_rfc4493(key, msg).hex() == "070a16b46b4d4144f79bdd9dd04a287c"


def _status(k: int) -> PlantStatus:
    d = DriverDemand(v=5.0, a=0.1, force=1e4, p_d=5e4, p_c=4e4, grade_pct=1.0,
                     resistance_coeff=0.03)
    return PlantStatus(k=k, t=float(k), v=5.0, w_e=300.0, w_a=100.0, w_b=50.0, i_batt=10.0,
                       v_batt=660.0, batt_valid=True, speed_valid=True, demand=d, soc_true=0.5)


def _group_mac(key: bytes, fv: int, frames: list[can.Message]) -> int:
    """PROTOCOL.md's MAC of a group, from the RFC 4493 reference CMAC above."""
    msg = fv.to_bytes(8, "big") + bytes([len(frames)]) + b"".join(
        f.arbitration_id.to_bytes(2, "big") + bytes(f.data) for f in frames)
    return int.from_bytes(cmac_rfc4493(key, msg)[:4], "big")


def test_one_authenticator_carries_the_truncated_cmac_of_the_whole_group():
    key = new_key()
    tx = SecOC(key, PLANT)
    db = load_database()
    auth = db.message(AUTH[PLANT])
    codec = Codec(sender=PLANT)
    for k in range(3):
        frames = codec.status_frames(_status(k))
        wire = tx.secure(frames)
        # the frames unchanged and in order, then one authenticator
        assert wire[:-1] == frames and len(wire) == len(frames) + 1
        a = wire[-1]
        assert a.arbitration_id == auth.frame_id and len(a.data) == 8
        v = auth.decode(bytes(a.data))
        fv = k + 1                                # one authenticator per stage: 1, 2, 3
        assert v["PLANT_Auth_LinkId"] == frames[-1].arbitration_id
        assert v["PLANT_Auth_Count"] == len(frames) == 9   # 8 status frames (oracle on) + clock
        assert v["PLANT_Auth_Freshness"] == fv
        assert v["PLANT_Auth_Mac"] == _group_mac(key, fv, frames)


def test_a_group_is_held_until_its_authenticator_and_then_given_whole():
    key = new_key()
    tx, rx = SecOC(key, PLANT), SecOC(key, EMS)
    frames = Codec(sender=PLANT).status_frames(_status(0))
    wire = tx.secure(frames)
    assert all(rx.accept(w) == [] for w in wire[:-1])      # nothing acted on before the MAC
    assert rx.accept(wire[-1]) == frames
    # one frame of the group altered on the way: the whole group fails, none is given
    wire = tx.secure(Codec(sender=PLANT).status_frames(_status(1)))
    bad = can.Message(arbitration_id=wire[3].arbitration_id, data=bytes(8), is_extended_id=False)
    assert [rx.accept(w) for w in [*wire[:3], bad, *wire[4:]]] == [[]] * len(wire)
    rx.finish()
    assert rx.verified == 9 and rx.groups_verified == 1
    # counted: the authenticator that verified nothing, and the 9 frames never authenticated
    assert sum(rx.unauthenticated.values()) == 1 + 9


def test_verified_once_replay_forgery_and_other_key_rejected():
    key = new_key()
    tx, rx = SecOC(key, EMS), SecOC(key, PLANT)
    codec = Codec(sender=EMS)
    frames = [codec.reply_frames(Command(w_e=100.0 + k, t_e=10.0, k=k), None)[0] for k in range(5)]
    wire = [w for f in frames for w in tx.secure([f])]      # groups of one frame
    got = [m for w in wire[:6] for m in rx.accept(w)]
    assert [bytes(m.data) for m in got] == [bytes(f.data) for f in frames[:3]]
    # an outside node sends frames 0 and 1 again (data and authenticator): stale freshness
    assert [rx.accept(w) for w in wire[:4]] == [[]] * 4
    # a forged command right before the genuine one, and a stray authenticator
    forged = can.Message(arbitration_id=frames[3].arbitration_id, data=bytes(8), is_extended_id=False)
    stray_auth = can.Message(arbitration_id=wire[7].arbitration_id, data=bytes(8), is_extended_id=False)
    out = [rx.accept(w) for w in (forged, wire[6], stray_auth, wire[7])]
    assert out[:3] == [[], [], []] and [bytes(m.data) for m in out[3]] == [bytes(frames[3].data)]
    # another key: nothing verifies
    other = SecOC(new_key(), PLANT)
    assert all(other.accept(w) == [] for w in wire)
    rx.finish()
    # counted: the 2 stale authenticators, the 2 stale data frames and the forged one (dropped
    # once frame 3 verified: their authenticators never came), the stray authenticator
    assert sum(rx.unauthenticated.values()) == 2 + 3 + 1
    assert rx.unauthenticated["EMS_Command"] == 5 and rx.verified == 4


def test_frames_slipped_into_a_group_or_a_flood_before_it_do_not_cost_the_genuine_group():
    key = new_key()
    tx, rx = SecOC(key, PLANT), SecOC(key, EMS)
    codec = Codec(sender=PLANT)

    def forged(fid: int) -> can.Message:
        return can.Message(arbitration_id=fid, data=os.urandom(8), is_extended_id=False)

    # two forged frames inside the group (one with the ID of the group's last frame, right
    # after it): the receiver leaves them out and still finds the genuine group
    frames = codec.status_frames(_status(0))
    wire = tx.secure(frames)
    sent = [*wire[:4], forged(wire[2].arbitration_id), *wire[4:-1],
            forged(frames[-1].arbitration_id), wire[-1]]
    out = [m for w in sent for m in rx.accept(w)]
    assert out == frames
    # a flood of 40 forged frames before a group does not push it out
    frames = codec.status_frames(_status(1))
    wire = tx.secure(frames)
    flood = [forged(frames[0].arbitration_id) for _ in range(40)]
    out = [m for w in [*flood, *wire] for m in rx.accept(w)]
    assert out == frames
    rx.finish()
    assert sum(rx.unauthenticated.values()) == 2 + 40 and rx.groups_verified == 2


def test_freshness_rebuilt_across_the_truncation():
    key = new_key()
    tx, rx = SecOC(key, EMS), SecOC(key, PLANT)
    f = Codec(sender=EMS).reply_frames(Command(w_e=100.0, t_e=10.0, k=0), None)[0]
    start = (1 << 16) - 3                         # the 16 transmitted bits wrap after 2 groups
    tx._tx_fv = start
    rx._rx_fv = start
    for _ in range(6):
        d, a = tx.secure([f])
        assert rx.accept(d) == [] and rx.accept(a) == [d]
    assert rx._rx_fv == start + 6 and not rx.unauthenticated


def test_key_file_rules(tmp_path):
    good = write_key(tmp_path / "k", bytes(range(16)))
    assert (good.stat().st_mode & 0o777) == 0o600 and load_key(good) == bytes(range(16))
    raw = tmp_path / "raw"
    raw.write_bytes(bytes(16))
    raw.chmod(0o600)
    assert load_key(raw) == bytes(16)
    short = tmp_path / "short"
    short.write_bytes(bytes(15))
    short.chmod(0o600)
    with pytest.raises(CANError, match=r"--key-file .*short: 15 bytes; expected"):
        load_key(short)
    open_ = tmp_path / "open"
    open_.write_bytes(bytes(16))
    open_.chmod(0o644)
    with pytest.raises(CANError, match=r"--key-file .*open: mode 0644 lets others"):
        load_key(open_)


def test_cli_refuses_a_key_file_open_to_others_in_one_line(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    key = tmp_path / "open.key"
    key.write_text(new_key().hex())
    key.chmod(0o644)
    spec = tmp_path / "spec.json"
    spec.write_text(RunSpec(strategy="rule").to_json())
    r = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "hil",
                        "controller", "--spec", str(spec), "--key-file", str(key)],
                       capture_output=True, text=True, timeout=120, cwd=root,
                       env={**os.environ, "PYTHONPATH": str(root)})
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"--key-file {key}: mode 0644 lets others read or write it" in r.stderr


# --------------------------------------------------------------------------- the session
def test_session_ignores_frames_inconsistent_with_it():
    """Unauthenticated: an EMS_Alive with another spec hash, another boot while the controller
    is heard, or 'ready' in a running session is counted and changes nothing."""
    ours = 0x1234567
    ep = PlantEndpoint(Codec(sender=PLANT), ours)
    ems = Codec(sender=EMS)
    ep.on_frame(ems.alive_frame("ready", 0, boot=3, sends_diag=True, spec_hash=ours))
    assert (ep.ems_boot, ep.ems_state, ep.sends_diag) == (3, "ready", True)
    ep.begin(_status(0))
    ep.on_frame(ems.alive_frame("running", 0, boot=3, sends_diag=True, spec_hash=ours))
    for frame in (ems.alive_frame("running", 0, boot=3, sends_diag=False, spec_hash=ours + 1),
                  ems.alive_frame("running", 0, boot=4, sends_diag=False, spec_hash=ours),
                  ems.alive_frame("ready", 0, boot=3, sends_diag=True, spec_hash=ours)):
        ep.on_frame(frame)
    assert (ep.ems_boot, ep.ems_state, ep.sends_diag) == (3, "running", True)
    assert dict(ep.session.counts) == {"spec_hash": 1, "boot": 1, "state": 1}
    assert ep.rx.detected["controller_stop"] == 0


# --------------------------------------------------------------------------- forged mid-run
@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = short_cycle(tmp_path_factory.mktemp("cyc"), 80)
    return RunSpec(cycle=str(path), strategy="rule"), make_context(path)


def _untimed(metrics: dict) -> str:
    return json.dumps({k: v for k, v in metrics.items() if k not in TIMING}, sort_keys=True)


class _Outsider:
    """Another node on the bus: records what it hears; at given stages sends forged frames."""

    def __init__(self, link, plan: dict[int, list], spec_hash: int) -> None:
        self.link, self.plan, self.spec_hash = link, plan, spec_hash
        self.bus = can.Bus(interface="virtual", channel=link.plant_cfg.channel)
        self.heard: list[can.Message] = []
        self.sent = 0
        self.name = link.name

    def exchange(self, status):
        while (m := self.bus.recv(0.0)) is not None:
            self.heard.append(m)
        for make in self.plan.get(status.k, []):
            for f in make(self):
                self.bus.send(f)
                self.sent += 1
        return self.link.exchange(status)

    def close(self):
        self.link.close()
        self.bus.shutdown()


def _forgeries(h: int, authenticated: bool) -> dict[int, list]:
    """Stage -> frame makers: the frames of issue 23's outside tester, and with SecOC on every
    other kind too (a valid-CRC frame of every message, a replay of recorded pairs, a stray
    authenticator)."""
    ems, plant = Codec(sender=EMS), Codec(sender=PLANT)
    plan: dict[int, list] = {
        20: [lambda o: [ems.alive_frame("running", 20, boot=0, sends_diag=True, spec_hash=h ^ 1)]],
        30: [lambda o: [plant.run_frame("finished", 31, boot=0, realtime=False, spec_hash=h)]],
        40: [lambda o: [ems.alive_frame("running", 40, boot=1, sends_diag=True, spec_hash=h)]],
        45: [lambda o: [plant.run_frame("aborted", 46, boot=0, realtime=False, spec_hash=h)]],
    }
    if authenticated:
        db = load_database()
        every = [m.name for m in db.db.messages if m.frame_id not in db.auth_ids]

        def all_kinds(o):
            out = []
            for name in every:
                c = ems if EMS in db.message(name).senders else plant
                out.append(c.frame(name, 50, {}))
            return out

        def replay(o):      # the last four frames heard, data and authenticators as they were
            return [can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data),
                                is_extended_id=False) for m in o.heard[-4:]]

        def stray_auth(o):
            return [can.Message(arbitration_id=db.frame_id(AUTH[n]), data=os.urandom(8),
                                is_extended_id=False) for n in (EMS, PLANT)]
        plan[50] = [all_kinds]
        plan[55] = [replay, stray_auth]
    return plan


@pytest.mark.parametrize("auth", [True, False], ids=["auth-on", "auth-off"])
def test_forged_frames_mid_run_leave_the_run_bit_identical(short, auth):
    spec, ctx = short
    ref = simulate(spec, ctx=ctx, make_link=make_dbc_link)
    h = spec_hash28(spec.spec_hash())
    key = new_key() if auth else None
    plan = _forgeries(h, auth)
    made = []

    def make(node):
        link = can_link_factory("virtual", key=key, spec_hash=h, n_stages=ctx.n)(node)
        made.append(_Outsider(link, plan, h))
        return made[0]

    res = simulate(spec, ctx=ctx, make_link=make)
    for name in ("w_e_req", "t_e_req", "fuel_rate", "soc_next"):
        np.testing.assert_array_equal(res.trace.plant[name], ref.trace.plant[name])
    assert _untimed(res.metrics) == _untimed(ref.metrics)
    rep = made[0].link.report()
    assert rep["plant_misses"] == {} and rep["detected"] == {}
    if auth:
        # every forged frame, data or authenticator, was stopped and counted by SecOC: none
        # reached a node's session or receiver
        kinds = sum(m.frame_id not in load_database().auth_ids for m in load_database().db.messages)
        assert kinds == 14                                      # the DBC's protected messages
        assert sum(rep["unauthenticated"].values()) == made[0].sent == 4 + kinds + 4 + 2
        assert rep["session_rejected"] == {}
    else:
        assert rep["session_rejected"] == {"spec_hash": 1, "finished": 1, "boot": 1, "aborted": 1}


def test_authenticated_run_over_the_hub_equals_dbc_link(short):
    spec, ctx = short
    ref = simulate(spec, ctx=ctx, make_link=make_dbc_link)
    res = simulate(spec, ctx=ctx, make_link=can_link_factory("remote", key=new_key()))
    assert _untimed(res.metrics) == _untimed(ref.metrics)


def test_alive_and_run_values_are_consistent():
    """The spec-hash rule of PROTOCOL.md, by an independent computation: the low 28 bits of the
    SHA-256 of the spec's JSON form."""
    import hashlib

    spec = RunSpec(strategy="rule")
    want = int(hashlib.sha256(spec.to_json().encode()).hexdigest(), 16) & ((1 << 28) - 1)
    assert spec_hash28(spec.spec_hash()) == want
    db = load_database()
    assert db.message(ALIVE).get_signal_by_name("EmsSpecHash").length == 28
    assert db.message(RUN).get_signal_by_name("PlantSpecHash").length == 28
