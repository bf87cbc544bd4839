"""The CLI shell: usage errors and bad values are one message and exit 2, never a traceback."""

import subprocess
import sys

import pytest

from cli.main import main


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["info"], "Missing argument"),
        (["run", "--bogus"], "No such option"),
        (["status", "--swarm", "bad name"], "invalid swarm name"),
        (["launch", "--agents", "2", "--data", ".", "--swarm", "a/b"], "invalid swarm name"),
    ],
)
def test_usage_errors_exit_2_with_message(argv, needle, capsys):
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_no_traceback_in_a_real_process():
    r = subprocess.run(
        [sys.executable, "-m", "cli.main", "run", "--bogus"], capture_output=True, text=True
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "No such option" in r.stderr


def test_version():
    assert main(["version"]) == 0
