"""The front end's own checks, run by the test command: the API types are those of the server's
OpenAPI document, svelte-check finds nothing, and the vitest unit tests pass.

They need ``npm ci`` in ``web/`` (the README's commands do it); without ``node_modules`` they
fail with one line saying so.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from server.openapi_doc import document
from tests.server.live import ROOT

WEB = ROOT / "web"
BIN = WEB / "node_modules" / ".bin"


def _tool(name: str) -> Path:
    path = BIN / name
    if not path.exists():
        pytest.fail(
            f"{path} is missing: run `npm ci` in web/ (the README's commands do)", pytrace=False
        )
    return path


def _run(cmd: list[str], timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NO_COLOR": "1", "FORCE_COLOR": "0", "CI": "1"}
    return subprocess.run(cmd, cwd=WEB, env=env, capture_output=True, text=True, timeout=timeout_s)


def test_api_types_are_generated_from_the_servers_openapi(tmp_path: Path) -> None:
    spec = tmp_path / "openapi.json"
    spec.write_text(json.dumps(document(), indent=1) + "\n")
    out = tmp_path / "schema.d.ts"
    run = _run([str(_tool("openapi-typescript")), str(spec), "-o", str(out)])
    assert run.returncode == 0, run.stderr
    committed = (WEB / "src" / "api" / "schema.d.ts").read_text()
    assert out.read_text() == committed, (
        "web/src/api/schema.d.ts is out of date with the server's OpenAPI document: "
        "run `npm run gen:api` in web/ and commit it"
    )


def test_svelte_check_finds_nothing() -> None:
    run = _run([str(_tool("svelte-check")), "--tsconfig", "./tsconfig.json", "--output", "machine"])
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert " 0 ERRORS 0 WARNINGS" in run.stdout.replace("\n", " "), run.stdout[-2000:]


def test_vitest_unit_tests_pass() -> None:
    run = _run([str(_tool("vitest")), "run", "--reporter=verbose"])
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    passed = [line for line in run.stdout.splitlines() if "✓" in line]
    assert len(passed) >= 4, run.stdout[-2000:]  # the stream decoder's and the buffers' tests
