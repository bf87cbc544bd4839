"""`mcnd config show`: the resolved configuration with a description of every key."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.options import ConfigOpt, PresetOpt, SetOpt

config_app = typer.Typer(help="The configuration: every key, its value and what it does.")


@config_app.command("show")
def show(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    markdown: Annotated[
        bool,
        typer.Option("--markdown", help="Print the reference page (docs/config.md) instead."),
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", metavar="FILE", help="Write to FILE, not stdout.")
    ] = None,
) -> None:
    """Print the resolved TOML (preset, then --config, then --set) with a comment per key."""
    from mcnd import configdoc
    from mcnd.config import load_config

    if markdown:
        text = configdoc.markdown()
    else:
        text = configdoc.commented_toml(load_config(preset, config, set_ or []))
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)


def register(app: typer.Typer) -> None:
    app.add_typer(config_app, name="config")
