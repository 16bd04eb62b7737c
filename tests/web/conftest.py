"""Fixtures of the browser tests: a real ``limpact serve`` with its simulated controller, the
console's build, and Playwright driving Debian's chromium.

Chromium is started headless with ``--no-sandbox --disable-gpu --disable-background-networking``
(this machine has no network beyond the package registries). Without ``/usr/bin/chromium`` or
without a build of the console, every browser test fails with one line saying what to install.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.server.live import ROOT, LiveServer

CHROMIUM = Path(os.environ.get("LIMPACT_CHROMIUM", "/usr/bin/chromium"))
WEB_DIST = ROOT / "web" / "dist"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
ROLES = ("viewer", "operator", "clinician", "admin")


def _need_browser_and_build() -> None:
    if not CHROMIUM.exists():
        pytest.fail(
            f"no chromium at {CHROMIUM}: install Debian's with `apt-get install -y chromium` "
            "(.ci/run does it)",
            pytrace=False,
        )
    if not (WEB_DIST / "index.html").is_file():
        pytest.fail(
            f"no console build in {WEB_DIST}: run `npm ci && npm run build` in web/",
            pytrace=False,
        )


@pytest.fixture(scope="session")
def browser_type_launch_args(browser_type_launch_args: dict[str, Any]) -> dict[str, Any]:
    """pytest-playwright's launch options, pointed at Debian's chromium."""
    _need_browser_and_build()
    return {
        **browser_type_launch_args,
        "executable_path": str(CHROMIUM),
        "headless": True,
        "args": CHROMIUM_ARGS,
    }


@dataclass
class Console:
    """A running server and the passwords of one account per role (user name = role)."""

    server: LiveServer
    passwords: dict[str, str]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.port}"


@pytest.fixture(scope="session")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """``limpact serve`` with its simulated controller, real-time as in production (SCHED_FIFO
    and pinned: a browser and a server beside it on two cores would otherwise make it trip on
    missed deadlines), and one account per role."""
    _need_browser_and_build()
    work = tmp_path_factory.mktemp("console")
    server = LiveServer(work)
    passwords = {role: server.add_user(role, role) for role in ROLES}
    server.start()
    try:
        yield Console(server, passwords)
    finally:
        server.stop()
        shutil.rmtree(work / "data" / "recordings", ignore_errors=True)
