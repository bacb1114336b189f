"""Command-line tools from Debian's packages that a few tests need (Chromium and its driver for the
report page, valgrind and binutils' strip for the FMUs' exit guard).

:func:`require` returns each tool's path; a missing one is installed with ``apt-get`` when this
process may (root, apt-get present), so that the README's test command (which is all ``.ci/run``
runs) works on a fresh Debian machine with only Python and pip; otherwise the test fails naming
the packages to install.  Nothing is skipped: the checks these tools serve are required.
"""
from __future__ import annotations

import os
import shutil
import subprocess

import pytest

#: tool -> the Debian package that ships it
PACKAGES = {"chromium": "chromium", "chromedriver": "chromium-driver", "valgrind": "valgrind", "strip": "binutils"}


def _install(packages: list[str]) -> str:
    """Run apt-get for ``packages``; return why it could not ("" when it ran)."""
    apt = shutil.which("apt-get")
    if apt is None or os.geteuid() != 0:
        return "no apt-get here" if apt is None else "not root, so apt-get cannot install"
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for args in (["update", "-qq"], ["install", "-y", "-qq", *packages]):
        done = subprocess.run([apt, *args], env=env, capture_output=True, text=True, timeout=900)
        if done.returncode != 0:
            return f"apt-get {args[0]} failed: {done.stderr.strip()[-300:]}"
    return ""


def require(*tools: str) -> list[str]:
    """The paths of ``tools`` (keys of :data:`PACKAGES`), installing the missing ones if possible."""
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        packages = sorted({PACKAGES[t] for t in missing})
        why = _install(packages)
        missing = [t for t in tools if shutil.which(t) is None]
        if missing:
            pytest.fail(f"this test needs {', '.join(missing)} (Debian: apt-get install -y {' '.join(packages)})"
                        + (f"; {why}" if why else ""))
    return [shutil.which(t) for t in tools]
