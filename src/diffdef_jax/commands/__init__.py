"""Subcommands of ``diffdef``: one module each, each defining ``register(subparsers)``.

``diffdef`` imports every command module to build its parser, so a command imports its heavy
dependencies (JAX, MuJoCo, matplotlib, the pipeline) inside its ``run``: ``diffdef --help``
and a mistyped command answer at once.
"""
