"""`te-label --help` groups every command in a panel: label / evaluate / inspect / train / tools."""

from __future__ import annotations

import re

from typer.testing import CliRunner

from te_label.cli import PANELS, app

# where each command belongs (a new command must be placed here and in its registration)
EXPECTED = {
    "Label": {"run", "lift", "detect", "topo", "aggregate"},
    "Evaluate": {"eval-3d", "eval-depth", "eval-detect", "calibrate-detect"},
    "Inspect": {"inspect", "stats", "render", "report"},
    "Train": {"train-detector"},
    "Tools": {"sample", "schema", "version", "corrupt", "bench2drive-boxes"},
}


def _panels(text: str) -> dict[str, set[str]]:
    """Panel title -> the command names listed under it, read from the rich box drawing."""
    panels: dict[str, set[str]] = {}
    current = None
    for line in text.splitlines():
        head = re.match(r"^\s*╭─ (.+?) ─", line)
        if head:
            current = head.group(1)
            panels[current] = set()
            continue
        row = re.match(r"^\s*│ ([a-z][a-z0-9-]+)\s{2,}", line)
        if row and current is not None:
            panels[current].add(row.group(1))
    return panels


def test_help_lists_each_panel_with_its_commands():
    result = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "120", "TERMINAL_WIDTH": "120"})
    assert result.exit_code == 0, result.output
    panels = _panels(result.output)
    assert list(PANELS) == list(EXPECTED)
    for title, commands in EXPECTED.items():
        assert title in panels, f"no {title!r} panel in --help:\n{result.output}"
        assert panels[title] == commands, (title, panels[title])
    # the panels come in the declared order, after the options
    order = [t for t in panels if t in EXPECTED]
    assert order == list(EXPECTED)


def test_every_registered_command_has_a_panel():
    names = {c.name for c in app.registered_commands}
    assert names == set().union(*EXPECTED.values())
    assert all(c.rich_help_panel in PANELS for c in app.registered_commands)
