"""Benchmarks, each a module with register(subparsers)."""
