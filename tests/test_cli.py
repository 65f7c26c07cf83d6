"""The ``vmci`` command's conventions, run as a user runs it: a version, help when given nothing, errors on stderr,
exit 2 for bad usage or input and 1 for a failure while running, ``--log-level`` and one log format everywhere."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from vmci_services.cli import COMMANDS
from vmci_services.cli import main as vmci_main
from vmci_stream.io.recording.reader import DEFAULT_RECORDING

LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR) vmci\.\w+: ", re.MULTILINE)


def vmci(*arguments: str, cwd: Path | None = None, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vmci_services.cli", *arguments], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, check=False)


def test_version_and_help() -> None:
    version = vmci("--version")
    assert version.returncode == 0 and re.fullmatch(r"vmci \d+\.\d+\.\d+\n", version.stdout)
    nothing = vmci()
    assert nothing.returncode == 2 and nothing.stdout == ""
    assert "usage: vmci" in nothing.stderr and "Start with 'vmci demo'" in nothing.stderr
    assert "``" not in nothing.stderr and ":mod:" not in nothing.stderr  # prose, not reStructuredText
    helped = vmci("--help")
    assert helped.returncode == 0 and all(name in helped.stdout for name in COMMANDS)
    unknown = vmci("nonsense")
    assert unknown.returncode == 2 and "invalid choice" in unknown.stderr and unknown.stdout == ""


def test_every_command_takes_a_log_level(capsys: pytest.CaptureFixture[str]) -> None:
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exited:
            vmci_main([name, "--help"])
        assert exited.value.code == 0
        assert "--log-level {debug,info,warning,error}" in capsys.readouterr().out, name
    bad = vmci("serve", "--log-level", "loud")
    assert bad.returncode == 2 and "invalid choice: 'loud'" in bad.stderr


def test_bad_input_is_exit_2_on_stderr(tmp_path: Path) -> None:
    (tmp_path / "broken.tsv").write_text("not a tsv\n")
    (tmp_path / "bogus.mcap").write_bytes(b"not an mcap file at all")
    for arguments, named in [
        (["import", "broken.tsv", "-o", "x.mcap"], "broken.tsv"),
        (["import", "missing.tsv"], "missing.tsv"),
        (["replay", "missing.mcap"], "missing.mcap"),
        (["replay", "bogus.mcap"], "bogus.mcap: not an MCAP file"),
        (["demo", "bogus.mcap"], "bogus.mcap: not an MCAP file"),
        (["replay", "--speed", "0", "bogus.mcap"], "--speed must be positive"),
    ]:
        result = vmci(*arguments, cwd=tmp_path)
        assert result.returncode == 2, (arguments, result.stdout, result.stderr)
        assert result.stdout == "" and f"vmci {arguments[0]}: " in result.stderr and named in result.stderr, arguments


def test_a_failure_while_running_is_exit_1_and_logs_in_the_shared_format(tmp_path: Path) -> None:
    truncated = tmp_path / "crashed.mcap"
    truncated.write_bytes(DEFAULT_RECORDING.read_bytes()[: DEFAULT_RECORDING.stat().st_size // 2])
    # Nobody subscribes on a port nothing listens on: the replay gives up after its wait.
    nobody = ["--frames", "10", "--wait", "0.3", "--listen", "tcp/127.0.0.1:0", "--connect", "tcp/127.0.0.1:9"]
    result = vmci("replay", str(truncated), *nobody)
    assert result.returncode == 1 and result.stdout == "", result.stdout + result.stderr
    assert "vmci replay: no subscriber on frames" in result.stderr
    (warning,) = [line for line in result.stderr.splitlines() if LOG_LINE.match(line)]
    assert "WARNING vmci.replay: " in warning and "crashed.mcap is truncated" in warning
    quiet = vmci("replay", str(truncated), *nobody, "--log-level", "error")
    assert quiet.returncode == 1 and not LOG_LINE.search(quiet.stderr) and "no subscriber" in quiet.stderr
