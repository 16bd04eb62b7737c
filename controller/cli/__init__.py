"""The ``limpact`` command line: a dispatcher that belongs to no layer.

It names no command and imports none. Each installed package contributes its own, one entry
point per command in the group ``limpact.commands`` (``pyproject.toml``), as ``ros2cli`` does:
the entry point's name is the command and its object a :class:`Command`. ``limpact COMMAND``
imports only that command's module, so ``limpact controller`` loads no web framework and no
database; ``limpact --help`` imports every command's module, which is light by rule (standard
library at import time; the heavy modules are imported when a command runs), and lists every
command with its one-line purpose. Today:

    controller/cli/commands.py   sim, controller, doctor, view
    server/cli.py                serve, user, audit, export, import

:class:`Parser` is the one argument parser of every command: a bad argument (an unknown
command included) gives one line on stderr that names it and what is allowed, and exit code 2;
no traceback reaches the user. This module imports the standard library only; it lives in the
``controller`` package because the repository has no neutral one, and imports neither layer.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NoReturn

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

__all__ = ["ENTRY_POINT_GROUP", "Command", "Parser", "main", "run"]

#: The entry-point group in which packages declare their commands.
ENTRY_POINT_GROUP = "limpact.commands"

PROG = "limpact"


class Parser(argparse.ArgumentParser):
    """The argument parser of every ``limpact`` command: an error is one line, exit code 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{PROG}: error: {message}\n")
        raise SystemExit(2)


class Command:
    """One top-level command, as a package declares it.

    ``help`` is the one line ``limpact --help`` shows; ``add_arguments`` fills the command's
    own parser; ``run`` runs the parsed arguments and returns the exit code (it turns its own
    refusals into one line on stderr). The module that defines a command must be cheap to
    import: what the command needs at run time it imports in ``run``.
    """

    __slots__ = ("add_arguments", "help", "name", "run")

    def __init__(
        self,
        name: str,
        help: str,
        add_arguments: Callable[[argparse.ArgumentParser], None],
        run: Callable[[argparse.Namespace], int],
    ) -> None:
        self.name = name
        self.help = help
        self.add_arguments = add_arguments
        self.run = run

    def __repr__(self) -> str:
        return f"Command({self.name!r}, {self.help!r})"

    @property
    def provider(self) -> str:
        """The package that contributes the command (the top package of its module)."""
        return self.run.__module__.partition(".")[0]


def _listing(commands: Sequence[Command]) -> str:
    """The commands with their purpose, grouped by the package that contributes them (both in
    alphabetical order)."""
    width = max(len(c.name) for c in commands) + 2
    groups: dict[str, list[Command]] = {}
    for c in sorted(commands, key=lambda c: (c.provider, c.name)):
        groups.setdefault(c.provider, []).append(c)
    return "\n\n".join(
        f"{provider} commands:\n" + "\n".join(f"  {c.name:<{width}}{c.help}" for c in group)
        for provider, group in groups.items()
    )


def _build_parser(commands: Sequence[Command], description: str) -> Parser:
    """The top-level parser of ``commands`` (each with its own options)."""
    parser = Parser(
        prog=PROG,
        usage=f"{PROG} [-h] COMMAND ...",
        description=f"{description}\n\n{_listing(commands)}",
        epilog=f"'{PROG} COMMAND --help' shows the options of a command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(
        dest="command",
        metavar="COMMAND",
        required=True,
        parser_class=Parser,
        help=argparse.SUPPRESS,
    )
    for c in commands:
        c.add_arguments(
            sub.add_parser(c.name, prog=f"{PROG} {c.name}", help=c.help, description=c.help)
        )
    return parser


def run(commands: Sequence[Command], argv: Sequence[str] | None, description: str) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) for one of ``commands`` and run it."""
    args = _build_parser(commands, description).parse_args(argv)
    by_name = {c.name: c for c in commands}
    return by_name[args.command].run(args)


def _entry_points() -> dict[str, EntryPoint]:
    """The installed commands by name, without importing them (the first of a name wins)."""
    from importlib.metadata import entry_points

    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def _load(ep: EntryPoint) -> Command:
    """The command an entry point names; one line and exit code 2 if it names none (an
    installation older than the code: ``pip install -e .`` again)."""
    where = f"entry point {ep.name} = {ep.value} ({ENTRY_POINT_GROUP})"
    try:
        obj: Any = ep.load()
    except (ImportError, AttributeError) as exc:
        Parser(prog=PROG).error(f"{where} cannot be loaded: {exc}; reinstall: pip install -e .")
    if not isinstance(obj, Command) or obj.name != ep.name:
        Parser(prog=PROG).error(f"{where} is not the limpact command {ep.name!r}")
    return obj


DESCRIPTION = "LIMPACT exoskeleton: the 1 kHz controller, its simulation and the clinical console."


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``limpact`` console script (and ``python -m controller.cli``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    found = _entry_points()
    if not found:
        sys.stderr.write(
            f"{PROG}: error: no command is installed (entry points {ENTRY_POINT_GROUP!r}); "
            "reinstall the package: pip install -e .\n"
        )
        return 2
    names = ", ".join(sorted(found))
    if not args:
        Parser(prog=PROG).error(f"a command is required; allowed: {names} ({PROG} --help)")
    first = args[0]
    if first in found:  # import only the command that runs
        return run([_load(found[first])], args, DESCRIPTION)
    if first in ("-h", "--help"):  # every command, with its purpose
        return run([_load(ep) for ep in found.values()], args, DESCRIPTION)
    Parser(prog=PROG).error(f"unknown command {first!r}; allowed: {names} ({PROG} --help)")
