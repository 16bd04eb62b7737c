"""Tests of the ``limpact`` command line: the dispatcher (controller.cli), the commands the
packages register with it (entry points ``limpact.commands``), bad input and JSON output.

Bad input must give exactly one line on stderr that names the value and the allowed range,
exit code 2, and never a traceback. Most cases run ``main`` in-process; real subprocesses (the
installed ``limpact`` script among them) prove the same from the outside, and that a command
imports only its own layer.
"""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
import uuid
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import pytest

from controller.cli import ENTRY_POINT_GROUP, Command, main
from controller.cli import commands as controller_commands

REPO_ROOT = Path(__file__).resolve().parents[1]
#: The installed console script, beside this interpreter (``pip install -e .``).
LIMPACT = Path(sys.executable).with_name("limpact")
#: What ``limpact controller`` and ``limpact --help`` must not import (top-level packages).
WEB_AND_DATABASE = ("fastapi", "starlette", "uvicorn", "sqlalchemy", "alembic", "pydantic")
#: Every command, by the package that contributes it.
CONTROLLER_COMMANDS = ("controller", "doctor", "sim", "view")
SERVER_COMMANDS = ("audit", "export", "import", "serve", "user")

# (argv, strings the one error line must contain: the value given and the allowed range)
BAD_INPUT = [
    (["sim", "torque-bandwidth", "--amplitude", "40"], ["40", "36"]),
    (["sim", "torque-bandwidth", "--amplitude", "5", "--amplitude", "36.5"], ["36.5", "36"]),
    (["sim", "torque-bandwidth", "--amplitude", "-5"], ["-5", "0 <", "36"]),
    (["sim", "torque-bandwidth", "--amplitude", "0"], ["amplitude 0", "0 <", "36"]),
    (["sim", "torque-bandwidth", "--amplitude", "abc"], ["abc", "float"]),
    (["sim", "torque-bandwidth", "--bits", "20"], ["20", "6", "16"]),
    (["sim", "torque-bandwidth", "--bits", "3"], ["3", "6", "16"]),
    (["sim", "torque-bandwidth", "--repetitions", "1"], ["1", "2", "20"]),
    (["sim", "cycloid", "--joint", "7"], ["7", "1-4", "q1-q4"]),
    (["sim", "cycloid", "--joint", "q9"], ["q9", "1-4", "q1-q4"]),
    (["sim", "cycloid", "--joint", "abc"], ["abc", "1-4", "q1-q4"]),
    (["sim", "cycloid", "--joint", "0"], ["0", "1-4"]),
    (["sim", "cycloid", "--amplitude", "0"], ["amplitude 0", "0 <"]),
    (["sim", "cycloid", "--amplitude", "5"], ["5", "0 <"]),
    (["sim", "cycloid", "--max-velocity", "25"], ["25", "10"]),
    (["sim", "cycloid", "--max-velocity", "0"], ["0", "0 <", "10"]),
    (["sim", "cycloid", "--max-velocity", "-3"], ["-3", "0 <", "10"]),
    (["sim", "tracking", "--profile", "medium"], ["medium", "slow", "fast"]),
    (["sim", "tracking", "--load", "elephant"], ["elephant", "none", "dummy"]),
    (["sim", "tracking", "--model-error-seeds", "65"], ["model-error-seeds 65", "64"]),
    (["sim", "cycloid", "--load", "elephant"], ["elephant", "none", "dummy"]),
    (["sim", "nonsense"], ["nonsense", "tracking", "torque-bandwidth", "gravity", "cycloid"]),
]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run the command line in-process; return (exit code, stdout, stderr)."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse leaves through SystemExit
        code = exc.code if isinstance(exc.code, int) else 1
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_refused(code: int, out: str, err: str, must_name: list[str]) -> None:
    """A refusal of bad input: exit code 2, nothing on stdout, one stderr line (no traceback)
    that starts with ``limpact: error:`` and names every text of ``must_name``."""
    assert code == 2, (code, err)
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("limpact: error: "), err
    for text in must_name:
        assert text in lines[0], f"{text!r} missing from {lines[0]!r}"
    assert out == ""


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


@pytest.mark.parametrize(("argv", "must_name"), BAD_INPUT, ids=lambda v: " ".join(v))
def test_bad_input_gives_one_line_and_exit_code_2(
    argv: list[str], must_name: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert_refused(*_run(argv, capsys), must_name)


@pytest.mark.parametrize(
    ("argv", "keys"),
    [
        (
            ["sim", "cycloid", "--joint", "q4", "--json"],
            {"joint", "max_tracking_error_pct", "peak_measured_velocity_rad_s"},
        ),
        (
            ["sim", "gravity", "--model-error-seeds", "2", "--json"],
            {"without", "with", "with_model_error"},
        ),
    ],
)
def test_json_output_is_valid_json(
    argv: list[str], keys: set[str], capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(argv, capsys)
    assert code == 0, err
    data = json.loads(out, parse_constant=_refuse_constant)
    assert isinstance(data, dict)
    assert keys <= set(data)
    if "joint" in data:
        assert data["joint"] == 4
        assert math.isfinite(data["max_tracking_error_pct"])
    else:
        assert math.isfinite(data["with"]["mean_n"])
        assert math.isfinite(data["without"]["mean_n"])
        me = data["with_model_error"]
        assert me["seeds"] == 2 and len(me["per_seed_pose_n"]) == 2 and me["predicted"] is True


def test_text_output_is_not_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", "cycloid", "--joint", "q4", "--amplitude", "0.5", "--max-velocity", "2"]
    code, out, err = _run(argv, capsys)
    assert code == 0, err
    assert "Cycloid on joint 4" in out
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


def test_real_subprocess_refuses_bad_input_without_a_traceback() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "sim", "torque-bandwidth", "--amplitude", "40"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert "40" in lines[0] and "36" in lines[0]
    assert proc.stdout == ""


# ---------------------------------------------------------------- the dispatcher


def _server_commands() -> dict[str, Command]:
    from server import cli as server_cli

    return {c.name: c for c in server_cli.COMMANDS}


_MODULES_AFTER = """
import runpy, sys
script, argv = sys.argv[1], sys.argv[2:]
try:
    if script:  # the installed console script's own code
        sys.argv = [script, *argv]
        runpy.run_path(script, run_name="__main__")
    else:
        from controller.cli import main
        sys.exit(main(argv))
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
print(" ".join(sorted(sys.modules)), file=sys.stderr)
"""


def _modules_after(argv: list[str], script: Path | None = None) -> tuple[str, set[str]]:
    """Run ``limpact ARGV`` in a new interpreter (the installed ``script``, else the
    dispatcher's ``main``); return its stdout and the modules imported by its end."""
    proc = subprocess.run(
        [sys.executable, "-c", _MODULES_AFTER, str(script or ""), *argv],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout, set(proc.stderr.split())


def _forbidden(modules: set[str], *packages: str) -> set[str]:
    return {m for m in modules if m in packages or m.split(".")[0] in packages}


def test_the_installed_commands_are_the_packages_commands() -> None:
    """Every command is an entry point whose object is the package's :class:`Command`."""
    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert set(eps) == {*CONTROLLER_COMMANDS, *SERVER_COMMANDS}
    ours = (
        controller_commands.SIM,
        controller_commands.CONTROLLER,
        controller_commands.DOCTOR,
        controller_commands.VIEW,
    )
    expected = {**{c.name: c for c in ours}, **_server_commands()}
    for name, ep in eps.items():
        command = ep.load()
        assert command is expected[name]
        assert command.provider == ("controller" if name in CONTROLLER_COMMANDS else "server")
        assert command.help and "\n" not in command.help


def test_help_of_the_installed_script_lists_every_command_and_imports_no_web_stack() -> None:
    """``limpact --help`` used to list sim, controller and doctor only."""
    assert LIMPACT.is_file(), f"{LIMPACT} is not installed (pip install -e .)"
    proc = subprocess.run(
        [str(LIMPACT), "--help"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    helps = {
        **{n: getattr(controller_commands, n.upper()).help for n in CONTROLLER_COMMANDS},
        **{n: c.help for n, c in _server_commands().items()},
    }
    for name, text in helps.items():
        assert any(line.split() == [name, *text.split()] for line in lines), (name, proc.stdout)
    assert "controller commands:" in lines and "server commands:" in lines
    out, modules = _modules_after(["--help"], script=LIMPACT)  # the same, in the script's code
    assert out == proc.stdout
    assert {"controller.cli", "controller.cli.commands", "server.cli"} <= modules
    assert not _forbidden(modules, *WEB_AND_DATABASE, "pinocchio", "numpy", "scipy")


@pytest.mark.parametrize(
    ("argv", "options", "not_imported"),
    [
        (
            ["serve", "--help"],
            ["--port", "--data-dir", "--no-controller"],
            ("controller.cli.commands",),
        ),
        (["user", "add", "--help"], ["--role", "--password-file"], ("controller.cli.commands",)),
        (["controller", "--help"], ["--station", "--backend", "--seconds"], ("server",)),
        (["sim", "tracking", "--help"], ["--profile", "--load"], ("server",)),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_a_commands_help_shows_its_options_and_imports_only_its_package(
    argv: list[str], options: list[str], not_imported: tuple[str, ...]
) -> None:
    out, modules = _modules_after(argv)
    assert out.startswith(f"usage: limpact {' '.join(argv[:-1])} ")
    for option in options:
        assert option in out
    assert not _forbidden(modules, *WEB_AND_DATABASE, *not_imported)


@pytest.mark.parametrize(
    ("argv", "must_name"),
    [
        (["frobnicate"], ["unknown command 'frobnicate'", "serve", "sim", "limpact --help"]),
        (["--verbose", "sim"], ["unknown command '--verbose'", "controller", "import"]),
        ([], ["a command is required", "audit", "doctor", "export", "user"]),
        (["controller", "--seconds", "soon"], ["--seconds", "soon", "float"]),
        (["serve", "--backend", "fpga"], ["fpga", "sim", "daq"]),
        (["user"], ["required", "user_command"]),
        (["audit", "check"], ["check", "verify"]),
        (["import"], ["required", "archive"]),
    ],
    ids=lambda v: (
        " ".join(v) if isinstance(v, list) and all(isinstance(x, str) for x in v) else None
    ),
)
def test_an_unknown_command_or_a_bad_argument_is_one_line_and_exit_code_2(
    argv: list[str], must_name: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert_refused(*_run(argv, capsys), must_name)


def test_the_controller_command_imports_no_web_framework_and_no_database() -> None:
    """The dispatcher imports only the command that runs: ``limpact controller`` (which runs
    for a second, on a station of its own) leaves no server module in ``sys.modules``."""
    station = f"cli{uuid.uuid4().hex[:12]}"
    code = (
        "import json, sys\n"
        "from controller.cli import main\n"
        "rc = main(['controller', '--station', sys.argv[1], '--seconds', '1', '--no-realtime',\n"
        "           '--sim-overrun-streak', '1000'])\n"
        "tops = sorted({m.split('.')[0] for m in sys.modules})\n"
        "ran = 'controller.rt.runtime' in sys.modules\n"
        "print(json.dumps({'rc': rc, 'tops': tops, 'ran': ran}))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, station],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"limpact controller: station {station!r}" in proc.stdout
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["rc"] == 0 and result["ran"]
    assert not set(result["tops"]) & {*WEB_AND_DATABASE, "server", "web", "httpx"}
    assert not Path(f"/dev/shm/limpact-{station}").exists()


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_the_controller_never_imports_the_server_and_the_dispatcher_neither_layer() -> None:
    controller = REPO_ROOT / "controller"
    offenders = {
        str(path.relative_to(REPO_ROOT)): sorted(
            m for m in _imports(path) if m.split(".")[0] == "server"
        )
        for path in controller.rglob("*.py")
    }
    assert not {k: v for k, v in offenders.items() if v}
    dispatcher = _imports(controller / "cli" / "__init__.py")
    assert not {m for m in dispatcher if m.split(".")[0] in ("controller", "server")}
    assert {m.split(".")[0] for m in dispatcher} <= set(sys.stdlib_module_names) | {"__future__"}
