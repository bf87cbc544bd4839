"""The mcnd command line: a thin typer shell over the library.

Each command module registers itself on the app; heavy imports (torch,
open3d, zenoh) happen inside the command bodies so `mcnd --help` is fast.
Bad input (mcnd.errors.InputError) becomes one line on stderr and exit 2.
"""

from __future__ import annotations

import sys

import typer

from cli import commands

app = typer.Typer(
    name="mcnd",
    help="Multi-agent collaborative neural RGB-D SLAM over Eclipse Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
commands.register_all(app)


@app.callback()
def _root() -> None:
    """Multi-agent collaborative neural RGB-D SLAM over Eclipse Zenoh."""


@app.command()
def version() -> None:
    """Print the mcnd version."""
    import mcnd

    print(mcnd.__version__)


def main(argv: list[str] | None = None) -> int:
    from mcnd.errors import InputError
    from mcnd.o3d import skip_open3d_ml

    skip_open3d_ml()
    try:
        rc = app(args=argv, standalone_mode=False)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except typer.Exit as e:
        return int(e.exit_code or 0)
    except SystemExit as e:
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # click usage errors and aborts (typer vendors its own click)
        show, code = getattr(e, "show", None), getattr(e, "exit_code", None)
        if callable(show) and isinstance(code, int):
            show()
            return code
        if type(e).__name__ == "Abort":
            return 1
        raise
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())
