"""The `softarm` command: one CLI, one module per subcommand group.

Each subcommand module of app/cli/ has ``register(subparsers)`` that adds its subcommands; each
subcommand's handler returns an exit code. Bad arguments exit non-zero with one line on stderr.
"""

from __future__ import annotations

import argparse
import sys

from app.cli import board, calibrate, experiment, serve, shape, twin, vision
from core.params import RigError

GROUPS = (shape, experiment, vision, board, calibrate, serve, twin)


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class DefaultsFormatter(argparse.HelpFormatter):
    """``--help`` shows each option's default, unless it has none or its help names it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.default is None or action.default is False
                or action.default == argparse.SUPPRESS or "default" in text
                or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)"


def _with_defaults(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = DefaultsFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _with_defaults(child)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="softarm",
        description="PDE-based feedback control of a pneumatic soft arm (sim or hardware rig).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for group in GROUPS:
        group.register(sub)
    _with_defaults(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except (CliError, RigError, ValueError, FileNotFoundError) as exc:
        print(f"softarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
