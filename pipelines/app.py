"""The Typer application every `dcorr` command registers on, and the helpers commands share."""
from __future__ import annotations

import sys

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="dcorr: build, inspect and train on two-view correspondence datasets.")


def fail(msg: str, code: int = 2):
    """One line on stderr, then exit (2: the user's input; 1: a check that found problems)."""
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def main() -> None:
    """Console entry point: every usage error is one line (`error: …`), never a box or a traceback."""
    import typer.exceptions as tex
    from typer._click.exceptions import NoArgsIsHelpError

    try:
        rc = app(standalone_mode=False)
    except NoArgsIsHelpError as e:
        typer.echo(e.ctx.get_help())
        sys.exit(0)
    except tex.TyperException as e:
        msg = e.format_message() if hasattr(e, "format_message") else str(e)
        if type(e).__name__ == "Abort":
            typer.echo("interrupted", err=True)
            sys.exit(130)
        typer.echo(f"error: {' '.join(msg.split())}", err=True)
        sys.exit(getattr(e, "exit_code", 2) or 2)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)
