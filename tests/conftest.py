"""Shared test helpers.

`require_tool` / `require_module`: under CI=true a missing real component is a
failure (so a green CI proves the README installs everything); elsewhere the test
is skipped saying what is missing.
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import os
import shutil
import threading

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
_guest_build: concurrent.futures.Future | None = None


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests that boot the qemu guest run last, and a clean checkout (as in CI)
    starts building the guest image in a background thread as soon as the tests are
    collected: the build (3-6 minutes, most of it debootstrap and pip waiting on the
    package mirror) overlaps the rest of the suite instead of adding to it."""
    global _guest_build
    guest = [it for it in items if _needs_guest(it)]
    if not guest:
        return
    items[:] = [it for it in items if not _needs_guest(it)] + guest
    from hil.guest import build_image, cached_image, guest_status

    if guest_status()[0] and cached_image() is None:
        _guest_build = concurrent.futures.Future()
        fut = _guest_build

        def build() -> None:
            try:
                fut.set_result(build_image())
            except BaseException as exc:  # noqa: BLE001 - handed to the fixture that waits for it
                fut.set_exception(exc)

        # a daemon thread: a session that ends early (-x) does not wait for the build
        threading.Thread(target=build, name="guest-build", daemon=True).start()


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
            return _guest_build.result()
        return build_image()
    except GuestError as exc:
        missing(f"the vcan guest could not be built: {exc}")
