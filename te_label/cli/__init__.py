"""The te-label command line: parses options, builds a config, calls the runner.

One module per command group registers its commands on ``app``. Domain errors map to exit
codes (see ``te_label.errors``): 2 config, 3 dataset, 4 frame, 5 strict-mode failure,
6 output folder conflict, 130 interrupted.
"""

from __future__ import annotations

import sys
from typing import Callable

import typer

from te_label.errors import TELabelError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Offline 3D traffic-element labels for driving datasets.")


def echo_err(msg: str) -> None:
    typer.echo(msg, err=True)


def guard(fn: Callable[[], "int | None"]) -> None:
    """Run a command body, mapping domain errors to their exit codes."""
    try:
        code = fn() or 0
    except TELabelError as exc:
        echo_err(f"error: {exc}")
        raise typer.Exit(exc.exit_code)
    except KeyboardInterrupt:
        echo_err("interrupted: written shards are kept; rerun the same command to resume")
        raise typer.Exit(130)
    raise typer.Exit(code)


# command groups (each registers on ``app`` when imported)
from te_label.cli import aggregate, consume, depth, detect, label, tools, topo  # noqa: E402,F401


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
