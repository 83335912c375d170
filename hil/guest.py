"""A small Linux guest with real SocketCAN (``vcan0``), for hosts whose kernel has none.

    from hil.guest import run_in_guest
    res = run_in_guest(["python3", "-c", "import can; print(can.__version__)"])
    print(res.stdout, res.returncode)

What it is (docs/hil.md, "vcan0 in a guest"): Debian's own kernel (the package
``linux-image-amd64`` of the host's release, which ships can, can-raw and vcan as
modules) booted by ``qemu-system-x86_64`` under software emulation (TCG), with

- a root filesystem made by ``debootstrap --variant=minbase`` (python3, iproute2,
  kmod, busybox-static) plus the project's Python dependencies, installed by the
  host's pip into ``/usr/local/lib/roughlog/site-packages`` of that tree (the guest has no
  network and needs none), shared into the guest READ-ONLY over virtio-9p;
- the project tree (and any extra directory asked for) shared read-write at the
  SAME path as on the host;
- NO network device (``-nic none``): the guest can reach nothing but its own vcan0.

`build_image` makes the cache once (about a minute; under `cache_dir()`, an ignored
directory of the project unless ``ROUGHLOG_GUEST_CACHE`` names another); `run_in_guest`
boots it, runs one command with ``vcan0`` up (CAN FD, mtu 72), and returns its
stdout, stderr and exit status. Every boot is its own: a temporary directory for the
console pipes and the per-run initrd, removed afterwards; qemu killed by PID on any
error, timeout or signal, and it dies with its parent (``PR_SET_PDEATHSIG``).

Boot path (each choice fixes a pitfall measured on these machines, see docs/hil.md):
the uncompressed ``vmlinux`` taken out of the package's bzImage (its XZ decompressor
crawls under TCG; ``CONFIG_PVH`` lets qemu boot the ELF), ``-M q35`` with
``no_timer_check``, a static busybox ``/init`` in the initrd that loads the 9p
modules and mounts the root, the command's output on virtio consoles fed into
named pipes, ``poweroff -f`` at the end (``panic=-1 -no-reboot`` as the backstop).
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import importlib.metadata
import json
import lzma
import os
import re
import select
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from edge.errors import RoughlogError

Log = Callable[[str], None]

#: The project tree (shared read-write into the guest at this same path).
PROJECT_DIR = Path(__file__).resolve().parents[1]

#: Bump when the image's layout changes: a cache of another format is rebuilt.
IMAGE_FORMAT = 1

#: Debian packages of the guest's root filesystem (besides minbase).
GUEST_PACKAGES = ("python3", "iproute2", "kmod", "busybox-static")

#: Where the guest finds the project's Python dependencies.
GUEST_SITE = "/usr/local/lib/roughlog/site-packages"

#: Kernel module directories kept from the kernel package (the rest is not needed:
#: the initrd's 9p stack, virtio consoles, and SocketCAN with vcan).
_MODULE_DIRS = ("kernel/net/can", "kernel/drivers/net/can", "kernel/net/9p", "kernel/fs/9p", "kernel/fs/netfs",
                "kernel/fs/fscache", "kernel/drivers/virtio", "kernel/drivers/char", "kernel/lib")

#: Modules the initrd loads, in this order when present (the rest are built in).
_INITRD_MODULES = ("virtio", "virtio_ring", "virtio_pci_modern_dev", "virtio_pci_legacy_dev", "virtio_pci",
                   "virtio_console", "netfs", "fscache", "9pnet", "9pnet_virtio", "9p")

#: Output ports of the guest (virtconsoles hvc0..2): the command's stdout, stderr, exit status.
_PORTS = ("stdout", "stderr", "status")


class GuestError(RoughlogError, RuntimeError):
    """The guest could not be built or booted; the message says why."""


class GuestTimeout(GuestError):
    """The command did not finish in time (qemu was killed); `result` holds the output so far."""

    def __init__(self, message: str, result: GuestResult) -> None:
        super().__init__(message)
        self.result = result


@dataclass
class GuestResult:
    """What a command in the guest did: its exit status and output, and what the run cost."""

    returncode: int
    stdout: str
    stderr: str
    wall_s: float
    qemu_returncode: int | None = None
    accel: str = "tcg"
    vcpus: int = 1
    memory_mb: int = 0
    console: str = ""  # the guest kernel's console (only with verbose=True)


# --------------------------------------------------------------------------- availability


def cache_dir() -> Path:
    """Where the guest image is cached: ``$ROUGHLOG_GUEST_CACHE``, else ``.cache/guest``
    in the project tree (ignored by git)."""
    env = os.environ.get("ROUGHLOG_GUEST_CACHE")
    return Path(env) if env else PROJECT_DIR / ".cache" / "guest"


def guest_status() -> tuple[bool, str]:
    """Whether this machine can build and boot the guest: (True, "") or (False, why)."""
    if sys.platform != "linux":
        return False, "the guest harness runs on Linux hosts only"
    if os.geteuid() != 0:
        return False, "building the guest needs root (debootstrap, chroot)"
    for tool, pkg in (("qemu-system-x86_64", "qemu-system-x86"), ("debootstrap", "debootstrap"),
                      ("apt-get", "apt"), ("dpkg-deb", "dpkg")):
        if shutil.which(tool) is None:
            return False, f"the program {tool!r} is not installed (Debian package {pkg})"
    if not Path("/bin/busybox").exists() or "static" not in _file_kind(Path("/bin/busybox")):
        return False, "a static /bin/busybox is needed for the guest's init (Debian package busybox-static)"
    return True, ""


def _file_kind(path: Path) -> str:
    """'static' for an ELF without a program interpreter (statically linked), else 'dynamic'."""
    try:
        data = path.read_bytes()[:4096]
    except OSError:
        return ""
    return "dynamic" if b"/lib64/ld-linux" in data or b"ld-linux-x86-64" in data else "static"


def accel_note() -> str:
    """Why the guest runs under TCG: /dev/kvm here (when present) is a nested PVM device
    that boots only PVM kernels; a stock kernel needs vmx/svm."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    if Path("/dev/kvm").exists() and re.search(r"\b(vmx|svm)\b", flags) and not Path("/sys/module/kvm_pvm").exists():
        return "kvm"
    return "tcg"


# --------------------------------------------------------------------------- the image


@dataclass(frozen=True)
class GuestImage:
    """A built guest: the root filesystem, the uncompressed kernel, the initrd's base."""

    root: Path
    kernel_version: str

    @property
    def rootfs(self) -> Path:
        return self.root / "rootfs"

    @property
    def vmlinux(self) -> Path:
        return self.root / "vmlinux"

    @property
    def initrd(self) -> Path:
        return self.root / "initrd.cpio"


#: Test packages the guest gets too, so that the suite's own SocketCAN tests run there
#: unchanged (``python3 -m pytest tests/...::test_...`` in the guest).
GUEST_TEST_PACKAGES = ("pytest", "hypothesis")


def python_requirements() -> list[str]:
    """The project's runtime dependencies and `GUEST_TEST_PACKAGES`, pinned to the
    versions installed on the host (so the guest runs the libraries the host does)."""
    import tomllib

    deps = tomllib.loads((PROJECT_DIR / "pyproject.toml").read_text())["project"]["dependencies"]
    out = []
    for spec in [*deps, *GUEST_TEST_PACKAGES]:
        name = re.split(r"[<>=!~ \[;]", spec, maxsplit=1)[0]
        try:
            out.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(spec)
    return sorted(out)


def _image_key() -> str:
    """What the root filesystem and kernel depend on (the Python packages are checked apart)."""
    text = json.dumps({"format": IMAGE_FORMAT, "packages": GUEST_PACKAGES, "modules": _MODULE_DIRS,
                       "release": _release()})
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _read_meta(root: Path) -> dict:
    try:
        meta = json.loads((root / "image.json").read_text())
        return meta if isinstance(meta, dict) else {}
    except (OSError, ValueError):
        return {}


def _base_ok(root: Path, meta: dict) -> bool:
    return (meta.get("key") == _image_key() and (root / "vmlinux").is_file() and (root / "initrd.cpio").is_file()
            and (root / "rootfs/usr/bin/python3").exists())


def cached_image(root: Path | None = None) -> GuestImage | None:
    """The cached image if it is complete and current (kernel, root, Python packages), else None."""
    root = Path(root) if root is not None else cache_dir()
    meta = _read_meta(root)
    if not _base_ok(root, meta) or meta.get("python") != python_requirements():
        return None
    return GuestImage(root, str(meta.get("kernel_version", "")))


def build_image(root: Path | None = None, log: Log = lambda s: None, force: bool = False) -> GuestImage:
    """Build (or reuse) the guest image under `root` (default `cache_dir()`).

    Idempotent and safe to call from several processes at once (a lock file in
    `root`). Steps: the kernel package downloaded by ``apt-get download`` (never
    installed on the host), its vmlinux and the needed modules extracted; the
    root filesystem by debootstrap; the project's dependencies by the host's pip
    (binary wheels for the guest's Python); the initrd's base (static busybox,
    /init, the 9p modules). GuestError names the step that failed.
    """
    root = Path(root) if root is not None else cache_dir()
    ok, why = guest_status()
    if not ok:
        raise GuestError(why)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        img = None if force else cached_image(root)
        if img is not None:
            return img
        t0 = time.monotonic()
        reqs = python_requirements()
        meta = _read_meta(root)
        if not force and _base_ok(root, meta):
            # only the Python packages changed: reinstall them into the cached root
            site = root / "rootfs" / GUEST_SITE.lstrip("/")
            log(f"guest: pip --target {GUEST_SITE}: {' '.join(reqs)} ...")
            (root / "image.json").unlink()
            _rmtree(site)
            _pip_target(reqs, site, _guest_python_version(root / "rootfs"), log)
            meta.update(python=reqs)
            (root / "image.json").write_text(json.dumps(meta, indent=1) + "\n")
            img = cached_image(root)
            if img is None:  # pragma: no cover - just written
                raise GuestError(f"the guest image in {root} is incomplete after the update")
            return img
        for stale in ("image.json", "vmlinux", "initrd.cpio"):
            (root / stale).unlink(missing_ok=True)
        rootfs = root / "rootfs"
        _rmtree(rootfs)
        for old in root.glob("build-*"):  # left by a build that was killed
            _rmtree(old)
        tmp = Path(tempfile.mkdtemp(prefix="build-", dir=root))
        pip = None
        try:
            # the guest's Python packages download while debootstrap runs (both wait on the network)
            py_guess = _RELEASE_PYTHON.get(_release())
            site_tmp = tmp / "site-packages"
            if py_guess is not None:
                log(f"guest: pip --target {GUEST_SITE} (python {py_guess}): {' '.join(reqs)} ...")
                pip = subprocess.Popen(_pip_argv(reqs, site_tmp, py_guess), stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True)
            log("guest: downloading the kernel package ...")
            version, deb = _download_kernel(tmp)
            log(f"guest: debootstrap {_release()} minbase ({', '.join(GUEST_PACKAGES)}) ...")
            stage = tmp / "rootfs"
            _debootstrap(stage, log)
            log(f"guest: kernel {version}: vmlinux and modules ...")
            _extract_kernel(deb, version, stage, root / "vmlinux.part")
            site = stage / GUEST_SITE.lstrip("/")
            py = _guest_python_version(stage)
            if pip is not None:
                out, _ = pip.communicate()
                if pip.returncode != 0:
                    raise GuestError(f"pip install --target for the guest failed (exit {pip.returncode}): "
                                     + " | ".join(out.strip().splitlines()[-8:]))
            if pip is not None and py == py_guess:
                site.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(site_tmp), str(site))
            else:
                log(f"guest: pip --target {GUEST_SITE} (python {py}): {' '.join(reqs)} ...")
                _pip_target(reqs, site, py, log)
            _write_initrd_base(stage, version, root / "initrd.part")
            stage.rename(rootfs)
            (root / "vmlinux.part").rename(root / "vmlinux")
            (root / "initrd.part").rename(root / "initrd.cpio")
            (root / "image.json").write_text(json.dumps({
                "key": _image_key(), "kernel_version": version, "python": reqs,
                "packages": list(GUEST_PACKAGES), "built_s": round(time.monotonic() - t0, 1),
                "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, indent=1) + "\n")
        finally:
            if pip is not None and pip.poll() is None:
                pip.kill()
                pip.wait()
            _rmtree(tmp)
            for part in ("vmlinux.part", "initrd.part"):
                (root / part).unlink(missing_ok=True)
        log(f"guest: image built in {time.monotonic() - t0:.0f} s ({_du_mb(root):.0f} MB in {root})")
        img = cached_image(root)
        if img is None:  # pragma: no cover - the build just wrote it
            raise GuestError(f"the guest image in {root} is incomplete after the build")
        return img


def _unmount_under(path: Path) -> None:
    """Unmount whatever is mounted below `path` (debootstrap mounts /proc and /sys in
    its target and leaves them when it fails), deepest first, so that removing the
    tree never reaches into a live filesystem."""
    prefix = str(Path(path).resolve()) + "/"
    try:
        mounts = [line.split()[1].replace("\\040", " ") for line in Path("/proc/self/mounts").read_text().splitlines()]
    except OSError:
        return
    for mp in sorted((m for m in mounts if m.startswith(prefix)), key=len, reverse=True):
        subprocess.run(["umount", "-l", mp], capture_output=True, check=False)


def _rmtree(path: Path) -> None:
    """shutil.rmtree that first unmounts what is mounted inside the tree and never
    crosses into another filesystem."""
    path = Path(path)
    if not path.exists():
        return
    _unmount_under(path)
    dev = path.lstat().st_dev
    for dirpath, dirs, _files in os.walk(path):
        for d in dirs:
            if os.lstat(os.path.join(dirpath, d)).st_dev != dev:
                raise GuestError(f"refusing to remove {path}: {os.path.join(dirpath, d)} is still a mount point")
    shutil.rmtree(path, ignore_errors=True)


def _run(argv: Sequence[str], what: str, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(list(argv), capture_output=True, text=True, check=False, **kw)
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-8:]
        raise GuestError(f"{what} failed (exit {p.returncode}): {' | '.join(tail)}")
    return p


def _apt_lock():
    """apt runs one at a time on a shared machine (the convention here: /tmp/apt.lock)."""
    f = open("/tmp/apt.lock", "a")
    fcntl.flock(f, fcntl.LOCK_EX)
    return f


def _release() -> str:
    """The host's Debian codename (the guest is the same release)."""
    try:
        text = Path("/etc/os-release").read_text()
    except OSError:
        return "bookworm"
    m = re.search(r"^VERSION_CODENAME=(\w+)", text, re.MULTILINE)
    return m.group(1) if m else "bookworm"


def _mirror() -> str:
    """The Debian mirror apt uses here (first ``deb`` source of the host's release)."""
    texts = []
    for p in [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]:
        try:
            texts.append(p.read_text())
        except OSError:
            continue
    rel = _release()
    for text in texts:
        for block in re.split(r"\n\s*\n", text):  # deb822 stanzas
            uri = re.search(r"^URIs:\s*(\S+)", block, re.MULTILINE)
            suites = re.search(r"^Suites:\s*(.+)$", block, re.MULTILINE)
            if uri and suites and rel in suites.group(1).split() and "security" not in uri.group(1):
                return uri.group(1)
        for line in text.splitlines():  # one-line format
            f = line.split()
            if len(f) >= 3 and f[0] == "deb":
                rest = [x for x in f[1:] if not x.startswith("[")]
                if len(rest) >= 2 and rest[1] == rel and "security" not in rest[0]:
                    return rest[0]
    return "http://deb.debian.org/debian"


def _download_kernel(tmp: Path) -> tuple[str, Path]:
    """The versioned kernel package that ``linux-image-amd64`` depends on, downloaded
    into `tmp` (not installed): (kernel version, path of the .deb)."""
    p = _run(["apt-cache", "depends", "linux-image-amd64"], "apt-cache depends linux-image-amd64")
    m = re.search(r"Depends:\s*(linux-image-(\d[\w.+-]*-amd64))\s*$", p.stdout, re.MULTILINE)
    if not m:
        raise GuestError("apt-cache finds no linux-image-amd64 (run apt-get update first)")
    pkg, version = m.group(1), m.group(2)
    with _apt_lock():
        _run(["apt-get", "download", pkg], f"apt-get download {pkg}", cwd=tmp)
    debs = sorted(tmp.glob(f"{pkg}_*.deb"))
    if not debs:
        raise GuestError(f"apt-get download {pkg} left no .deb")
    return version, debs[0]


def _debootstrap(stage: Path, log: Log) -> None:
    argv = ["debootstrap", "--variant=minbase", f"--include={','.join(GUEST_PACKAGES)}", _release(), str(stage),
            _mirror()]
    with _apt_lock():
        _run(argv, "debootstrap")
    # what a minimal image does not need (saves cache space)
    for sub in ("var/cache/apt/archives", "var/lib/apt/lists", "usr/share/doc", "usr/share/man",
                "usr/share/locale"):
        d = stage / sub
        if d.is_dir():
            for child in d.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child, ignore_errors=True)
                elif child.name != "lock":
                    child.unlink(missing_ok=True)


def _extract_kernel(deb: Path, version: str, stage: Path, vmlinux_out: Path) -> None:
    """vmlinuz → uncompressed vmlinux (ELF) at `vmlinux_out`; the needed modules into
    the root filesystem, with modules.dep made by the guest's own depmod (chroot)."""
    with tempfile.TemporaryDirectory(dir=stage.parent) as x:
        xd = Path(x)
        mods = [f"./lib/modules/{version}/{d}" for d in _MODULE_DIRS]
        members = [f"./boot/vmlinuz-{version}", f"./lib/modules/{version}/modules.order",
                   f"./lib/modules/{version}/modules.builtin", f"./lib/modules/{version}/modules.builtin.modinfo"]
        tar = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
        try:
            p = subprocess.run(["tar", "-x", "-C", str(xd), "--wildcards", "--no-wildcards-match-slash",
                                *members, *mods], stdin=tar.stdout, capture_output=True, text=True, check=False)
        finally:
            if tar.stdout is not None:
                tar.stdout.close()
            tar.wait()
        # tar complains about members a kernel lacks (e.g. fscache built in): the checks below decide
        vmlinuz = xd / "boot" / f"vmlinuz-{version}"
        if not vmlinuz.is_file():
            raise GuestError(f"{deb.name} has no boot/vmlinuz-{version}: {p.stderr.strip()[-300:]}")
        vmlinux_out.write_bytes(_vmlinux_from_bzimage(vmlinuz.read_bytes()))
        dest = stage / "usr" / "lib" / "modules"
        dest.mkdir(parents=True, exist_ok=True)
        shutil.move(str(xd / "lib" / "modules" / version), str(dest / version))
    _run(["chroot", str(stage), "depmod", version], "depmod in the guest's root")
    for name in ("can", "can_raw", "vcan", "9p", "9pnet_virtio"):
        if not _find_module(stage, version, name) and not _builtin(stage, version, name):
            raise GuestError(f"kernel {version} has no module {name} (a kernel without SocketCAN or 9p)")


def _vmlinux_from_bzimage(data: bytes) -> bytes:
    """The ELF kernel inside a bzImage (its XZ payload, decompressed)."""
    at = data.find(b"\xfd7zXZ\x00")
    while at >= 0:
        try:
            out = lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(data[at:])
        except lzma.LZMAError:
            out = b""
        if out[:4] == b"\x7fELF":
            return out
        at = data.find(b"\xfd7zXZ\x00", at + 1)
    raise GuestError("no XZ-compressed ELF kernel in the bzImage (kernel compressed otherwise?)")


def _modules_dep(stage: Path, version: str) -> dict[str, list[str]]:
    """modules.dep of the guest: module path -> its dependencies (paths), as depmod wrote them."""
    dep: dict[str, list[str]] = {}
    text = (stage / "usr/lib/modules" / version / "modules.dep").read_text()
    for line in text.splitlines():
        mod, _, deps = line.partition(":")
        dep[mod.strip()] = deps.split()
    return dep


def _mod_name(path: str) -> str:
    base = Path(path).name
    for suffix in (".ko.xz", ".ko.zst", ".ko.gz", ".ko"):
        base = base.removesuffix(suffix)
    return base.replace("-", "_")


def _find_module(stage: Path, version: str, name: str) -> str | None:
    for mod in _modules_dep(stage, version):
        if _mod_name(mod) == name.replace("-", "_"):
            return mod
    return None


def _builtin(stage: Path, version: str, name: str) -> bool:
    try:
        text = (stage / "usr/lib/modules" / version / "modules.builtin").read_text()
    except OSError:
        return False
    return any(_mod_name(line) == name.replace("-", "_") for line in text.split())


def _guest_python_version(stage: Path) -> str:
    found = sorted(stage.glob("usr/bin/python3.[0-9]*"))
    for p in found:
        m = re.fullmatch(r"python(3\.\d+)", p.name)
        if m:
            return m.group(1)
    raise GuestError("the guest's root has no python3.X")


def _pip_target(reqs: Sequence[str], target: Path, py_version: str, log: Log) -> None:
    """The project's dependencies for the guest's Python, by the host's pip (binary
    wheels only: the guest has no compiler and no network). pip byte-compiles them
    with the host's Python (the same minor version): compiling at import time under
    emulation would cost minutes."""
    _run(_pip_argv(reqs, target, py_version), "pip install --target for the guest")


#: The python3 of each Debian release (to start pip before debootstrap has finished).
_RELEASE_PYTHON = {"bookworm": "3.11", "trixie": "3.13"}


def _pip_argv(reqs: Sequence[str], target: Path, py_version: str) -> list[str]:
    target.mkdir(parents=True, exist_ok=True)
    return [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
            "--target", str(target), "--only-binary=:all:", "--python-version", py_version,
            "--implementation", "cp", "--platform", "manylinux2014_x86_64", "--platform", "manylinux_2_17_x86_64",
            "--platform", "manylinux_2_28_x86_64", *reqs]


def _modules_for_initrd(stage: Path, version: str) -> list[str]:
    """Module paths (relative to the modules dir) the initrd loads, dependencies first."""
    dep = _modules_dep(stage, version)
    order: list[str] = []

    def add(mod: str) -> None:
        for d in dep.get(mod, []):
            add(d)
        if mod not in order:
            order.append(mod)

    for name in _INITRD_MODULES:
        mod = _find_module(stage, version, name)
        if mod is not None:
            add(mod)
        elif name in ("9p", "9pnet_virtio") and not _builtin(stage, version, name):
            raise GuestError(f"kernel {version}: no module {name} for the initrd")
    return order


_INIT = r"""#!/busybox/busybox sh
# roughlog guest init (hil/guest.py): the root is this initrd (writable, in RAM); the
# Debian tree comes read-only over 9p and is bound over /usr and /etc.
export PATH=/busybox
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev 2>/dev/null
mkdir -p /dev/pts /dev/shm
mount -t devpts -o ptmxmode=0666,mode=0620 devpts /dev/pts
mount -t tmpfs -o mode=1777 shm /dev/shm
for m in $(cat /modules/order); do insmod /modules/$m || echo "init: insmod $m failed" >/dev/kmsg; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=512000,cache=loose rootfs /sysroot || poweroff -f
mount --bind /sysroot/usr /usr
mount --bind /sysroot/etc /etc
n=0
while [ $n -lt 50 ] && [ ! -e /dev/hvc2 ]; do n=$((n+1)); usleep 20000; done
. /run/cmd.sh
poweroff -f
"""


def _write_initrd_base(stage: Path, version: str, out: Path) -> None:
    """The initrd's base: /init, a static busybox with its applets, the 9p and virtio
    console modules with their load order, and the skeleton of the root."""
    entries: list[tuple[str, int, bytes]] = []  # (path, mode, data or symlink target)
    for d in ("busybox", "modules", "proc", "sys", "dev", "tmp", "run", "sysroot", "usr", "etc", "var",
              "var/tmp", "root", "mnt"):
        entries.append((d, 0o040755 if d != "tmp" else 0o041777, b""))
    for link, target in (("bin", "usr/bin"), ("sbin", "usr/sbin"), ("lib", "usr/lib"), ("lib64", "usr/lib64")):
        entries.append((link, 0o120777, target.encode()))
    busybox = Path("/bin/busybox").read_bytes()
    entries.append(("busybox/busybox", 0o100755, busybox))
    applets = subprocess.run(["/bin/busybox", "--list"], capture_output=True, text=True, check=False).stdout.split()
    for a in applets:
        if a != "busybox":
            entries.append((f"busybox/{a}", 0o120777, b"busybox"))
    order = []
    mod_root = stage / "usr/lib/modules" / version
    for rel in _modules_for_initrd(stage, version):
        name = Path(rel).name
        entries.append((f"modules/{name}", 0o100644, (mod_root / rel).read_bytes()))
        order.append(name)
    entries.append(("modules/order", 0o100644, ("\n".join(order) + "\n").encode()))
    entries.append(("init", 0o100755, _INIT.encode()))
    out.write_bytes(_cpio(entries, trailer=True))


def _cpio(entries: Sequence[tuple[str, int, bytes]], trailer: bool = True) -> bytes:
    """A cpio archive in the "newc" format the kernel unpacks into its initial root
    (concatenated archives are unpacked one after the other)."""
    out = bytearray()

    def pad4() -> None:
        out.extend(b"\0" * (-len(out) % 4))

    def entry(ino: int, name: str, mode: int, data: bytes, nlink: int = 1) -> None:
        nb = name.encode() + b"\0"
        hdr = "070701" + "".join(f"{v:08x}" for v in (ino, mode, 0, 0, nlink, 0, len(data), 0, 0, 0, 0,
                                                       len(nb), 0))
        out.extend(hdr.encode())
        out.extend(nb)
        pad4()
        out.extend(data)
        pad4()

    base = int.from_bytes(os.urandom(3), "big") << 8  # inode numbers distinct between appended archives
    for i, (name, mode, data) in enumerate(entries, 1):
        entry(base + i, name, mode, data, 2 if mode & 0o170000 == 0o040000 else 1)
    if trailer:
        entry(0, "TRAILER!!!", 0, b"")
    return bytes(out)


def _du_mb(path: Path) -> float:
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(dirpath, f)).st_size
            except OSError:
                pass
    return total / 2**20


# --------------------------------------------------------------------------- running


_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child before exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    # the guest holds the system under test (the daemon) and the emulated hardware: on a
    # shared machine it gets the CPU first, as the daemon does natively (hil.rigs.DAEMON_NICE);
    # a nice test run (nice -n 10) would otherwise starve the emulated CPUs many times over
    try:
        os.setpriority(os.PRIO_PROCESS, 0, GUEST_NICE)
    except OSError:
        pass


#: nice value of qemu where allowed (root); see `_die_with_parent`.
GUEST_NICE = -5


def _run_script(argv: Sequence[str] | str, cwd: Path, shares: Sequence[Path], env: dict[str, str]) -> str:
    """/run/cmd.sh: mount the shares at their host paths, SocketCAN up, then the command
    with stdout/stderr/exit status on the three virtio consoles."""
    # the consoles are ttys: raw, or every \n arrives as \r\n (kept open, so the mode stays)
    lines = ["# written per boot by hil/guest.py", "exec 3>/dev/hvc0 4>/dev/hvc1 5>/dev/hvc2",
             "for t in hvc0 hvc1 hvc2; do /busybox/stty -F /dev/$t raw -echo; done"]
    for i, d in enumerate(shares):
        q = shlex.quote(str(d))
        lines.append(f"mkdir -p {q} && mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 share{i} {q} "
                     f"|| echo 'guest: cannot mount {q}' >&4")
    lines += [
        "/usr/sbin/modprobe -a can can-raw vcan >&4 2>&4",
        "/usr/bin/ip link set lo up",
        # sockets' default receive buffer 8 MB (python-can has no SO_RCVBUF option): a
        # daemon stalled by the emulation finds its frames queued, not dropped
        "echo 8388608 >/proc/sys/net/core/rmem_default; echo 8388608 >/proc/sys/net/core/rmem_max",
        "/usr/bin/ip link add dev vcan0 type vcan && /usr/bin/ip link set vcan0 mtu 72 && "
        "/usr/bin/ip link set vcan0 up || echo 'guest: cannot create vcan0' >&4",
    ]
    exports = {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/busybox", "HOME": "/root", "TMPDIR": "/tmp",
               "LANG": "C.UTF-8", "PYTHONUNBUFFERED": "1",
               "PYTHONPATH": f"{PROJECT_DIR}:{GUEST_SITE}", "ROUGHLOG_IN_GUEST": "1", **env}
    cmd = argv if isinstance(argv, str) else shlex.join(list(argv))
    envs = " ".join(f"{k}={shlex.quote(v)}" for k, v in exports.items())
    lines += [f"cd {shlex.quote(str(cwd))} || echo 'guest: no directory {cwd}' >&4",
              f"/busybox/env -i {envs} /bin/sh -c {shlex.quote(cmd)} </dev/null >&3 2>&4 3>&- 4>&- 5>&-",
              "echo $? >&5", "sync"]
    return "\n".join(lines) + "\n"


def run_in_guest(argv: Sequence[str] | str, *, cwd: Path | str | None = None, shares: Sequence[Path | str] = (),
                 env: dict[str, str] | None = None, timeout_s: float = 600.0, vcpus: int = 2,
                 memory_mb: int = 1536, image: GuestImage | None = None, verbose: bool = False,
                 log: Log = lambda s: None) -> GuestResult:
    """Boot the guest, run `argv` (a list, or one shell command line) in it, power off.

    `cwd` (default the project tree) and every directory in `shares` are shared
    read-write at their host paths; the project tree always is. ``vcan0`` is up
    (CAN FD) before the command starts. Returns its exit status and output (UTF-8,
    undecodable bytes replaced). Raises GuestTimeout after `timeout_s` (qemu killed),
    GuestError when the guest cannot be built or did not report an exit status.
    Quiet unless `verbose` (then the guest kernel's console is kept in `console`
    and progress goes to `log`).
    """
    t0 = time.monotonic()
    img = image or build_image(log=log)
    qemu = shutil.which("qemu-system-x86_64")
    if qemu is None:
        raise GuestError("the program 'qemu-system-x86_64' is not installed (Debian package qemu-system-x86)")
    cwd_p = Path(cwd).resolve() if cwd is not None else PROJECT_DIR
    dirs = [PROJECT_DIR]
    for d in [*(Path(s).resolve() for s in shares), cwd_p]:
        if not d.is_dir():
            raise GuestError(f"cannot share {d}: not a directory")
        if not any(d == x or x in d.parents for x in dirs):
            dirs.append(d)
    accel = "tcg"  # see accel_note(): the KVM here boots only PVM kernels
    tmp = Path(tempfile.mkdtemp(prefix="roughlog-guest-"))
    proc: subprocess.Popen | None = None
    old_term = _raise_on_sigterm()
    fds: dict[str, int] = {}
    bufs: dict[str, bytearray] = {p: bytearray() for p in (*_PORTS, "console")}
    try:
        per_run = _cpio([("run", 0o040755, b""),
                         ("run/cmd.sh", 0o100644, _run_script(argv, cwd_p, dirs, dict(env or {})).encode())])
        initrd = tmp / "initrd.cpio"
        with open(initrd, "wb") as f:
            f.write(img.initrd.read_bytes())
            f.write(per_run)
        args = [qemu, "-M", "q35", "-accel", "tcg,thread=multi", "-cpu", "max", "-smp", str(int(vcpus)),
                "-m", str(int(memory_mb)), "-nodefaults", "-no-user-config", "-display", "none",
                "-monitor", "none", "-no-reboot", "-nic", "none",
                "-kernel", str(img.vmlinux), "-initrd", str(initrd),
                "-append", "console=ttyS0 panic=-1 no_timer_check tsc=reliable mitigations=off "
                           + ("loglevel=6" if verbose else "quiet loglevel=1"),
                "-fsdev", f"local,id=fsroot,path={img.rootfs},security_model=none,readonly=on",
                "-device", "virtio-9p-pci,fsdev=fsroot,mount_tag=rootfs"]
        for i, d in enumerate(dirs):
            args += ["-fsdev", f"local,id=fs{i},path={d},security_model=none",
                     "-device", f"virtio-9p-pci,fsdev=fs{i},mount_tag=share{i}"]
        args += ["-device", "virtio-serial-pci"]
        for port in (*_PORTS, "console"):
            base = tmp / port
            for suffix in (".in", ".out"):
                os.mkfifo(str(base) + suffix, 0o600)
            # O_RDWR: never EOF while we hold it, so qemu's start-up order does not matter
            fds[port] = os.open(str(base) + ".out", os.O_RDWR | os.O_NONBLOCK)
            if port != "console":
                args += ["-chardev", f"pipe,id={port},path={base}", "-device", f"virtconsole,chardev={port}"]
        args += ["-chardev", f"pipe,id=console,path={tmp / 'console'}", "-serial", "chardev:console"]
        log(f"guest: booting ({accel}, {vcpus} vCPU, {memory_mb} MB, no network device)")
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                preexec_fn=_die_with_parent)
        fds["qemu"] = proc.stdout.fileno() if proc.stdout is not None else -1
        bufs["qemu"] = bytearray()
        t_end = t0 + timeout_s
        timed_out = _pump(proc, fds, bufs, t_end)
        qrc = proc.returncode
        res = _result(bufs, time.monotonic() - t0, qrc, accel, vcpus, memory_mb, verbose)
        if timed_out:
            raise GuestTimeout(f"the command did not finish in the guest within {timeout_s:g} s", res)
        if not bufs["status"].strip():
            why = bufs["qemu"].decode(errors="replace").strip()[-500:]
            raise GuestError(f"the guest reported no exit status (qemu exit {qrc}): "
                             f"{why or 'see the console with verbose=True'}"
                             + (f"\n{res.console[-2000:]}" if verbose else ""))
        return res
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if proc is not None and proc.stdout is not None:
            proc.stdout.close()
        for k, fd in fds.items():
            if k != "qemu":
                os.close(fd)
        shutil.rmtree(tmp, ignore_errors=True)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _raise_on_sigterm():
    """In the main thread: SIGTERM raises SystemExit while the guest runs (so qemu is
    killed and the temporary directory removed); the previous handler, to restore."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    prev = signal.getsignal(signal.SIGTERM)
    if prev not in (signal.SIG_DFL, None):
        return None  # the program handles SIGTERM itself

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)
    return prev


def _pump(proc: subprocess.Popen, fds: dict[str, int], bufs: dict[str, bytearray], t_end: float) -> bool:
    """Collect the consoles until qemu exits; True when `t_end` passed first (qemu killed)."""
    by_fd = {fd: k for k, fd in fds.items() if fd >= 0}
    qemu_open = True
    while True:
        wait = max(0.0, t_end - time.monotonic())
        ready, _, _ = select.select(list(by_fd), [], [], min(wait, 0.25))
        for fd in ready:
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                continue
            if not data:  # qemu's stdout closed: it exited
                if by_fd.get(fd) == "qemu":
                    del by_fd[fd]
                    qemu_open = False
                continue
            bufs[by_fd[fd]].extend(data)
        if proc.poll() is not None and (not qemu_open or not ready):
            break
        if time.monotonic() >= t_end:
            proc.kill()
            proc.wait(10)
            return True
    for k, fd in fds.items():  # what is left in the pipes
        if k == "qemu":
            continue
        while True:
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                break
            if not data:
                break
            bufs[k].extend(data)
    return False


def _result(bufs: dict[str, bytearray], wall_s: float, qrc: int | None, accel: str, vcpus: int, memory_mb: int,
            verbose: bool) -> GuestResult:
    status = bufs["status"].decode(errors="replace").strip().splitlines()
    try:
        rc = int(status[-1]) if status else -1
    except ValueError:
        rc = -1
    return GuestResult(returncode=rc, stdout=bufs["stdout"].decode(errors="replace"),
                       stderr=bufs["stderr"].decode(errors="replace"), wall_s=wall_s, qemu_returncode=qrc,
                       accel=accel, vcpus=vcpus, memory_mb=memory_mb,
                       console=bufs["console"].decode(errors="replace") if verbose else "")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.guest [--build] [-v] -- CMD...``: build the cache / run a command in the guest."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m hil.guest", description=main.__doc__)
    ap.add_argument("--build", action="store_true", help="build (or check) the cached image and exit")
    ap.add_argument("--rebuild", action="store_true", help="build the image anew")
    ap.add_argument("-v", "--verbose", action="store_true", help="progress and the guest's console on stderr")
    ap.add_argument("--timeout-s", type=float, default=600.0)
    ap.add_argument("--vcpus", type=int, default=2)
    ap.add_argument("cmd", nargs=argparse.REMAINDER, help="the command (after --)")
    a = ap.parse_args(argv)
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if a.verbose else (lambda s: None)
    try:
        img = build_image(log=log, force=a.rebuild)
        if a.build or a.rebuild:
            print(f"guest image: {img.root} (kernel {img.kernel_version}, {_du_mb(img.root):.0f} MB)")
            return 0
        cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
        if not cmd:
            ap.error("no command given")
        res = run_in_guest(cmd, image=img, verbose=a.verbose, log=log, timeout_s=a.timeout_s, vcpus=a.vcpus)
    except GuestTimeout as exc:
        sys.stdout.write(exc.result.stdout)
        sys.stderr.write(exc.result.stderr)
        print(f"hil.guest: {exc}", file=sys.stderr)
        return 124
    except GuestError as exc:
        print(f"hil.guest: {exc}", file=sys.stderr)
        return 125
    if a.verbose and res.console:
        sys.stderr.write(res.console)
    sys.stdout.write(res.stdout)
    sys.stderr.write(res.stderr)
    log(f"guest: exit {res.returncode} after {res.wall_s:.1f} s")
    return res.returncode


__all__ = [
    "GUEST_SITE",
    "PROJECT_DIR",
    "GuestError",
    "GuestImage",
    "GuestResult",
    "GuestTimeout",
    "accel_note",
    "build_image",
    "cache_dir",
    "cached_image",
    "guest_status",
    "python_requirements",
    "run_in_guest",
]

if __name__ == "__main__":
    sys.exit(main())
