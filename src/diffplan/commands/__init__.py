"""Implementations of the CLI commands (argument parsing lives in ``diffplan.cli``)."""
