"""The te-label command line: parses options, builds a config, calls the runner.

One module per command group registers its commands on ``app``, each in a help panel (``PANEL_*``
below). Each command imports the library function it calls inside its body: `te-label --help` and
the light commands then start without loading torch, Ultralytics or Ray (the `models` and `ray`
extras). Domain errors map to exit codes; every code is defined in ``te_label.foundation.errors``
(the table in docs/cli.md is generated from it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Callable, List, Optional

import typer

from te_label.foundation.errors import EXIT_INTERRUPTED, TELabelError

# ``te-label --help`` groups the commands in these panels (``rich_help_panel=`` on each registration)
PANEL_LABEL = "Label"  # make labels: run, lift, detect, topo, aggregate
PANEL_EVALUATE = "Evaluate"  # measure labels, depth and detections against a truth
PANEL_INSPECT = "Inspect"  # look at a labelled run: counts, images, an HTML report
PANEL_TRAIN = "Train"  # train the TE detector
PANEL_TOOLS = "Tools"  # the sample, schemas, dataset converters, corrupted copies, the version

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Offline 3D traffic-element labels for driving datasets.")


def echo_err(msg: str) -> None:
    typer.echo(msg, err=True)


def guard(fn: Callable[[], "int | None"]) -> None:
    """Run a command body, mapping domain errors to their exit codes."""
    try:
        code = fn() or 0
    except TELabelError as exc:
        echo_err(f"error: {exc}")
        raise typer.Exit(exc.exit_code) from None
    except KeyboardInterrupt:
        echo_err("interrupted: written shards are kept; rerun the same command to resume")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    raise typer.Exit(code)


def split_values(values: Optional[List[str]]) -> Optional[tuple[str, ...]]:
    """A repeatable, comma-separable option (``--camera A,B --camera C``) as one tuple; None when not given."""
    if not values:
        return None
    return tuple(x.strip() for v in values for x in v.split(",") if x.strip())


def write_json(path: Path, data: Any) -> None:
    """Write a report or summary as indented JSON (``--json-out``, ``--summary-json``)."""
    path.write_text(json.dumps(data, indent=2) + "\n")


# command groups (each registers on ``app`` when imported)
from te_label.cli import aggregate, consume, depth, detect, label, tools, topo  # noqa: E402,F401

# panels in this order in --help (rich lists them in the order of their first command)
PANELS = (PANEL_LABEL, PANEL_EVALUATE, PANEL_INSPECT, PANEL_TRAIN, PANEL_TOOLS)
app.registered_commands.sort(key=lambda c: PANELS.index(c.rich_help_panel))


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
