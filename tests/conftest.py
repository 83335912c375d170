"""Shared test helpers.

`require_tool` / `require_module`: under CI=true a missing real component is a
failure (so a green CI proves the README installs everything); elsewhere the test
is skipped saying what is missing.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys

import pytest


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() == "true"


def missing(reason: str) -> None:
    if in_ci():
        pytest.fail(f"CI=true but {reason}")
    pytest.skip(reason)


def require_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        missing(f"the program {name!r} is not installed")
    return path


def require_module(name: str) -> None:
    if importlib.util.find_spec(name) is None:
        missing(f"the Python module {name!r} is not installed")


def require_root() -> None:
    if os.geteuid() != 0:
        missing("this test needs root (network namespaces / iptables)")


def _needs_guest(item: pytest.Item) -> bool:
    return item.get_closest_marker("guest") is not None or "guest_image" in getattr(item, "fixturenames", ())


#: The guest image's build, started in the background at collection time (below).
_guest_build: subprocess.Popen | None = None


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests that boot the qemu guest run last, and a clean checkout (as in CI)
    starts building the guest image in a background process as soon as the tests are
    collected: the build (3-6 minutes, most of it debootstrap and pip waiting on the
    package mirror) overlaps the rest of the suite instead of adding to it. A process,
    not a thread: the tests that measure this process's memory must see only their own."""
    global _guest_build
    guest = [it for it in items if _needs_guest(it)]
    if not guest:
        return
    items[:] = [it for it in items if not _needs_guest(it)] + guest
    from hil.guest import cached_image, guest_status

    if guest_status()[0] and cached_image() is None:
        # its errors are not lost: the fixture's own build_image() (under the image's
        # lock, after this one) reuses what it built or fails naming the step
        _guest_build = subprocess.Popen([sys.executable, "-c", "from hil.guest import build_image; build_image()"],
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, start_new_session=True)


def pytest_unconfigure(config: pytest.Config) -> None:
    # a session that ended before the guest's tests (-x, a failure) does not leave the build running
    if _guest_build is not None and _guest_build.poll() is None:
        os.killpg(_guest_build.pid, signal.SIGTERM)
        _guest_build.wait()


@pytest.fixture(scope="session")
def guest_image():
    """The qemu guest with real SocketCAN (hil/guest.py), built once per session (from
    a clean checkout, as in CI, in the background while the other tests run); missing
    tools skip, or fail under CI=true."""
    from hil.guest import GuestError, build_image, guest_status

    ok, why = guest_status()
    if not ok:
        missing(f"the vcan guest cannot be built here: {why}")
    try:
        if _guest_build is not None:
            _guest_build.wait()
        return build_image()
    except GuestError as exc:
        missing(f"the vcan guest could not be built: {exc}")
