"""The ``diffdef`` command.

Each subcommand lives in its own module under ``diffdef_jax.commands``; a module there defines
``register(subparsers)`` which adds its parser and sets ``func`` to a callable taking the parsed
``argparse.Namespace`` and returning an exit code. This file only discovers and dispatches.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

# Headless rendering: MuJoCo picks its GL backend at first import, so set it before any command
# module imports mujoco. A user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from diffdef_jax import __version__, commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffdef",
        description="DiffDef / DefGoalNet / DeformerNet for deformable-object manipulation "
        "in JAX, with an embedded MuJoCo/MJX simulator.",
    )
    parser.add_argument("--version", action="version", version=f"diffdef-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:  # user errors: a message, not a traceback
        print(f"diffdef {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
