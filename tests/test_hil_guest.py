"""The qemu guest with real SocketCAN (hil/guest.py): a command's output and exit status
come back, the guest has vcan0 (CAN FD) and no network device, the project tree and a
shared directory are at their host paths, and nothing is left behind."""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import pytest

from hil.guest import (
    PROJECT_DIR,
    GuestTimeout,
    _cpio,
    _vmlinux_from_bzimage,
    run_in_guest,
)

GUEST_SCRIPT = r"""
echo out-line; echo err-line >&2
ls /sys/class/net | tr '\n' ' ' > "$SHARE/net.txt"
cat /sys/class/net/vcan0/mtu > "$SHARE/mtu.txt"
python3 -c 'import socket; s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW); print("af_can ok")' \
  > "$SHARE/afcan.txt"
test -f "$PROJECT/pyproject.toml" && echo yes > "$SHARE/project.txt"
exit 7
"""


def _qemu_pids() -> set[int]:
    out = subprocess.run(["pgrep", "-x", "qemu-system-x86"], check=False, capture_output=True, text=True).stdout
    return {int(x) for x in out.split()}


@pytest.mark.timeout(1500)
def test_a_command_in_the_guest_returns_its_output_and_status_and_leaves_nothing(guest_image, tmp_path):
    before_tmp = set(Path(tempfile.gettempdir()).glob("roughlog-guest-*"))
    before_qemu = _qemu_pids()
    res = run_in_guest(GUEST_SCRIPT, shares=[tmp_path], image=guest_image, timeout_s=1200,
                       env={"SHARE": str(tmp_path), "PROJECT": str(PROJECT_DIR)})
    assert res.returncode == 7, res
    assert res.stdout == "out-line\n" and res.stderr == "err-line\n", res
    # no network device: the guest's interfaces are its loopback and the vcan0 it made
    assert sorted((tmp_path / "net.txt").read_text().split()) == ["lo", "vcan0"]
    assert (tmp_path / "mtu.txt").read_text().strip() == "72"  # CAN FD
    assert (tmp_path / "afcan.txt").read_text().strip() == "af_can ok"
    assert (tmp_path / "project.txt").read_text().strip() == "yes"
    assert set(Path(tempfile.gettempdir()).glob("roughlog-guest-*")) == before_tmp
    assert _qemu_pids() == before_qemu


def test_a_command_that_outlives_its_timeout_is_killed_with_its_guest(guest_image):
    before_qemu = _qemu_pids()
    with pytest.raises(GuestTimeout) as err:
        run_in_guest("echo started; sleep 600", image=guest_image, timeout_s=10)
    assert _qemu_pids() == before_qemu
    assert "within 10 s" in str(err.value)


def test_cpio_newc_archive_is_what_cpio_reads(tmp_path):
    """Our initrd writer against the cpio tool (when installed): names, modes, contents."""
    from tests.conftest import require_tool

    require_tool("cpio")
    data = _cpio([("d", 0o040755, b""), ("d/f.txt", 0o100644, b"hello\n"), ("l", 0o120777, b"d/f.txt")])
    (tmp_path / "a.cpio").write_bytes(data)
    out = tmp_path / "x"
    out.mkdir()
    subprocess.run(["cpio", "-idm", "--quiet", "-F", str(tmp_path / "a.cpio")], cwd=out, check=True)
    assert (out / "d" / "f.txt").read_bytes() == b"hello\n"
    assert os.readlink(out / "l") == "d/f.txt"
    assert (out / "d").is_dir()


def test_vmlinux_extraction_finds_the_elf_in_an_xz_payload():
    import lzma

    from hil.guest import GuestError

    elf = b"\x7fELF" + bytes(range(256)) * 40
    blob = b"MZ-setup" + b"\xfd7zXZ\x00junk" + lzma.compress(elf, format=lzma.FORMAT_XZ) + b"trailer"
    assert _vmlinux_from_bzimage(blob) == elf
    with pytest.raises(GuestError, match="no XZ"):
        _vmlinux_from_bzimage(b"MZ" + lzma.compress(b"not an elf", format=lzma.FORMAT_XZ))
