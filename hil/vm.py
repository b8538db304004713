"""``emt hil vm``: one command in a throwaway virtual machine whose kernel has CAN (docs/hil.md).

Many machines have no kernel CAN (containers, WSL, CI runners): there the ``socketcan`` transport
cannot run. This module boots the host's own Debian kernel under QEMU (TCG, no network), with a
small initramfs built from that kernel's modules and a static busybox, brings ``vcan0`` up, and
runs one command in the host's own files:

* shared over 9p (virtio), at the same paths as on the host: the system (``/usr`` and the
  top-level folders that are not links into it), the Python environment (``sys.prefix``,
  ``sys.base_prefix`` and every folder on ``sys.path``), the project and emtmpc's cache folder
  (the DP results the metrics need; solved again under emulation they take minutes), read-only;
  the current working folder read-write (it holds the command's inputs and outputs), and
  numba's cache for the guest's CPU, kept for the next VM;
* the guest's own, in its memory: ``/tmp``, ``/run``, ``/dev/shm``, the home folder when it is
  not shared, and a minimal ``/etc`` (passwd and group lines, hosts, the loader's cache);
* the command's standard output and error stream back through two virtio serial ports, its exit
  code through a third; standard input is ``/dev/null``.

The VM has no network device and nothing listens: the serial console and the three ports are
pipes to this process, there is no monitor, no display and no remote debugger. QEMU runs in its
own session, gets SIGKILL if this process dies (``PR_SET_PDEATHSIG``) and is killed on every way
out of :func:`run_in_vm` (the end, a timeout, Ctrl-C, SIGTERM, an error).

The initramfs holds busybox and the 15 or so modules that CAN, vcan, 9p and virtio need, found
with ``modinfo`` (dependencies first), decompressed where the kernel ships them as ``.ko.xz``,
``.ko.zst`` or ``.ko.gz``. It is cached in the user cache folder (``emt cache``), one file per
kernel version and recipe.

Why TCG and ``-cpu max``: KVM is faster where it works, but on the machines this was built on a
KVM guest hung at "Booting from ROM" (100 % system time, 8 minutes); TCG boots in about 2 s.
With QEMU's default CPU model the host's Python (built for the host's instruction set) dies with
"Illegal instruction"; ``max`` emulates every feature TCG can.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import pwd
import re
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from emtmpc.errors import EmtError

log = logging.getLogger(__name__)

QEMU = "qemu-system-x86_64"
#: the Debian packages that bring what the VM needs
PACKAGES = {"qemu": "qemu-system-x86", "kernel": "linux-image-amd64", "busybox": "busybox-static",
            "modinfo": "kmod", "zstd": "zstd"}
#: the modules the guest loads (their dependencies come first, found by ``modinfo``): virtio PCI
#: devices, 9p over virtio for the shared folders, the virtio console for the command's streams,
#: raw CAN sockets and the virtual CAN interface
ROOT_MODULES = ("virtio_pci", "virtio_console", "9pnet_virtio", "9p", "can_raw", "vcan")
#: what the guest needs for vcan0: without one of them the kernel cannot give vcan0
CAN_MODULES = ("can", "can_raw", "can_dev", "vcan")
#: the guest's memory: two Python processes with numpy, scipy, cvxpy and cantools take about
#: 0.6 GB; the rest holds the guest's tmpfs (/tmp) and page cache
MEMORY_MB = 2048
#: two virtual CPUs: the plant and the controller run as two processes (QEMU's TCG runs each
#: virtual CPU on its own host thread)
CPUS = 2
#: 9p message size: 256 KiB (the kernel's virtio transport takes up to 512 KiB; larger messages
#: read Python's many small files no faster)
MSIZE = 262144
#: exit codes for the two failures of the command itself, as a shell and ``timeout(1)`` give them
EXIT_NOT_FOUND = 127
EXIT_TIMEOUT = 124
#: host variables that name things of the host's session the guest does not have
DROP_ENV = ("DISPLAY", "WAYLAND_DISPLAY", "SSH_AUTH_SOCK", "SSH_AGENT_PID", "DBUS_SESSION_BUS_ADDRESS",
            "XDG_RUNTIME_DIR", "XAUTHORITY", "TMUX", "STY", "OLDPWD")
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


class VMError(EmtError):
    """The VM cannot run the command (something missing on the host or in the guest), or the
    command was not found or did not finish in time. ``exit_code`` is what the CLI returns."""

    def __init__(self, message: str, exit_code: int = 2) -> None:
        super().__init__(message)
        self.exit_code = exit_code


# ------------------------------------------------------------------------------ the host's parts
def host_has_vcan(name: str = "vcan0") -> bool:
    """The host kernel has the interface already (then the VM is not needed)."""
    return Path("/sys/class/net", name).exists()


def find_qemu() -> str:
    path = shutil.which(QEMU)
    if path is None:
        raise VMError(f"{QEMU} not found on PATH: install the Debian package {PACKAGES['qemu']}")
    return path


def kernel_version(image: Path) -> str:
    """The release string of an x86 Linux kernel image (bzImage), read from its setup header:
    the ``HdrS`` magic at 0x202, the offset of the version string (minus 0x200) at 0x20E."""
    try:
        with open(image, "rb") as f:
            head = f.read(0x10000)
    except OSError as exc:
        hint = " (run as root, or copy it to a readable place)" if isinstance(exc, PermissionError) else ""
        raise VMError(f"kernel {image}: cannot read it: {exc.strerror}{hint}") from None
    if len(head) < 0x210 or head[0x202:0x206] != b"HdrS":
        raise VMError(f"kernel {image}: not an x86 Linux kernel image (no bzImage header)")
    at = struct.unpack_from("<H", head, 0x20E)[0] + 0x200
    end = head.find(b"\0", at)
    if not 0x200 < at < len(head) or end < 0:
        raise VMError(f"kernel {image}: its header has no version string")
    return head[at:end].decode("ascii", "replace").split()[0]


@dataclass(frozen=True)
class Kernel:
    image: Path
    version: str
    modules: Path          # the kernel's modules folder (/lib/modules/VERSION)


def _version_key(v: str) -> tuple:
    return tuple(int(p) if p.isdigit() else 0 for p in re.split(r"[.\-+]", v))


def find_kernel(image: Path | None = None, modules: Path | None = None) -> Kernel:
    """The kernel to boot: ``image`` (its version from its header), else the newest
    ``/boot/vmlinuz-*`` whose modules are installed; its modules in ``modules``, else
    ``/lib/modules/VERSION``."""
    if image is None:
        found = []
        for p in Path("/boot").glob("vmlinuz-*"):
            v = p.name[len("vmlinuz-"):]
            if (Path("/lib/modules") / v / "kernel").is_dir():
                found.append((v, p))
        if not found:
            raise VMError("no kernel in /boot (vmlinuz-*) with its modules in /lib/modules: install "
                          f"the Debian package {PACKAGES['kernel']}, or give --kernel PATH")
        image = max(found, key=lambda vp: _version_key(vp[0]))[1]
    elif not image.is_file():
        raise VMError(f"--kernel {image}: no such file")
    version = kernel_version(image)
    mods = modules if modules is not None else Path("/lib/modules") / version
    if not mods.is_dir():
        raise VMError(f"kernel {image} (version {version}): no modules folder {mods}; install its "
                      "modules (the Debian package of that kernel), or give --modules DIR")
    return Kernel(image=image, version=version, modules=mods)


def find_busybox() -> Path:
    for cand in (shutil.which("busybox"), "/bin/busybox", "/usr/bin/busybox"):
        if cand and Path(cand).is_file():
            path = Path(cand).resolve()
            if not _is_static(path):
                raise VMError(f"busybox {path} is linked dynamically (the initramfs has no C library): "
                              f"install the Debian package {PACKAGES['busybox']}")
            return path
    raise VMError(f"busybox not found: install the Debian package {PACKAGES['busybox']}")


def _is_static(elf: Path) -> bool:
    """An ELF file without a program interpreter (PT_INTERP) is statically linked."""
    data = elf.read_bytes()[:65536]
    if data[:4] != b"\x7fELF" or data[4] != 2:      # 64-bit only (x86-64 guests)
        return False
    phoff, = struct.unpack_from("<Q", data, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    return all(struct.unpack_from("<I", data, phoff + i * phentsize)[0] != 3 for i in range(phnum))


# -------------------------------------------------------------------------------------- modules
_KO = re.compile(r"^(?P<name>.+)\.ko(?:\.(?P<z>xz|zst|gz))?$")


def _norm(name: str) -> str:
    return name.replace("-", "_")


def module_index(modules: Path) -> dict[str, Path]:
    """Every module file under the kernel's modules folder by its name (``-`` read as ``_``,
    as the kernel does)."""
    out: dict[str, Path] = {}
    for p in sorted(modules.rglob("*.ko*")):
        m = _KO.match(p.name)
        if m:
            out.setdefault(_norm(m["name"]), p)
    return out


def builtin_modules(modules: Path) -> set[str]:
    """The modules compiled into the kernel (``modules.builtin``)."""
    path = modules / "modules.builtin"
    if not path.is_file():
        return set()
    return {_norm(Path(line.strip()).name.split(".ko")[0]) for line in path.read_text().splitlines()
            if line.strip()}


def modinfo_depends(path: Path) -> list[str]:
    """The modules ``path`` depends on, from ``modinfo -F depends``."""
    if shutil.which("modinfo") is None:
        raise VMError(f"modinfo not found: install the Debian package {PACKAGES['modinfo']}")
    if path.suffix in (".xz", ".zst", ".gz"):     # kmod may be built without that decompressor
        with tempfile.TemporaryDirectory(prefix="emt-vm-mod-") as tmp:
            plain = Path(tmp) / path.name.rsplit(".", 1)[0]
            plain.write_bytes(read_module(path))
            return modinfo_depends(plain)
    r = subprocess.run(["modinfo", "-F", "depends", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        raise VMError(f"modinfo {path}: {r.stderr.strip() or 'failed'}")
    return [_norm(d) for d in r.stdout.strip().split(",") if d]


def module_closure(kernel: Kernel, roots: Sequence[str] = ROOT_MODULES,
                   depends: Callable[[Path], list[str]] = modinfo_depends) -> list[tuple[str, Path]]:
    """The modules to load, each after the ones it depends on: ``roots`` and their dependencies,
    less those built into the kernel."""
    index, builtin = module_index(kernel.modules), builtin_modules(kernel.modules)
    order: list[tuple[str, Path]] = []
    done: set[str] = set()

    def visit(name: str, why: str, path_: tuple[str, ...]) -> None:
        if name in done or name in builtin:
            return
        if name in path_:
            raise VMError(f"kernel {kernel.version}: modules depend on each other in a circle: "
                          + " -> ".join((*path_, name)))
        file = index.get(name)
        if file is None:
            if name in CAN_MODULES:
                raise VMError(f"kernel {kernel.version} has no vcan: module {name} is neither in "
                              f"{kernel.modules} nor built in (it needs CONFIG_CAN, CONFIG_CAN_RAW "
                              f"and CONFIG_CAN_VCAN); install the Debian package {PACKAGES['kernel']} "
                              "or give --kernel PATH")
            raise VMError(f"kernel {kernel.version}: module {name} ({why}) is neither in "
                          f"{kernel.modules} nor built in")
        for dep in depends(file):
            visit(dep, f"needed by {name}", (*path_, name))
        done.add(name)
        order.append((name, file))

    for root in roots:
        visit(_norm(root), "for the VM", ())
    return order


def read_module(path: Path) -> bytes:
    """A module's ELF bytes, decompressed (``.ko.xz``, ``.ko.zst``, ``.ko.gz``): the initramfs's
    busybox ``insmod`` loads plain files only."""
    data = path.read_bytes()
    if path.name.endswith(".xz"):
        import lzma

        return lzma.decompress(data)
    if path.name.endswith(".gz"):
        import gzip

        return gzip.decompress(data)
    if path.name.endswith(".zst"):
        try:
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        except ImportError:
            pass
        if shutil.which("zstd") is None:
            raise VMError(f"{path}: a zstd-compressed module, and neither the Python package "
                          f"zstandard nor the zstd command is here: install the Debian package "
                          f"{PACKAGES['zstd']}")
        return subprocess.run(["zstd", "-dc", str(path)], capture_output=True, check=True).stdout
    return data


# ---------------------------------------------------------------------------------------- cpio
@dataclass(frozen=True)
class Entry:
    """One member of a cpio archive: a folder, a file, a symbolic link or a device node."""

    name: str                       # without the leading "/"
    mode: int                       # type and permission bits (stat.S_IF* | 0o755)
    data: bytes = b""               # a file's bytes, a link's target
    rdev: tuple[int, int] = (0, 0)  # a device node's major and minor


def cpio(entries: Iterable[Entry]) -> bytes:
    """A cpio archive in the "newc" format the kernel unpacks as an initramfs (Documentation/
    driver-api/early-userspace/buffer-format.rst): 110-byte ASCII headers, names and data padded
    to 4 bytes, ``TRAILER!!!`` at the end. Owner root, time 0: the same entries give the same
    bytes."""
    out = bytearray()

    def pad() -> None:
        out.extend(b"\0" * (-len(out) % 4))

    def member(ino: int, e: Entry) -> None:
        name = e.name.encode() + b"\0"
        fields = (ino, e.mode, 0, 0, 1, 0, len(e.data), 0, 0, e.rdev[0], e.rdev[1], len(name), 0)
        out.extend(b"070701" + b"".join(b"%08X" % v for v in fields))
        out.extend(name)
        pad()
        out.extend(e.data)
        pad()

    for ino, e in enumerate(entries, start=1):
        member(ino, e)
    member(0, Entry("TRAILER!!!", 0))
    return bytes(out)


def _dir(name: str) -> Entry:
    return Entry(name, stat.S_IFDIR | 0o755)


def _file(name: str, data: bytes | str, mode: int = 0o644) -> Entry:
    return Entry(name, stat.S_IFREG | mode, data.encode() if isinstance(data, str) else data)


# ------------------------------------------------------------------------------ the guest's init
# Runs as PID 1 in the initramfs (busybox sh). The status port (/dev/vport0p3) carries one line
# for the host: "exit RC", "notfound NAME", "novcan WHY" or "error WHAT".
INIT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
off() { echo "emt-vm: off $(cat /proc/uptime)" > /dev/console; sync; poweroff -f; sleep 10; }
say() { echo "$*" > /dev/vport0p3; }
die() { echo "emt-vm: $*" > /dev/console; [ -c /dev/vport0p3 ] && say "error $*"; off; }
while read -r m; do
    insmod "/modules/$m.ko" 2>/tmp.err || die "insmod $m: $(cat /tmp.err)"
done < /emt/modules
n=0
while [ ! -c /dev/vport0p3 ] && [ $n -lt 100 ]; do sleep 0.05; n=$((n + 1)); done
[ -c /dev/vport0p3 ] || die "no virtio serial port /dev/vport0p3"
ip link set up dev lo
if ! ip link add dev vcan0 type vcan 2>/tmp.err || ! ip link set up dev vcan0 2>>/tmp.err; then
    say "novcan $(cat /tmp.err)"; off
fi
echo "emt-vm: job $(cat /proc/uptime)" > /dev/console
. /job/job.sh
R=/newroot
mount -t tmpfs -o mode=0755 root $R
for d in proc sys dev tmp run etc .emt-vm; do mkdir -p $R/$d; done
mount -t proc proc $R/proc
mount -t sysfs sysfs $R/sys
mount -t devtmpfs devtmpfs $R/dev
mkdir -p $R/dev/shm $R/dev/pts
mount -t tmpfs -o mode=1777 shm $R/dev/shm
mount -t devpts devpts $R/dev/pts
mount -t tmpfs -o mode=1777 tmp $R/tmp
mount -t tmpfs -o mode=0755 run $R/run
cp -a /job/etc/. $R/etc/
cp /job/run.sh $R/.emt-vm/run.sh
while read -r target name; do ln -s "$target" "$R/$name"; done < /job/links
n=0      # the 9p devices are probed asynchronously: wait for every share's tag
while [ "$(ls /sys/bus/virtio/drivers/9pnet_virtio 2>/dev/null | grep -c '^virtio')" \
        -lt "$(grep -c . /job/shares)" ] && [ $n -lt 200 ]; do sleep 0.05; n=$((n + 1)); done
while read -r tag opts path; do
    mkdir -p "$R$path" 2>/dev/null
    mount -t 9p -o "trans=virtio,version=9p2000.L,msize=$MSIZE,$opts" "$tag" "$R$path" 2>/tmp.err \
        || die "mount $path: $(cat /tmp.err)"
done < /job/shares
[ -n "$GUEST_HOME" ] && mkdir -p "$R$GUEST_HOME" 2>/dev/null
echo "emt-vm: run $(cat /proc/uptime)" > /dev/console
env -i chroot $R /bin/sh /.emt-vm/run.sh "$@"
rc=$?
[ $rc -ge 200 ] && say "error the guest's shell could not run the command (status $rc)"
sync
off
"""

# Runs in the shared tree (the host's /bin/sh); the job writes the exports and the command.
RUN = r"""
cd "$EMT_VM_CWD" || { echo "error cannot enter $EMT_VM_CWD" > /dev/vport0p3; exit 0; }
if ! command -v "$1" >/dev/null 2>&1; then
    echo "notfound $1" > /dev/vport0p3; exit 0
fi
"$@" </dev/null >/dev/vport0p1 2>/dev/vport0p2
echo "exit $?" > /dev/vport0p3
exit 0
"""


def _initramfs_key(kernel: Kernel, busybox: Path, modules: list[tuple[str, Path]]) -> str:
    h = hashlib.sha256(INIT.encode())
    for p in (busybox, *(m for _, m in modules)):
        st = p.stat()
        h.update(f"{p}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def build_initramfs(kernel: Kernel, busybox: Path, modules: list[tuple[str, Path]]) -> bytes:
    entries = [_dir(d) for d in ("bin", "dev", "proc", "sys", "newroot", "modules", "emt", "job")]
    entries.append(Entry("dev/console", stat.S_IFCHR | 0o600, rdev=(5, 1)))
    entries.append(_file("bin/busybox", busybox.read_bytes(), 0o755))
    entries.append(Entry("bin/sh", stat.S_IFLNK | 0o777, b"busybox"))
    entries.append(_file("init", INIT, 0o755))
    entries.append(_file("emt/modules", "".join(f"{n}\n" for n, _ in modules)))
    entries += [_file(f"modules/{n}.ko", read_module(p)) for n, p in modules]
    return cpio(entries)


def cached_initramfs(kernel: Kernel, note: Callable[[str], None] = log.info) -> Path:
    """The initramfs for ``kernel`` from the user cache folder, built on first use."""
    from emtmpc.cache import cache_dir
    from emtmpc.io import write_atomic

    busybox = find_busybox()
    modules = module_closure(kernel)
    path = cache_dir("vm") / f"initramfs-{kernel.version}-{_initramfs_key(kernel, busybox, modules)}.cpio"
    if not path.is_file():
        note(f"hil vm: building the initramfs for kernel {kernel.version} ({len(modules)} modules: "
             f"{' '.join(n for n, _ in modules)}) -> {path}")
        write_atomic(path, build_initramfs(kernel, busybox, modules))
    return path


# ------------------------------------------------------------------------------------ the shares
@dataclass(frozen=True)
class Share:
    path: Path
    writable: bool


def _system_top() -> tuple[list[Path], list[tuple[str, str]]]:
    """The host's system folders to share (``/usr`` and the top-level folders of libraries and
    programs that are not links into it) and the links to make (merged-/usr systems)."""
    shares, links = [Path("/usr")], []
    for name in ("bin", "sbin", "lib", "lib32", "lib64", "libx32"):
        p = Path("/") / name
        if p.is_symlink():
            links.append((os.readlink(p), name))
        elif p.is_dir():
            shares.append(p)
    return shares, links


def _python_paths() -> list[Path]:
    paths = {Path(p).resolve() for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    paths.add(Path(sys.executable).resolve().parent.parent)
    for p in sys.path:
        if p and Path(p).is_dir():
            paths.add(Path(p).resolve())
    return sorted(paths)


def project_root() -> Path:
    """The folder holding the ``emtmpc`` and ``hil`` packages (the project, or site-packages)."""
    return Path(__file__).resolve().parent.parent


def _inside(p: Path, folder: Path) -> bool:
    return p == folder or folder in p.parents


def plan_shares(cwd: Path, read_only: Iterable[Path], writable: Iterable[Path] = ()) -> list[Share]:
    """What the guest mounts, parents first: the read-only folders, ``cwd`` and ``writable``
    read-write.

    A read-only folder inside another one is dropped (it is there already) unless a read-write
    one lies between them; one inside a read-write folder is mounted over it and stays
    read-only (the Python environment of a project run from its own folder); a folder that is
    both is read-write (the project, when run from its root)."""
    cwd = cwd.resolve()
    if cwd == Path("/") or any(_inside(cwd, Path(g)) for g in ("/proc", "/sys", "/dev")):
        raise VMError(f"the current folder {cwd} cannot be shared read-write (it would share the "
                      "whole system or the guest's own /proc, /sys, /dev): run from a project folder")
    rw = sorted({cwd, *(Path(p).resolve() for p in writable)}, key=lambda p: (len(p.parts), str(p)))
    ro = sorted({Path(p).resolve() for p in read_only} - set(rw), key=lambda p: (len(p.parts), str(p)))
    kept: list[Path] = []
    for p in ro:
        if not any(_inside(p, k) and not any(w != k and _inside(w, k) and _inside(p, w) for w in rw)
                   for k in kept):
            kept.append(p)
    shares = [Share(p, False) for p in kept] + [Share(p, True) for p in rw]
    return sorted(shares, key=lambda s: len(s.path.parts))


def guest_numba_cache() -> Path:
    """numba's cache for the guest's CPU (QEMU's ``max`` model, not the host's): compiled once,
    kept in the user cache folder for the next VM."""
    from emtmpc.cache import cache_dir

    path = cache_dir("vm") / "numba"
    path.mkdir(exist_ok=True)
    return path


def default_shares(cwd: Path) -> tuple[list[Share], list[tuple[str, str]]]:
    """The system, the Python environment, the project and emtmpc's cache folder (DP results
    the guest would otherwise recompute under emulation) read-only; ``cwd`` and the guest's
    numba cache read-write."""
    from emtmpc.cache import cache_root

    system, links = _system_top()
    ro = [*system, *_python_paths(), project_root()]
    if cache_root().is_dir():
        ro.append(cache_root())
    return plan_shares(cwd, ro, [guest_numba_cache()]), links


# ------------------------------------------------------------------------------------- the job
def _etc() -> list[Entry]:
    uid, gid = os.getuid(), os.getgid()
    try:
        me = pwd.getpwuid(uid)
        name, home = me.pw_name, me.pw_dir
    except KeyError:
        name, home = f"user{uid}", "/"
    passwd = "root:x:0:0:root:/root:/bin/sh\n" + (f"{name}:x:{uid}:{gid}::{home}:/bin/sh\n" if uid else "")
    group = "root:x:0:\n" + (f"{name}:x:{gid}:\n" if gid else "")
    out = [_dir("job/etc"), _file("job/etc/passwd", passwd), _file("job/etc/group", group),
           _file("job/etc/hosts", "127.0.0.1 localhost\n::1 localhost\n"),
           _file("job/etc/nsswitch.conf", "passwd: files\ngroup: files\nhosts: files\n"),
           _file("job/etc/resolv.conf", "")]
    cache = Path("/etc/ld.so.cache")
    if cache.is_file():
        out.append(_file("job/etc/ld.so.cache", cache.read_bytes()))
    return out


def guest_environment(env: dict[str, str], numba_cache: Path | None = None) -> dict[str, str]:
    """The command's environment in the guest: the host's, less the variables that name parts
    of the host's session (display, agents, runtime folder), plus ``EMT_HIL_VM=1`` and numba's
    cache for the guest's CPU."""
    out = {k: v for k, v in env.items() if _ENV_NAME.match(k) and k not in DROP_ENV}
    out["EMT_HIL_VM"] = "1"
    if numba_cache is not None:
        out["NUMBA_CACHE_DIR"] = str(numba_cache)
    return out


def job_archive(command: Sequence[str], cwd: Path, shares: list[Share], links: list[tuple[str, str]],
                env: dict[str, str]) -> bytes:
    """The per-run part of the initramfs (appended to the cached one: the kernel unpacks
    concatenated archives in order): the shares, the command, its environment and /etc."""
    for s in shares:
        if "\n" in str(s.path):
            raise VMError(f"folder {str(s.path)!r}: a name with a line break cannot be shared")
    lines = []
    for i, s in enumerate(shares):
        # read-only shares are cached in the guest (nothing changes them during a run); the
        # read-write one is not (the host reads the results the moment the guest ends)
        opts = "rw,cache=none" if s.writable else "ro,cache=loose"
        lines.append(f"emt{i} {opts} {s.path}\n")
    exports = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in sorted(env.items()))
    home = env.get("HOME", "")
    job = (f"MSIZE={MSIZE}\nGUEST_HOME={shlex.quote(home)}\n"
           f"set -- {' '.join(shlex.quote(c) for c in command)}\n")
    run = exports + f"export EMT_VM_CWD={shlex.quote(str(cwd))}\n" + RUN
    return cpio([_file("job/job.sh", job), _file("job/run.sh", run), _file("job/shares", "".join(lines)),
                 _file("job/links", "".join(f"{t} {n}\n" for t, n in links)), *_etc()])


# ----------------------------------------------------------------------------------- the run
def qemu_args(qemu: str, kernel: Kernel, initrd: Path, shares: list[Share], fds: dict[str, int],
              memory_mb: int = MEMORY_MB, cpus: int = CPUS) -> list[str]:
    """The QEMU command line: TCG, ``-cpu max``, no defaults (no monitor, display, network,
    serial or parallel port), the serial console and three virtio ports on inherited pipes, one
    9p device per share."""
    args = [qemu, "-name", "emt-hil-vm", "-nodefaults", "-no-user-config", "-display", "none",
            "-nic", "none", "-machine", "pc", "-accel", "tcg", "-cpu", "max", "-smp", str(cpus),
            "-m", str(memory_mb), "-no-reboot", "-kernel", str(kernel.image), "-initrd", str(initrd),
            "-append", "console=ttyS0 panic=-1 loglevel=4 printk.time=1 rdinit=/init",
            "-chardev", f"file,id=con,path=/dev/fd/{fds['console']}", "-serial", "chardev:con",
            "-device", "virtio-serial-pci,id=vser"]
    for nr, port in enumerate(("stdout", "stderr", "status"), start=1):
        args += ["-chardev", f"file,id={port},path=/dev/fd/{fds[port]}",
                 "-device", f"virtserialport,bus=vser.0,nr={nr},chardev={port},name=emt.{port}"]
    for i, s in enumerate(shares):
        args += ["-virtfs", f"local,path={s.path},mount_tag=emt{i},security_model=none,"
                            f"multidevs=remap,id=fs{i}" + ("" if s.writable else ",readonly=on")]
    return args


def _die_with_parent() -> None:       # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)     # PR_SET_PDEATHSIG


def _pump(fd: int, sink: BinaryIO | None, keep: deque | None = None) -> threading.Thread:
    """Copy what comes on pipe ``fd`` to ``sink`` as it comes (and keep it in ``keep``)."""
    def run(out: BinaryIO | None) -> None:
        with os.fdopen(fd, "rb", buffering=0) as f:
            while chunk := f.read(65536):
                if keep is not None:
                    keep.append(chunk)
                if out is not None:
                    try:
                        out.write(chunk)
                        out.flush()
                    except (OSError, ValueError):      # the reader went away: keep draining
                        out = None

    t = threading.Thread(target=run, args=(sink,), name=f"emt-vm-pipe-{fd}", daemon=True)
    t.start()
    return t


def _last_line(chunks: Iterable[bytes]) -> str:
    text = b"".join(chunks).decode("utf-8", "replace")
    lines = [ln.strip() for ln in text.replace("\r", "\n").splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def run_in_vm(command: Sequence[str], *, kernel: Path | None = None, modules: Path | None = None,
              timeout_s: float = 600.0, stdout: BinaryIO | None = None, stderr: BinaryIO | None = None,
              console: BinaryIO | None = None, cwd: Path | None = None,
              env: dict[str, str] | None = None, note: Callable[[str], None] = log.info,
              memory_mb: int = MEMORY_MB, cpus: int = CPUS) -> int:
    """Run ``command`` in a throwaway VM with ``vcan0`` up; return its exit code.

    Its output streams to ``stdout`` and ``stderr`` as it comes (binary files; None: dropped),
    the kernel's console to ``console``. Raises :class:`VMError` when something the VM needs is
    missing, when the command is not found in the guest (``exit_code`` 127) and when the guest
    does not finish within ``timeout_s`` (124). QEMU is gone when this returns or raises.
    """
    if not command:
        raise VMError("no command given: emt hil vm [OPTIONS] -- COMMAND [ARGS...]")
    qemu = find_qemu()
    k = find_kernel(kernel, modules)
    base = cached_initramfs(k, note)
    cwd = (cwd or Path.cwd()).resolve()
    shares, links = default_shares(cwd)
    job = job_archive(command, cwd, shares, links, guest_environment(dict(os.environ if env is None else env),
                                                                      guest_numba_cache()))
    log.info("hil vm: kernel %s, shares %s", k.version,
             ", ".join(f"{s.path} ({'rw' if s.writable else 'ro'})" for s in shares))
    with tempfile.TemporaryDirectory(prefix="emt-vm-") as tmp:
        initrd = Path(tmp) / "initrd.cpio"
        with open(initrd, "wb") as f:
            f.write(base.read_bytes())
            f.write(job)
        pipes = {name: os.pipe() for name in ("console", "stdout", "stderr", "status")}
        args = qemu_args(qemu, k, initrd, shares, {n: w for n, (_, w) in pipes.items()}, memory_mb, cpus)
        con_tail: deque = deque(maxlen=64)
        own: deque = deque(maxlen=64)
        status: deque = deque()
        t0 = time.monotonic()
        try:
            proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, pass_fds=[w for _, w in pipes.values()],
                                    start_new_session=True, preexec_fn=_die_with_parent)
        except OSError as exc:
            for r, w in pipes.values():
                os.close(r)
                os.close(w)
            raise VMError(f"{qemu}: cannot start it: {exc.strerror}") from None
        for _, w in pipes.values():
            os.close(w)
        assert proc.stdout is not None
        threads = [_pump(pipes["console"][0], console, con_tail), _pump(pipes["stdout"][0], stdout),
                   _pump(pipes["stderr"][0], stderr), _pump(pipes["status"][0], None, status),
                   _pump(os.dup(proc.stdout.fileno()), None, own)]
        proc.stdout.close()
        try:
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                raise VMError(f"the guest did not finish within --timeout-s {timeout_s:g} s "
                              f"({shlex.join(command)}); the VM was stopped", EXIT_TIMEOUT) from None
        finally:
            _stop(proc)
            for t in threads:
                t.join(timeout=5)
        wall = time.monotonic() - t0
    return _outcome(command, proc.returncode, _last_line(status), con_tail, own, wall, note)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _outcome(command: Sequence[str], qemu_rc: int, line: str, con_tail: deque, own: deque, wall: float,
             note: Callable[[str], None]) -> int:
    word, _, rest = line.partition(" ")
    log.info("hil vm: guest ended after %.1f s (qemu exit %s, status %r)", wall, qemu_rc, line)
    if word == "exit" and rest.strip().lstrip("-").isdigit():
        return int(rest)
    if word == "notfound":
        raise VMError(f"command {rest!r} not found in the guest (its PATH is the host's, and only "
                      "the system, the Python environment, the project and the current folder are "
                      "shared)", EXIT_NOT_FOUND)
    if word == "novcan":
        raise VMError(f"the guest kernel could not create vcan0 ({rest or 'no reason given'})")
    if word == "error":
        raise VMError(f"the guest failed: {rest}")
    why = _last_line(own) or _last_line(con_tail) or "no output"
    raise VMError(f"the VM ended (qemu exit code {qemu_rc}) without reporting the command's exit "
                  f"code; last line: {why}")
