"""The ``stepsight`` command line: one command, one subcommand per task.

Subcommands are discovered, not listed: every module in :mod:`perception.commands` and every
entry point in the ``stepsight.commands`` group (how ``control`` adds ``simulate`` and
``controller`` without ``perception`` importing it) provides ``register(subparsers)``, which adds
its parser and sets ``func`` to a callable taking the parsed arguments and returning an exit code.
Heavy imports stay inside those callables so that ``stepsight --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from importlib.metadata import entry_points


class CommandError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    from . import commands

    parser = argparse.ArgumentParser(
        prog="stepsight",
        description="Perception and swing control for powered lower-limb prostheses (RealSense D435/D435i).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{info.name}").register(sub)
    for ep in entry_points(group="stepsight.commands"):
        try:
            register = ep.load()
        except Exception as e:  # noqa: BLE001 - reported on use, below
            # A broken plug-in must not take `stepsight estimate` down with it; its own command says why.
            _register_unavailable(sub, ep, e)
            continue
        register(sub)
    return parser


def _register_unavailable(sub, ep, error: Exception) -> None:
    why = f"could not load {ep.value}: {type(error).__name__}: {error}"
    # No option prefix: whatever the user typed after the name is taken, so the reason is what they see.
    p = sub.add_parser(ep.name, help=f"(unavailable: {why})", add_help=False, prefix_chars="\x00")
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def run(args):
        raise CommandError(f"this command is unavailable: {why}")

    p.set_defaults(func=run)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CommandError as e:
        print(f"stepsight {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as e:
        # Library errors name the parameter and what came; one line is what a user needs.
        print(f"stepsight {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
