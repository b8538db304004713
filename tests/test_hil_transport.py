"""Transports (issue 11, items 2 and 8) and bus logs (item 5): errors that say which transport,
why and what instead; the hub on 127.0.0.1 only; udp_multicast only with hop_limit 0 and its own
frames dropped; logs that round-trip through ``can.LogReader``."""

from __future__ import annotations

import os
from pathlib import Path

import can
import pytest

from emtmpc.errors import CANError
from emtmpc.messages import Command, ControllerDiag, DriverDemand, PlantStatus
from hil.codec import Codec
from hil.dbc import COMMAND, EMS, PLANT, crc_ok, load_database
from hil.record import BusRecorder
from hil.transport import BusConfig, Hub, new_virtual_channel, open_bus

HAS_VCAN0 = Path("/sys/class/net/vcan0").exists()


def _status(k: int) -> PlantStatus:
    d = DriverDemand(v=5.0 + k, a=0.1, force=1e4 * k, p_d=5e4 * k, p_c=4e4, grade_pct=1.0,
                     resistance_coeff=0.03)
    return PlantStatus(k=k, t=float(k), v=5.0, w_e=300.0, w_a=100.0, w_b=50.0, i_batt=10.0,
                       v_batt=660.0, batt_valid=k > 0, speed_valid=True, demand=d, soc_true=0.5)


@pytest.mark.skipif(HAS_VCAN0, reason="vcan0 exists here: the missing-CAN error cannot be shown")
def test_socketcan_without_kernel_can_says_what_to_do():
    with pytest.raises(CANError) as exc:
        open_bus(BusConfig("socketcan", "vcan0"), PLANT)
    msg = str(exc.value)
    assert "socketcan" in msg and "remote" in msg          # which transport, what instead
    assert "errno 97" in msg or "no interface" in msg       # why
    assert "ip link add dev vcan0 type vcan" in msg


def test_remote_without_hub_says_what_to_do():
    import socket

    with socket.socket() as s:            # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(CANError, match=r"transport remote: no hub at .*start the plant"):
        open_bus(BusConfig("remote", f"ws://127.0.0.1:{port}/"), EMS)


def test_hub_refuses_other_addresses_and_listens_on_loopback(listening_sockets):
    with pytest.raises(CANError, match="127.0.0.1 only"):
        Hub(host="0.0.0.0")
    with Hub() as hub:
        mine = listening_sockets(os.getpid())
        assert ("tcp", "127.0.0.1", hub.port) in mine
        assert all(addr in ("127.0.0.1", "::1") for _, addr, _ in mine if _ != "udp")


def test_udp_multicast_only_on_this_host_and_own_frames_dropped():
    with pytest.raises(CANError, match="hop_limit=0"):
        open_bus(BusConfig("udp_multicast", "239.74.163.9", {"hop_limit": 1}), PLANT)
    cfg = BusConfig("udp_multicast", "239.74.163.9")
    with open_bus(cfg, PLANT) as plant, open_bus(cfg, EMS) as ems:
        assert plant.bus._multicast._socket.getsockopt(  # type: ignore[attr-defined]
            __import__("socket").IPPROTO_IP, __import__("socket").IP_MULTICAST_TTL) == 0
        frame = Codec(sender=EMS).reply_frames(Command(w_e=100.0, t_e=5.0, k=0), None)[0]
        ems.send(frame)
        got = plant.recv(2.0)
        assert got is not None and bytes(got.data) == bytes(frame.data)
        assert ems.recv(0.3) is None        # its own frame came back and was dropped


def test_virtual_channels_are_private():
    a, b = new_virtual_channel(), new_virtual_channel()
    with open_bus(BusConfig("virtual", a), PLANT) as p, open_bus(BusConfig("virtual", b), EMS) as e:
        p.send(Codec(sender=PLANT).status_frames(_status(0))[0])
        assert e.recv(0.1) is None


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".mf4"])
@pytest.mark.parametrize("name", ["random", "emt-159d93c71640"])
def test_log_round_trips_through_logreader(tmp_path, suffix, name):
    """Every frame both nodes send is in the log, in order, and every control frame in it
    decodes with the DBC and passes its E2E check. The second channel name is one a run drew:
    python-can reads its trailing digits as channel 71640, more than BLF's 16-bit field holds
    (the BLF writer then failed on every frame and the log came out empty)."""
    if suffix == ".mf4":
        pytest.importorskip("asammdf", reason="MF4 needs asammdf (pip install 'emtmpc[mf4]')")
    channel = new_virtual_channel() if name == "random" else name
    cfg = BusConfig("virtual", channel)
    pc, ec = Codec(sender=PLANT), Codec(sender=EMS)
    path = tmp_path / f"run{suffix}"
    sent = []
    with BusRecorder(cfg, path) as rec, open_bus(cfg, PLANT) as plant, open_bus(cfg, EMS) as ems:
        for k in range(40):
            for f in pc.status_frames(_status(k)):
                plant.send(f)
                sent.append(f)
            for f in ec.reply_frames(Command(w_e=200.0 + k, t_e=1000.0, source="qp", k=k),
                                     ControllerDiag(k=k, soc_est=0.5, pattern=1,
                                                    step_time_s=0.002, source="qp")):
                ems.send(f)
                sent.append(f)
    assert rec.frames == len(sent)
    with can.LogReader(str(path)) as reader:
        back = list(reader)
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == \
        [(m.arbitration_id, bytes(m.data)) for m in sent]
    db = load_database()
    for m in back:
        assert crc_ok(m.data, m.arbitration_id)
        db.by_id[m.arbitration_id].decode(bytes(m.data))
    assert sum(m.arbitration_id == db.frame_id(COMMAND) for m in back) == 40


def test_log_path_must_be_asc_or_blf(tmp_path):
    with pytest.raises(CANError, match=r".asc, .blf or .mf4"):
        BusRecorder(BusConfig("virtual", new_virtual_channel()), tmp_path / "run.txt")


@pytest.mark.skipif(not HAS_VCAN0, reason="no vcan0 here (kernel without CAN): set up with "
                    "modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0")
def test_socketcan_vcan0_carries_frames():
    cfg = BusConfig("socketcan", "vcan0")
    with open_bus(cfg, PLANT) as plant, open_bus(cfg, EMS) as ems:
        f = Codec(sender=PLANT).status_frames(_status(1))[0]
        plant.send(f)
        got = ems.recv(1.0)
        assert got is not None and bytes(got.data) == bytes(f.data)


def test_a_frame_the_writer_refuses_is_reported_not_lost_silently(tmp_path):
    cfg = BusConfig("virtual", new_virtual_channel())
    rec = BusRecorder(cfg, tmp_path / "run.blf")

    def refuse(msg):
        raise ValueError("no room")

    rec.writer.on_message_received = refuse          # type: ignore[method-assign]
    with open_bus(cfg, PLANT) as plant:
        for f in Codec(sender=PLANT).status_frames(_status(0)):
            plant.send(f)
    with pytest.raises(CANError, match=r"frames could not be written \(ValueError: no room\)"):
        rec.close()
    assert rec.write_errors == rec.frames > 0
