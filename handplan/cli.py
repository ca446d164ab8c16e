"""The `handplan` command: one subcommand per module in `handplan.commands`.

Every subcommand module defines `NAME`, `HELP`, a module docstring with shell
examples (shown by `--help`), `add_arguments(parser)` and `run(args) -> int`;
modules are found by name, listed in the order of `COMMANDS` first.
`HandplanError`s and usage errors (a flag out of its bounds) become one line on
stderr and exit code 2, returned by `main`. Ctrl-C, SIGTERM and SIGHUP stop a
command (`handplan.stopping`): one line on stderr saying what was kept, exit
code 128 + the signal's number.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import handplan.commands
from handplan import __version__
from handplan.errors import HandplanError, InputError
from handplan.outputs import quiet_stdout
from handplan.stopping import StopRequested, handle_signals, stopped_status

#: the order `--help` lists subcommands in; other modules of handplan.commands follow
COMMANDS = ("collect", "data", "train", "evaluate", "classify", "plan", "track", "compare", "view",
            "hand", "calibrate", "transfer")


def command_modules() -> list[str]:
    found = {m.name for m in pkgutil.iter_modules(handplan.commands.__path__) if not m.name.startswith("_")}
    return [c for c in COMMANDS if c in found] + sorted(found - set(COMMANDS))


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line and exit 2 (as argparse does)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="handplan",
        description="Planning and control for underactuated adaptive hands (Yale OpenHand Model T42).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run `handplan COMMAND --help` for a command's options and examples.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in command_modules():
        module = importlib.import_module(f"handplan.commands.{name}")
        p = sub.add_parser(
            module.NAME,
            help=module.HELP,
            description=module.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run, _flags=_flags_by_parameter(p))
    return parser


def _flags_by_parameter(parser) -> dict[str, str]:
    """{parameter name: its flag} of a command (`holdout_paths` -> `--holdout-paths`): a library
    error names the parameter, the command's message the flag the user typed."""
    flags = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):  # `hand emulate`, `data info`: their flags too
            for sub in action.choices.values():
                flags.update(_flags_by_parameter(sub))
        longs = [o for o in action.option_strings if o.startswith("--")]
        if longs:
            flags[action.dest] = longs[0]
    return flags


def _flagged(exc: HandplanError, flags: dict[str, str]) -> HandplanError:
    if isinstance(exc, InputError) and exc.source in flags:
        return exc.with_source(flags[exc.source])
    return exc


def _version() -> str:
    return f"handplan {__version__}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error (its one line already printed)
        return int(exc.code or 0)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    # argv None: this process is the command, and its handlers stay until it exits
    with handle_signals(f"handplan {args.command}", keep=argv is None):
        try:
            code = int(args._run(args) or 0)
            sys.stdout.flush()  # a reader that left (`| head`) is seen here, not in the interpreter's last flush
            return code
        except HandplanError as exc:
            print(f"handplan {args.command}: error: {_flagged(exc, args._flags)}", file=sys.stderr)
            return 2
        except StopRequested as exc:
            return stopped_status(f"handplan {args.command}", exc)
        except KeyboardInterrupt:
            print(f"handplan {args.command}: interrupted", file=sys.stderr)
            return 130
        except BrokenPipeError:
            quiet_stdout()  # the reader left (`| head`): what it read is all it wanted
            return 0


if __name__ == "__main__":
    sys.exit(main())
