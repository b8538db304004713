"""``emt hil vm`` (issue 22): one command in a throwaway VM whose kernel has vcan0.

Without a VM: the kernel version from the image header, the modules with their dependencies
(``modinfo``, checked against the kernel's own ``modules.dep``) and decompressed, the cpio archive
(read back by the ``cpio`` tool), the shares, and the one-line errors for a missing qemu and a
kernel without vcan, as real processes.

With a VM (skipped, saying why, where qemu, a Debian kernel or busybox-static is missing): the exit
code, the two streams, the read-write current folder and the read-only project, no network and
nothing listening; a command not found, a timeout and Ctrl-C, each leaving no qemu behind; and,
where this host has no vcan0, the socketcan tests that skip here run in the guest: the transport
tests of tests/test_hil_transport.py and tests/test_hil_link.py (pytest in the guest), and
``emt hil run --transport socketcan`` in lockstep (equal bit for bit to ``emt simulate --link
dbc`` on this host), in real time and with a fault profile, both nodes standalone, with
``candump`` on the same bus.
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
        name = lambda p: Path(p).name.split(".ko")[0].replace("-", "_")   # noqa: E731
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
