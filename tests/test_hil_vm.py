"""``emt hil vm`` (issue 22): one command in a throwaway VM whose kernel has vcan0.

Without a VM: the kernel version from the image header, the modules with their dependencies
(``modinfo``, checked against the kernel's own ``modules.dep``) and decompressed, the cpio archive
(read back by the ``cpio`` tool), the shares, and the one-line errors for a missing qemu and a
kernel without vcan, as real processes.

With a VM (skipped, saying why, where qemu, a Debian kernel or busybox-static is missing): the exit
code, the two streams, the read-write current folder and the read-only project, no network and
nothing listening; a command not found, a timeout and Ctrl-C, each leaving no qemu behind; and,
where this host has no vcan0, the socketcan tests that skip here run in the guest, in one VM: the
transport test of tests/test_hil_transport.py (pytest in the guest); ``emt hil run --transport
socketcan`` in lockstep (equal bit for bit to ``emt simulate --link dbc`` on this host) and with
a fault profile; both nodes standalone in real time; ``candump`` on the same bus throughout.

Cost on 2 shared cores: the tests without a VM about 13 s; the four single-boot tests 96 s at
load average 5 (about 3 min at 16-20); the socketcan session 329 s at load average 3-10 (22 min at
16-20): mostly Python starting under emulation, nine times.
"""

from __future__ import annotations

import json
import lzma
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil import vm

ROOT = Path(__file__).resolve().parent.parent
EMT = [sys.executable, "-c", "from emtmpc.cli import main; main()"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _kernel_or_skip() -> vm.Kernel:
    try:
        return vm.find_kernel()
    except vm.VMError as exc:
        pytest.skip(f"no Debian kernel with its modules here ({exc})")


def _vm_or_skip() -> None:
    """The VM's parts are here (qemu, a kernel with vcan, busybox-static), else skip and say why."""
    try:
        vm.find_qemu()
        vm.module_closure(vm.find_kernel())
        vm.find_busybox()
    except vm.VMError as exc:
        pytest.skip(f"no VM here: {exc}")


def emt(*args: str, cwd: Path, env: dict | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([*EMT, *args], capture_output=True, text=True, timeout=timeout,
                          env=env or ENV, cwd=cwd)


# ------------------------------------------------------------------------------- no VM needed
def test_kernel_version_is_read_from_the_image_header():
    k = _kernel_or_skip()
    # Debian names the image after its release: an independent source of the same string
    if k.image.name.startswith("vmlinuz-"):
        assert k.version == k.image.name[len("vmlinuz-"):]
    assert (Path("/lib/modules") / k.version).is_dir()


def test_not_a_kernel_image_is_one_line(tmp_path):
    fake = tmp_path / "vmlinuz"
    fake.write_bytes(b"\0" * 4096)
    with pytest.raises(vm.VMError, match="not an x86 Linux kernel image"):
        vm.kernel_version(fake)


def _modules_dep(kernel: vm.Kernel) -> dict[str, list[str]]:
    """The kernel's own dependency list (depmod's modules.dep), read independently of modinfo."""
    out = {}
    for line in (kernel.modules / "modules.dep").read_text().splitlines():
        mod, _, deps = line.partition(":")
        name = lambda p: Path(p).name.split(".ko")[0].replace("-", "_")
        out[name(mod)] = [name(d) for d in deps.split()]
    return out


def test_modules_come_after_their_dependencies_as_depmod_lists_them():
    k = _kernel_or_skip()
    if not (k.modules / "modules.dep").is_file():
        pytest.skip("no modules.dep to compare with")
    order = [n for n, _ in vm.module_closure(k)]
    dep = _modules_dep(k)
    builtin = vm.builtin_modules(k.modules)
    want = set()
    for root in vm.ROOT_MODULES:           # modules.dep lists the whole transitive closure
        if root not in builtin:
            want |= {root, *dep[root]}
    assert set(order) == want - builtin
    for i, name in enumerate(order):       # every module after everything it needs
        assert set(dep[name]) - builtin <= set(order[:i]), name
    assert {"vcan", "can_raw", "9p", "9pnet_virtio", "virtio_console"} <= set(order) | builtin


def test_compressed_modules_are_decompressed(tmp_path):
    """A kernel shipping .ko.xz / .ko.zst / .ko.gz: the same closure, and insmod gets the
    original ELF bytes."""
    import gzip

    k = _kernel_or_skip()
    plain = vm.module_closure(k)
    tree = tmp_path / "modules"
    kinds = ["xz", "gz"] + (["zst"] if shutil.which("zstd") else [])
    for i, (_, path) in enumerate(plain):
        rel = path.relative_to(k.modules)
        z = kinds[i % len(kinds)]
        dest = tree / rel.parent / f"{path.name}.{z}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        data = path.read_bytes()
        if z == "xz":
            dest.write_bytes(lzma.compress(data))
        elif z == "gz":
            dest.write_bytes(gzip.compress(data))
        else:
            subprocess.run(["zstd", "-q", "-o", str(dest), str(path)], check=True)
    ck = vm.Kernel(k.image, k.version, tree)
    packed = vm.module_closure(ck)
    assert [n for n, _ in packed] == [n for n, _ in plain]
    for (_, p), (_, z) in zip(plain, packed):
        assert z.name.endswith(tuple(f".ko.{x}" for x in kinds))
        assert vm.read_module(z) == p.read_bytes()


def test_cpio_reads_back_with_the_cpio_tool(tmp_path):
    if shutil.which("cpio") is None:
        pytest.skip("no cpio tool here to read the archive with")
    import stat as st

    entries = [vm.Entry("d", st.S_IFDIR | 0o755), vm.Entry("d/a.txt", st.S_IFREG | 0o644, b"x" * 5),
               vm.Entry("d/odd name", st.S_IFREG | 0o755, bytes(range(256))),
               vm.Entry("d/link", st.S_IFLNK | 0o777, b"a.txt")]
    archive = tmp_path / "a.cpio"
    archive.write_bytes(vm.cpio(entries))
    out = tmp_path / "out"
    out.mkdir()
    r = subprocess.run(["cpio", "-idm", "--quiet", "-F", str(archive)], cwd=out, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (out / "d/a.txt").read_bytes() == b"x" * 5
    assert (out / "d/odd name").read_bytes() == bytes(range(256))
    assert os.readlink(out / "d/link") == "a.txt"
    assert (out / "d/odd name").stat().st_mode & 0o777 == 0o755


def test_shares_read_only_but_the_current_folder():
    ro = [Path("/usr"), Path("/opt/py"), Path("/opt/py/lib/site"), Path("/w/proj"), Path("/w/proj/.venv/lib")]
    # run from the project: the project read-write (it is the current folder), its venv read-only
    got = {(str(s.path), s.writable) for s in vm.plan_shares(Path("/w/proj"), ro)}
    assert got == {("/usr", False), ("/opt/py", False), ("/w/proj", True), ("/w/proj/.venv/lib", False)}
    # run from elsewhere: the project read-only, a folder inside a read-only one not mounted twice
    shares = vm.plan_shares(Path("/w/out"), ro)
    assert {(str(s.path), s.writable) for s in shares} == {
        ("/usr", False), ("/opt/py", False), ("/w/proj", False), ("/w/out", True)}
    # parents first: the guest mounts them in this order
    depths = [len(s.path.parts) for s in shares]
    assert depths == sorted(depths)
    # a current folder inside a read-only one is mounted over it, read-write
    inner = vm.plan_shares(Path("/w/proj/runs"), ro)
    assert [(str(s.path), s.writable) for s in inner][-1] == ("/w/proj/runs", True)
    with pytest.raises(vm.VMError, match="cannot be shared read-write"):
        vm.plan_shares(Path("/"), ro)


def test_missing_qemu_is_one_line(tmp_path):
    """qemu not on PATH: one line naming the Debian package, exit 2 (a real process)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    r = emt("hil", "vm", "--force", "--", "true", cwd=tmp_path, env={**ENV, "PATH": str(bin_dir)})
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "emt: error: qemu-system-x86_64 not found on PATH: install the Debian package qemu-system-x86"]


def test_kernel_without_vcan_is_one_line(tmp_path):
    """The installed kernel's modules less the CAN ones: one line naming what is missing."""
    _vm_or_skip()
    k = vm.find_kernel()
    tree = tmp_path / "modules"
    for name, path in vm.module_closure(k):
        if name not in vm.CAN_MODULES:
            dest = tree / path.relative_to(k.modules)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(path, dest)
    r = emt("hil", "vm", "--force", "--modules", str(tree), "--", "true", cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"emt: error: kernel {k.version} has no vcan: module "), lines
    assert "CONFIG_CAN_VCAN" in lines[0] and "linux-image-amd64" in lines[0]


# ------------------------------------------------------------------- the VM itself (one boot each)
def _qemu_children(pid: int) -> list[int]:
    """The qemu processes whose parent is ``pid``."""
    out = []
    for d in Path("/proc").glob("[0-9]*"):
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if int(stat[stat.rfind(")") + 2:].split()[1]) == pid and "qemu" in stat[stat.find("(") + 1:stat.rfind(")")]:
            out.append(int(d.name))
    return out


def _gone(pids: list[int], timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(Path("/proc", str(p)).exists() for p in pids):
            return True
        time.sleep(0.1)
    return False


def test_exit_code_streams_and_shares(tmp_path):
    """COMMAND's exit code comes back; its stdout and stderr come apart; the current folder is
    read-write at the host's path, the project read-only; the guest's only interfaces are lo and
    vcan0 (no network), and vcan0 is a vcan interface that is up."""
    _vm_or_skip()
    script = tmp_path / "probe.sh"
    script.write_text(
        "echo to-stdout; echo to-stderr >&2\n"
        "pwd > where.txt\n"
        f"touch {ROOT}/vm-write-probe 2>/dev/null && echo project-writable\n"
        "ls /sys/class/net > net.txt\n"
        "ip -details link show vcan0 > vcan0.txt\n"
        "exit 7\n")
    r = emt("hil", "vm", "--force", "--timeout-s", "600", "--", "sh", "probe.sh", cwd=tmp_path)
    assert r.returncode == 7, r.stderr[-3000:]
    assert r.stdout.splitlines() == ["to-stdout"]
    assert "to-stderr" in r.stderr.splitlines() and "to-stdout" not in r.stderr
    assert (tmp_path / "where.txt").read_text().strip() == str(tmp_path.resolve())
    assert not (ROOT / "vm-write-probe").exists()
    assert sorted((tmp_path / "net.txt").read_text().split()) == ["lo", "vcan0"]
    info = (tmp_path / "vcan0.txt").read_text()
    assert "vcan" in info.split("\n", 2)[-1] and ",UP," in info


def test_command_not_found_in_the_guest(tmp_path):
    _vm_or_skip()
    r = emt("hil", "vm", "--force", "--", "no-such-command-xyz", "--flag", cwd=tmp_path)
    assert r.returncode == 127
    assert r.stderr.strip().splitlines()[-1].startswith(
        "emt: error: command 'no-such-command-xyz' not found in the guest")
    assert "Traceback" not in r.stderr


def test_timeout_stops_the_vm(tmp_path):
    """A guest that does not finish within --timeout-s: one line, exit 124, no qemu left."""
    _vm_or_skip()
    proc = subprocess.Popen([*EMT, "hil", "vm", "--force", "--timeout-s", "8", "--", "sleep", "600"],
                            cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    qemu: list[int] = []
    deadline = time.monotonic() + 60
    while not qemu and proc.poll() is None and time.monotonic() < deadline:
        qemu = _qemu_children(proc.pid)
        time.sleep(0.1)
    _out, err = proc.communicate(timeout=120)
    assert qemu, "qemu never started"
    assert proc.returncode == 124, err
    assert err.strip().splitlines()[-1] == (
        "emt: error: the guest did not finish within --timeout-s 8 s (sleep 600); the VM was stopped")
    assert _gone(qemu)


def test_ctrl_c_stops_the_vm_and_nothing_listens(tmp_path, listening_sockets):
    """While the command runs: qemu has no network device and listens on nothing; Ctrl-C
    (SIGINT) ends emt with 130 and leaves no qemu behind."""
    _vm_or_skip()
    proc = subprocess.Popen([*EMT, "hil", "vm", "--force", "--timeout-s", "600", "--", "sh", "-c",
                             "echo ready; exec sleep 600"], cwd=tmp_path, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()          # the guest's own output, streamed
        assert line == "ready\n", (line, proc.poll())
        qemu = _qemu_children(proc.pid)
        assert len(qemu) == 1
        assert listening_sockets(qemu[0]) == set()
        args = Path("/proc", str(qemu[0]), "cmdline").read_bytes().split(b"\0")
        assert b"-nodefaults" in args and args[args.index(b"-nic") + 1] == b"none"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert _gone(qemu)


# --------------------------------------------------- socketcan in the guest (one boot for all)
SESSION = r"""
set -u
ip -details link show vcan0 > vcan0.txt
CD=
if command -v candump >/dev/null; then candump -L vcan0 > candump.log & CD=$!; fi
python -m pytest -rA -p no:cacheprovider -p no:benchmark --rootdir "$ROOT" "$ROOT/tests/test_hil_transport.py" \
    -k "vcan0" > pytest.txt 2>&1
echo $? > pytest.rc
emt hil run --strategy rule --cycle "$PWD/ref60.csv" --transport socketcan --log lock.asc --json > lock.json 2> lock.err
echo $? > lock.rc
emt hil run --strategy rule --cycle "$PWD/ref120.csv" --transport socketcan --faults few.toml --timeout-ms 2000 \
    --json > faults.json 2> faults.err
echo $? > faults.rc
(umask 077; python -c "import secrets; print(secrets.token_hex(16))" > run.key)   # both nodes: SecOC
emt hil plant --spec run.toml -i socketcan -c vcan0 --clock realtime --period-ms 250 --stats plant.json \
    --key-file run.key > plant.out 2>&1 &
P=$!
emt hil controller --spec run.toml -i socketcan -c vcan0 --warm-up --stats ctl.json --key-file run.key \
    > ctl.out 2>&1
echo $? > ctl.rc
wait $P
echo $? > plant.rc
[ -n "$CD" ] && kill $CD
exit 0
"""


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One VM runs everything the socketcan path needs (a few minutes under emulation): the
    skipped socketcan tests of this suite under pytest; ``emt hil run`` lockstep with a log, and
    with a fault profile; the plant and the controller as standalone processes in real time;
    candump on the same bus throughout. The tests below read what it left in its folder."""
    from _util import short_cycle

    _vm_or_skip()
    if vm.host_has_vcan():
        pytest.skip("this host has vcan0: the socketcan tests run here directly")
    work = tmp_path_factory.mktemp("vm")
    c60, c120 = short_cycle(work, 60), short_cycle(work, 120)     # ref60.csv, ref120.csv
    (work / "run.toml").write_text(f'strategy = "rule"\ncycle = "{c60}"\n')
    lines = ["seed = 5", "gap_stages = 4", "skip_stages = 5"]
    for d in ("plant_to_ems", "ems_to_plant"):
        lines += [f"[{d}]", "lost = 1", "delayed = 1", "duplicated = 1", "corrupted = 1", "replayed = 1",
                  "out_of_range = 1"]
    # frame faults only: a node's stop and restart rebuilds it, minutes under emulation (the
    # stops are tested across processes on this host, tests/test_hil_run.py)
    (work / "few.toml").write_text("\n".join(lines) + "\n")
    # the charge value of each cycle (a DP) on this host first: the guest reads it from the
    # shared cache instead of solving the DP under emulation
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    for c in (c60, c120):        # c120 is also the cycle of tests/test_hil_link.py
        simulate(RunSpec(cycle=str(c), strategy="rule"))
    # the guest's PATH is the host's: put this interpreter's folder first, so that the session's
    # python and emt are this environment's also when it was not activated (pytest run as
    # .venv/bin/python -m pytest, with a pyenv shim first on PATH, which the guest cannot run)
    (work / "session.sh").write_text(f"ROOT={ROOT}\nexport PATH={Path(sys.executable).parent}:$PATH\n" + SESSION)
    t0 = time.monotonic()
    r = emt("hil", "vm", "--timeout-s", "2400", "--", "sh", "session.sh", cwd=work, timeout=2500)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    return work, wall


def _read(work: Path, name: str) -> str:
    return (work / name).read_text()


def _untimed(m: dict) -> str:
    from test_nodes import TIMING

    return json.dumps({k: v for k, v in m.items() if k not in TIMING}, sort_keys=True)


def test_socketcan_tests_pass_in_the_guest(session):
    work, _ = session
    out = _read(work, "pytest.txt")
    assert _read(work, "pytest.rc").strip() == "0", out[-3000:]
    # the transport test that skips on this host ran in the guest, on its vcan0 (the link's
    # lockstep equality over vcan0 is test_lockstep_over_vcan0_equals_the_dbc_link_here)
    passed = {line.rsplit("::", 1)[-1] for line in out.splitlines() if line.startswith("PASSED ")}
    assert "test_socketcan_vcan0_carries_frames" in passed, out[-3000:]


def test_lockstep_over_vcan0_equals_the_dbc_link_here(session):
    """The guest's ``emt hil run --transport socketcan`` lockstep run gives this host's
    ``emt simulate --link dbc`` metrics bit for bit (JSON text equality)."""
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec
    from hil.link import make_dbc_link

    work, _ = session
    assert _read(work, "lock.rc").strip() == "0", _read(work, "lock.err")[-3000:]
    doc = json.loads(_read(work, "lock.json"))
    h = doc["hil"]
    assert h["transport"] == "socketcan" and h["clock"] == "lockstep"
    ref = simulate(RunSpec.model_validate(doc["spec"]), make_link=make_dbc_link)
    assert _untimed(doc["metrics"]) == _untimed(json.loads(json.dumps(ref.metrics)))
    n = doc["metrics"]["n_stages"]
    assert n == 60
    for name in ("PLANT_Clock", "EMS_Command", "EMS_Diag"):
        assert h["messages"][name] == {"sent": n, "received": n, "lost": 0, "rejected": 0}


def test_candump_sees_the_frames_on_the_kernel_bus(session):
    """Every frame of the lockstep run's own log is on candump's record of vcan0, in order:
    the frames went through the kernel's CAN stack, where any SocketCAN tool sees them."""
    import can

    work, _ = session
    if not (work / "candump.log").exists():
        pytest.skip("candump (Debian package can-utils) is not installed")
    seen = []
    for line in _read(work, "candump.log").splitlines():     # (time) vcan0 1A2#0011...
        parts = line.split()
        if len(parts) == 3 and "#" in parts[2]:
            ident, data = parts[2].split("#", 1)
            seen.append((int(ident, 16), bytes.fromhex(data)))
    with can.LogReader(str(work / "lock.asc")) as reader:
        logged = [(m.arbitration_id, bytes(m.data)) for m in reader]
    assert logged
    it = iter(seen)
    assert all(f in it for f in logged)        # a subsequence: candump saw the other runs too


def test_fault_profile_over_vcan0(session):
    from hil.receive import FAULT_CLASSES, FRAME_FAULTS

    work, _ = session
    assert _read(work, "faults.rc").strip() == "0", _read(work, "faults.err")[-3000:]
    h = json.loads(_read(work, "faults.json"))["hil"]
    for c in FAULT_CLASSES:
        want = 2 if c in FRAME_FAULTS else 0          # 1 per direction; no stops
        assert h["faults"][c] == {"injected": want, "detected": want}, c
    assert h["faults_ok"]


def test_plant_and_controller_standalone_in_real_time(session):
    """Each node as its own process on vcan0, the real-time clock: all 60 stages, every status
    set and command accounted for."""
    work, _ = session
    assert _read(work, "plant.rc").strip() == "0", _read(work, "plant.out")[-3000:]
    assert _read(work, "ctl.rc").strip() == "0", _read(work, "ctl.out")[-3000:]
    p = json.loads(_read(work, "plant.json"))
    c = json.loads(_read(work, "ctl.json"))
    assert p["plant"]["transport"] == "socketcan" and p["plant"]["clock"] == "realtime"
    assert p["plant"]["n_stages"] == p["metrics"]["n_stages"] == 60
    assert c["end"] == "finished" and c["answered"] + c["held"] >= 1
