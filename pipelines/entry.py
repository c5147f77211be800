"""The `dcorr` console script. The CLI's imports (torch, OpenCV) take seconds: a Ctrl-C or SIGTERM
during them is one line and exit 130 like any other interrupt, not a traceback from an import."""
from __future__ import annotations

import signal
import sys


def _interrupt(*_):
    raise KeyboardInterrupt


def main() -> None:
    signal.signal(signal.SIGTERM, _interrupt)  # a scheduler's stop takes the Ctrl-C path everywhere
    try:
        from dcorr.pipelines.cli import main as cli_main
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    cli_main()
