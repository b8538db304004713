"""Suite-wide fixtures: no test may leave a process, a thread or a server running."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import pytest

_GRACE_S = 5.0   # what a clean shutdown may take (a hub's client threads poll every 0.5 s)


def listening_sockets(pid: int | str = "self") -> set[tuple[str, str, int]]:
    """(protocol, address, port) of every listening TCP and bound UDP socket of process
    ``pid`` (Linux /proc; empty elsewhere)."""
    base = Path("/proc") / str(pid)
    try:
        inodes = set()
        for fd in (base / "fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        return set()
    out = set()
    for proto, listen_state in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        try:
            lines = (base / "net" / proto).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) < 10 or f[3] != listen_state or f[9] not in inodes:
                continue
            hex_ip, hex_port = f[1].split(":")
            raw = bytes.fromhex(hex_ip)
            if len(raw) == 4:
                ip = socket.inet_ntop(socket.AF_INET, raw[::-1])
            else:   # four little-endian 32-bit words
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                ip = socket.inet_ntop(socket.AF_INET6, raw)
            out.add((proto, ip, int(hex_port, 16)))
    return out


def _children() -> set[int]:
    me = os.getpid()
    out = set()
    for d in Path("/proc").glob("[0-9]*"):
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        if len(fields) > 1 and int(fields[1]) == me:
            out.add(int(d.name))
    return out


def _threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.is_alive()}


@pytest.fixture(name="listening_sockets")
def _listening_sockets_fixture():
    return listening_sockets


@pytest.fixture(autouse=True)
def _no_leftovers():
    """Fail the test if it leaves a child process, a thread or a listening socket behind
    (after a grace period for clean shutdowns)."""
    threads, children, servers = _threads(), _children(), listening_sockets()
    yield
    deadline = time.monotonic() + _GRACE_S
    while True:
        t = _threads() - threads
        c = _children() - children
        s = listening_sockets() - servers
        if not (t or c or s) or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    problems = []
    if t:
        problems.append("threads " + ", ".join(sorted(x.name for x in t)))
    if c:
        problems.append(f"child processes {sorted(c)}")
    if s:
        problems.append("listening sockets " + ", ".join(f"{p} {a}:{n}" for p, a, n in sorted(s)))
    if problems:
        pytest.fail("the test left running: " + "; ".join(problems), pytrace=False)
