"""Shared test helpers.

`require_tool` / `require_module`: under CI=true a missing real component is a
failure (so a green CI proves the README installs everything); elsewhere the test
is skipped saying what is missing.
"""

from __future__ import annotations

import importlib.util
import os
import shutil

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


@pytest.fixture(scope="session")
def guest_image():
    """The qemu guest with real SocketCAN (hil/guest.py), built once per session (the
    first build of a clean checkout, as in CI, takes about a minute); missing tools
    skip, or fail under CI=true."""
    from hil.guest import GuestError, build_image, guest_status

    ok, why = guest_status()
    if not ok:
        missing(f"the vcan guest cannot be built here: {why}")
    try:
        return build_image()
    except GuestError as exc:
        missing(f"the vcan guest could not be built: {exc}")
