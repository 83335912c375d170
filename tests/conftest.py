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
