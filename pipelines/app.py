"""The Typer application every `dcorr` command registers on, and the one place where errors become
what the user sees: a `DcorrError` (any user mistake, raised anywhere below) is one line
`error: …` with its exit code; anything else is a bug and keeps its traceback."""
from __future__ import annotations

import sys

import typer

from dcorr.manifests.errors import DcorrError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="dcorr: build, inspect and train on two-view correspondence datasets.")


REMOTE_OUTPUTS = "build, refilter, card, select --out, stats --plot and show --out"


def local_out_path(value: str):
    """Typer parser of a local-folder --out (runs, ablations, benchmarks, imports): sees the raw string,
    so an s3://… URL is refused as such instead of becoming a folder named `s3:`."""
    from dcorr.manifests.output import local_out

    return local_out(value, "--out", REMOTE_OUTPUTS)


def fail(msg: str, code: int = 2):
    """Stop the command with one line (2: the user's input; 1: a check that found problems)."""
    err = DcorrError(msg)
    err.code = code
    raise err


def main() -> None:
    """Console entry point: every usage error is one line (`error: …`), never a box or a traceback."""
    import typer.exceptions as tex
    from typer._click.exceptions import NoArgsIsHelpError

    try:
        rc = app(standalone_mode=False)
    except NoArgsIsHelpError as e:
        typer.echo(e.ctx.get_help())
        sys.exit(0)
    except DcorrError as e:
        typer.echo(f"error: {' '.join(str(e).split())}", err=True)
        sys.exit(e.code)
    except (tex.Abort, KeyboardInterrupt):  # Typer: EOFError → Abort; Ctrl-C outside a command stays raw
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except tex.TyperException as e:
        msg = e.format_message() if hasattr(e, "format_message") else str(e)
        typer.echo(f"error: {' '.join(msg.split())}", err=True)
        sys.exit(getattr(e, "exit_code", 2) or 2)
    if rc == 130:  # Typer returns a KeyboardInterrupt inside a command as a silent 130
        typer.echo("interrupted", err=True)
    sys.exit(rc if isinstance(rc, int) else 0)
