"""The docs stay true to the tree: README's Layout names every package, docs/cli.md holds the exit codes
errors.py defines, relative links resolve, and no page points to a document users do not have."""

from __future__ import annotations

import ast
import importlib.util
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
CLI_PAGE = REPO / "docs" / "cli.md"


def _layout_block() -> str:
    """The code block of README's "## Layout" section."""
    text = README.read_text()
    m = re.search(r"^## Layout\n(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    assert m, "README.md has no '## Layout' section"
    block = re.search(r"^```\n(.*?)^```", m.group(1), flags=re.S | re.M)
    assert block, "README's Layout section has no code block of the tree"
    return block.group(1)


def _top_level_packages() -> set[str]:
    return {p.parent.name for p in (REPO / "te_label").glob("*/__init__.py")}


def test_readme_layout_names_every_top_level_package():
    block = _layout_block()
    listed = set(re.findall(r"^  ([a-z_]+)/", block, flags=re.M))  # indented under te_label/
    packages = _top_level_packages()
    assert packages, "no packages found under te_label/"
    missing = sorted(packages - listed)
    assert not missing, f"README's Layout section does not describe te_label/{missing}: add a line for each"
    gone = sorted(listed - packages)
    assert not gone, f"README's Layout section lists te_label/{gone}, which is not a package (any more)"


def test_readme_layout_folders_exist():
    listed = re.findall(r"^([a-z_]+)/", _layout_block(), flags=re.M)
    assert "te_label" in listed
    for name in listed:
        assert (REPO / name).is_dir(), f"README's Layout lists {name}/, which does not exist"


def _exit_codes_module():
    spec = importlib.util.spec_from_file_location("exit_codes", REPO / "scripts" / "exit_codes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_page_exit_codes_equal_errors_module():
    mod = _exit_codes_module()
    text = CLI_PAGE.read_text()
    assert mod.START in text and mod.END in text, "docs/cli.md lost the exit-code table markers"
    page = text[text.index(mod.START) : text.index(mod.END) + len(mod.END)]
    assert page == mod.block(), (
        "docs/cli.md's exit codes differ from te_label/foundation/errors.py: run `python scripts/exit_codes.py --write docs/cli.md`"
    )


def test_exit_code_table_covers_every_error_class_and_the_guard():
    from te_label.foundation import errors

    codes = {code for code, _, _ in _exit_codes_module().rows()}
    classes = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, errors.TELabelError)]
    assert {c.exit_code for c in classes} <= codes
    assert {0, 130} <= codes and errors.EXIT_INTERRUPTED == 130
    # the units-failed error lives with the others (one module defines every code)
    from te_label.pipeline import runner

    assert runner.UnitsFailedError is errors.UnitsFailedError and errors.UnitsFailedError.exit_code == 7


def _pages() -> list[Path]:
    return [README, REPO / "CONTRIBUTING.md", REPO / "CHANGELOG.md", *sorted((REPO / "docs").glob("*.md"))]


def _anchors(path: Path) -> set[str]:
    """GitHub's anchors of a page's headings (lower case, punctuation dropped, spaces to hyphens)."""
    out = set()
    for line in path.read_text().splitlines():
        m = re.match(r"^#{1,6} (.+)$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            out.add(slug)
    return out


@pytest.mark.parametrize("page", _pages(), ids=lambda p: p.relative_to(REPO).as_posix())
def test_relative_links_resolve(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"^[a-z]+://", target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        assert dest.exists(), f"{page.name}: link to {target} does not resolve"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{page.name}: no heading #{anchor} in {dest.name}"


def test_no_pointer_to_a_document_users_do_not_have():
    # the project's reference notes are not shipped: files must state the facts themselves
    needles = ("REFERENCE" + " section", "REFERENCE" + ".md")
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO, capture_output=True, text=True
    ).stdout.split()
    if not files:
        pytest.skip("not a git checkout: cannot list the project's files")
    hits = []
    for name in files:
        path = REPO / name
        if path.suffix in {".pt", ".png", ".jpg", ".parquet"} or not path.is_file():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        hits += [f"{name}: {n}" for n in needles if n in text]
    assert not hits, hits


def _module_file(parts: list[str]) -> Path | None:
    base = REPO.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _top_level_names(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


@pytest.mark.parametrize("page", _pages(), ids=lambda p: p.relative_to(REPO).as_posix())
def test_named_files_and_modules_exist(page):
    """Paths (`te_label/...`, `tests/...`) and dotted names (`te_label.x.y.name`) in the docs exist.

    CHANGELOG names old modules on purpose; `te_label.<key>` with one part after the package is a
    Parquet metadata key (`te_label.config_hash`), not a module."""
    if page.name == "CHANGELOG.md":
        pytest.skip("the changelog names old module paths on purpose")
    text = page.read_text()
    for ref in re.findall(r"`((?:te_label|tests|scripts|benchmarks|schemas|pipelines)/[^`\s:<>*]*)`", text):
        assert (REPO / ref).exists(), f"{page.name}: `{ref}` does not exist"
    for ref in re.findall(r"`(te_label(?:\.[A-Za-z_]\w*)+)", text):
        parts = ref.split(".")
        if len(parts) == 2:
            continue
        for i in range(len(parts), 0, -1):
            path = _module_file(parts[:i])
            if path is not None:
                break
        rest = parts[i:]
        assert path is not None and len(rest) <= 1, f"{page.name}: `{ref}` names no module"
        if rest:
            assert rest[0] in _top_level_names(path), f"{page.name}: `{ref}`: {path.relative_to(REPO)} defines no {rest[0]}"


def test_cli_page_panel_table_equals_the_registered_commands():
    from te_label.cli import PANELS, app

    rows = re.findall(r"^\| (\w+) \| ((?:`[a-z0-9-]+`(?:, )?)+) \|", CLI_PAGE.read_text(), flags=re.M)
    page = {panel: set(re.findall(r"`([a-z0-9-]+)`", cmds)) for panel, cmds in rows}
    registered: dict[str, set[str]] = {}
    for c in app.registered_commands:
        registered.setdefault(c.rich_help_panel, set()).add(c.name)
    assert list(page) == list(PANELS), "docs/cli.md's panel table lists other panels, or in another order, than --help"
    assert page == registered, "docs/cli.md's panel table differs from the commands' rich_help_panel registrations"
