"""Entry point of the ``rig`` command.

Every module in :mod:`rig.cli` (other than this one and names starting with ``_``) is a
subcommand: it exports ``add_subparser(subparsers)``, which adds its parser and sets
``func=handler`` with ``handler(args) -> int``. The system under test adds its own subcommands
the same way, as modules registered in the entry point group ``rig.cli``
(:func:`rig.profile.cli_modules`); ``rig --help`` lists all of them by name, each module named
after its subcommand.

Errors: a :class:`rig.errors.RigError` prints one ``error: ...`` line and exits 2 (``--debug``
shows the traceback); bad arguments exit 2 with one line as well; Ctrl-C exits 130 cleanly.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import traceback
from types import ModuleType

import rig
from rig import profile
from rig.errors import RigError


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one ``error: ...`` line and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        prog = self.prog
        one_line = " ".join(message.split())
        sys.stderr.write(f"error: {prog}: {one_line}\n")
        raise SystemExit(2)


def subcommand_modules() -> list[str]:
    import rig.cli as pkg

    names = [m.name for m in pkgutil.iter_modules(pkg.__path__) if m.name != "main" and not m.name.startswith("_")]
    return sorted(names)


def subcommand_module(name: str) -> str | None:
    """The module of subcommand ``name`` (the rig's own first; the installed profiles' entry
    points are read only for a name the rig does not have), not imported; None: no such one."""
    if name in subcommand_modules():
        return f"rig.cli.{name}"
    return profile.cli_module_names().get(name)


def subcommands() -> list[ModuleType]:
    """The rig's own subcommand modules and those of installed profiles, by subcommand name."""
    mods = [importlib.import_module(f"rig.cli.{name}") for name in subcommand_modules()]
    mods += profile.cli_modules()
    return sorted(mods, key=lambda mod: mod.__name__.rpartition(".")[2])


def build_parser(only: str | None = None) -> OneLineParser:
    """The ``rig`` parser; ``only``: the module of one subcommand (:func:`subcommand_module`),
    whose parser alone it gets (the others are not imported, so that a short command such as
    ``rig status`` does not load the whole rig)."""
    parser = OneLineParser(
        prog="rig",
        description="vce-hil-rig: a software hardware-in-the-loop rig for distributed engine control over CAN.",
    )
    parser.add_argument("--version", action="version", version=f"vce-hil-rig {rig.__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    if only is not None:
        importlib.import_module(only).add_subparser(sub)
        return parser
    for mod in subcommands():
        mod.add_subparser(sub)
    return parser


def _command_module(argv: list[str]) -> str | None:
    """The module of the subcommand named in ``argv`` when it is a known one (options before it:
    only --debug)."""
    for a in argv:
        if a == "--debug":
            continue
        return None if a.startswith("-") else subcommand_module(a)
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser(_command_module(argv))
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return 2
        return int(args.func(args) or 0)
    except RigError as exc:
        if debug:
            traceback.print_exc()
        msg = str(exc).replace("\n", " ")
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # stdout closed by a pager or `head`: not an error of ours
        sys.stdout = None  # type: ignore[assignment]
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
