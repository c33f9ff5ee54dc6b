"""conftest.run_cli: the in-process CliRunner call reads like the installed console script."""

import os

from conftest import run_cli


def test_in_process_and_console_script_agree_on_exit_code_and_messages(tmp_path, sample6):
    bad = tmp_path / "p.yaml"
    bad.write_text("fusion: {tolerence_rel: 0.3}\n")
    args = ("run", "--pipeline", bad, "--dataroot", sample6 / "nuscenes", "--out", tmp_path / "o", "--no-progress")
    env_before, cwd_before = dict(os.environ), os.getcwd()
    inproc = run_cli(*args)
    assert dict(os.environ) == env_before and os.getcwd() == cwd_before
    script = run_cli(*args, subprocess=True)
    assert inproc.returncode == script.returncode == 2
    assert inproc.stderr == script.stderr and "tolerence_rel" in inproc.stderr
    assert inproc.stdout == script.stdout
    missing = run_cli("no-such-command")
    assert missing.returncode == run_cli("no-such-command", subprocess=True).returncode == 2
