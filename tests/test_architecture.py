"""The layering is a rule a tool checks: import-linter's contracts in pyproject.toml.

``lint-imports`` passes on the repository and fails on a copy with one forbidden import added
(so the contracts are not vacuous), and no module of ``controller`` or ``server`` is part of an
import circle (grimp's graph, the one import-linter builds; imports only made for the type
checker are left out, as in the contracts).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(cwd))
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_repository_keeps_every_contract() -> None:
    out = _lint(REPO)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "BROKEN" not in out.stdout
    assert "Contracts: 6 kept, 0 broken." in out.stdout


@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        (
            "controller/control/tick.py",
            "from controller.sim import simulator as _breaks_the_rule",
            "The tick never imports the runtime, the simulator, the hardware or the link",
        ),
        (
            "controller/rt/runtime.py",
            "from controller.design import bench as _breaks_the_rule",
            "The real-time process never imports the simulator",
        ),
        (
            "controller/device.py",
            "import server.core.roles as _breaks_the_rule",
            "The controller imports nothing of the server",
        ),
        (
            "server/crud/users.py",
            "from server.api import deps as _breaks_the_rule",
            "Server layers",
        ),
    ],
)
def test_a_forbidden_import_breaks_the_build(
    tmp_path: Path, module: str, line: str, contract: str
) -> None:
    for name in ("controller", "server"):
        shutil.copytree(REPO / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # noqa\n")
    out = _lint(tmp_path)
    assert out.returncode != 0
    broken = [ln for ln in out.stdout.splitlines() if "BROKEN" in ln]
    assert broken, out.stdout
    assert contract.split(",")[0] in out.stdout.replace("\n", " ")
    assert module.replace("/", ".").removesuffix(".py") in out.stdout


def _cycles(graph: grimp.ImportGraph, package: str) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    nodes = sorted(m for m in graph.modules if m == package or m.startswith(package + "."))
    edges = {
        m: sorted(i for i in graph.find_modules_directly_imported_by(m) if i in nodes)
        for m in nodes
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in nodes:
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            node, i = work.pop()
            if i == 0:
                index[node] = low[node] = counter
                counter += 1
                stack.append(node)
                on_stack.add(node)
            nxt = edges[node]
            if i < len(nxt):
                work.append((node, i + 1))
                child = nxt[i]
                if child not in index:
                    work.append((child, 0))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
    return out


def test_no_module_is_part_of_an_import_circle() -> None:
    graph = grimp.build_graph("controller", "server", exclude_type_checking_imports=True)
    circles = _cycles(graph, "controller") + _cycles(graph, "server")
    assert circles == []


def test_the_cycle_finder_finds_a_circle() -> None:
    graph = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c"):
        graph.add_module(m)
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p.a")
    graph.add_import(importer="p.c", imported="p.a")
    assert _cycles(graph, "p") == [["p.a", "p.b"]]
