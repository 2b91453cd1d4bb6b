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
import re
import sys

# Headless rendering: MuJoCo picks its GL backend at first import, so set it before any command
# module imports mujoco. A user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from diffdef_jax import __version__, commands, unraisable
from diffdef_jax.locks import LockHeld


class _Parser(argparse.ArgumentParser):
    """Usage errors on one line too (argparse prints the whole usage block first)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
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


#: Failures that are the user's or the environment's, not bugs: one line and exit code 2.
#: ValueError covers bad arguments, gin syntax / type / range errors (turned into ValueError by
#: diffdef_jax.config / diffdef_jax.validate), corrupt datasets and checkpoints (orbax read
#: errors included); OSError covers user paths (missing, is a directory, permissions, disk
#: full); LockHeld another run holding an output directory; FloatingPointError a diverged loss.
EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


def _expected() -> tuple[type[BaseException], ...]:
    return (ValueError, OSError, LockHeld, FloatingPointError)


def one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (gin's "In call to configurable" notes folded in)."""
    text = str(e).strip()
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        text = f"{e.strerror}: {e.filename}"
    parts = [ln.strip() for ln in text.splitlines() if ln.strip()]
    parts = [re.sub(r" \(<(function|class) [^>]*>\)$", "", ln) for ln in parts]
    return "; ".join(parts) or type(e).__name__


def _silence_stderr() -> None:
    """After the one-line error: nothing more on stderr from this process (library noise at
    interpreter exit; the known case, tensorstore's "Event loop is closed" after a failed
    orbax read, is also dropped at its source by ``diffdef_jax.unraisable``). Only for a real
    process (``main()`` without argv), never inside a caller's."""
    sys.stderr.flush()
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
    except OSError:
        return
    sys.stderr = open(os.devnull, "w")  # noqa: SIM115  (lives until exit)


def main(argv: list[str] | None = None) -> int:
    """Run ``diffdef ARGV``; returns the exit code.

    The one error boundary: an expected failure (see ``_expected``) prints ``diffdef CMD:
    error: MESSAGE`` (one line) and returns 2; Ctrl-C prints one line and returns 130 (every
    stage and training run is left resumable: run the same command again). Any other exception
    is a bug and keeps its traceback. Settings bound but unused by the command get a warning.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    prog = f"diffdef {args.command}"
    unraisable.redeliver_interrupts()  # a Ctrl-C inside a gc callback is not lost
    try:
        code = int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; finished stages and saved checkpoints are kept: run the "
              "same command again to resume", file=sys.stderr, flush=True)
        code = EXIT_INTERRUPTED
    except _expected() as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr, flush=True)
        code = EXIT_ERROR
    else:
        _warn_unused(args)
        return code
    if argv is None:
        _silence_stderr()
    return code


def _warn_unused(args) -> None:
    """After a successful command other than experiment/sweep: bound settings never used."""
    if args.command in ("experiment", "sweep") or not getattr(args, "gin_binding", None) \
            and not getattr(args, "gin_file", None):
        return
    from diffdef_jax import validate  # lazy: imports the whole pipeline, as a command's run does

    names = [n for n in validate.unused_bindings()
             if n not in validate.experiment_only_bindings()]  # those were warned about before
    if names:
        print(f"warning: diffdef {args.command}: these bound settings were not used: "
              f"{', '.join(names)}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
