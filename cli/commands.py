"""Registry of CLI command modules; each module defines `register(app)`."""

from __future__ import annotations

import importlib

import typer

# One module per command family; a module listed here that does not exist yet is skipped.
MODULES = ["data", "synth", "evaluate", "run", "agent", "config_cmd", "merge", "certs"]


def register_all(app: typer.Typer) -> None:
    for name in MODULES:
        try:
            mod = importlib.import_module(f"cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"cli.{name}":
                continue
            raise
        mod.register(app)
