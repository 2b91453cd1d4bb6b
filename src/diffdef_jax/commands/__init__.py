"""Subcommands of ``diffdef``: one module each, each defining ``register(subparsers)``."""
