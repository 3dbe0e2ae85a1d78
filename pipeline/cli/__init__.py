"""The ``fr3d`` command: one subcommand per stage, each calling the stage function the Prefect flow calls.

Each module in ``COMMAND_MODULES`` exposes ``register(subparsers)``; add a stage by adding a module.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys

from cache_schema.errors import ValidationError
from pipeline.infra.interrupts import Interrupted, sigterm_as_interrupt

COMMAND_MODULES = [
    "pipeline.cli.data",
    "pipeline.cli.teacher",
    "pipeline.cli.teacher_training",
    "pipeline.cli.tokens",
    "pipeline.cli.cache",
    "pipeline.cli.student",
    "pipeline.cli.evaluate",
    "pipeline.cli.diagnose",
    "pipeline.cli.export",
    "pipeline.cli.forecast",
    "pipeline.cli.ship",
]


def build_parser(extra=()) -> argparse.ArgumentParser:
    """``fr3d`` with every stage command, plus the commands of the ``extra`` ``register(subparsers)``
    callables (the flow-level ``demo`` of ``flows.cli``)."""
    parser = argparse.ArgumentParser(
        prog="fr3d",
        description="FR3D: forecast future depth, camera poses and 3D scenes from a few monocular frames.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for register in extra:
        register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse and dispatch; bad input becomes a one-line error naming the file and rule, and ctrl-C or SIGTERM
    a one-line note of what was kept (exit 2 for both)."""
    args = parser.parse_args(argv)
    try:
        with sigterm_as_interrupt():
            return int(args.func(args) or 0)
    except ValidationError as e:
        # Bad input: the message names the file and the rule; no traceback needed.
        print(f"fr3d {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:  # a resumable stage kept its work and says how to go on
        print(f"fr3d {args.command}: interrupted: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        # A full disk is not a bug: outputs are written beside their target and renamed, so what was
        # there before is intact and one line says so.
        where = f"{e.filename}: " if e.filename else ""
        print(f"fr3d {args.command}: error: {where}no space left on device; earlier outputs are intact, "
              "free some space and rerun", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # stopped outside a resumable stage's loop: whatever was written is whole
        print(f"fr3d {args.command}: interrupted; finished work is kept, rerun the same command to go on",
              file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
