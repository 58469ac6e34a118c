"""Subcommands of ``hil``, each a module with register(subparsers)."""
