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
        (["launch", "--agents", "2", "--data", ".", "--set-agent", "3:a.b=1"], "K in 1..2"),
        (["launch", "--agents", "2", "--data", ".", "--set-agent", "fusion.x=1"], "--set-agent"),
        (["launch", "--agents", "2", "--data", ".", "--set-agent", "2:fusion.bogus=1"], "bogus"),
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


def test_set_agent_goes_to_that_agent_only(monkeypatch, tmp_path):
    """launch --set-agent K:KEY=VALUE: agent K's daemon gets --set KEY=VALUE after the --sets."""
    import mcnd.agent.launch as launch_mod

    seen = {}

    def fake_launch(n, data, run, args, per_agent_args=None, scheme="tcp"):
        seen.update(args=args, own={k: per_agent_args(k) for k in range(1, n + 1)})
        raise SystemExit(0)

    monkeypatch.setattr(launch_mod, "launch_agents", fake_launch)
    argv = ["launch", "--agents", "2", "--data", str(tmp_path), "--out", str(tmp_path / "r")]
    argv += ["--set", "mapping.eval_views=1", "--set-agent", "2:fusion.global_mesh=false"]
    assert main(argv) == 0  # the fake launch exits 0 before the report
    assert seen["args"][-2:] == ["--set", "mapping.eval_views=1"]
    assert seen["own"] == {1: [], 2: ["--set", "fusion.global_mesh=false"]}
