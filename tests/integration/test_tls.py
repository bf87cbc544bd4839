"""Authenticated swarms over real zenoh on loopback: `mcnd certs`, mutual TLS, access control.

Agents 1 and 2 of a swarm talk over tls/ with the configs `mcnd certs` made:
tokens, puts, a query and its reply pass. Agent 2 cannot speak as agent 1
(puts and a liveliness token under another agent's prefix never arrive); an
agent with a certificate of another CA, and a plain-TCP session, cannot join.
With `mcnd certs --passwords` an agent also needs its user/password: with the
right one it joins, with a wrong one or none it never does.
"""

from __future__ import annotations

import json
import shutil
import threading
import time

import pytest

from tests.integration.netutil import free_ports, wait_for

pytestmark = [
    pytest.mark.timeout(180),
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command"),
]


@pytest.fixture(scope="module")
def swarms(tmp_path_factory):
    from cli.main import main

    root = tmp_path_factory.mktemp("certs")
    assert main(["certs", str(root / "lab"), "--swarm", "lab", "--agents", "3"]) == 0
    assert main(["certs", str(root / "other"), "--swarm", "lab", "--agents", "3"]) == 0
    pw = ["certs", str(root / "pw"), "--swarm", "lab", "--agents", "3", "--passwords"]
    assert main(pw) == 0
    return root


def stays_false(pred, seconds: float, interval: float = 0.05) -> bool:
    """pred() stays falsy until a deadline `seconds` from now (polled)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if pred():
            return False
        time.sleep(interval)
    return not pred()


def test_certs_folder(swarms, capsys):
    from cli.main import main

    lab = swarms / "lab"
    names = sorted(p.name for p in lab.iterdir())
    who = ["agent1", "agent2", "agent3", "observer"]
    assert names == sorted(
        ["ca.pem", "ca.key", "swarm.json"]
        + [f"{w}.{e}" for w in who for e in ("pem", "key", "json5")]
    )
    assert json.loads((lab / "swarm.json").read_text()) == {"swarm": "lab", "agents": [1, 2, 3]}
    assert (lab / "agent1.key").stat().st_mode & 0o077 == 0  # private keys are private
    assert (lab / "observer.json5").stat().st_mode & 0o077 == 0
    cfg = json.loads((lab / "agent2.json5").read_text())
    assert cfg["transport"]["link"]["tls"]["enable_mtls"] is True
    acl = cfg["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    own = {r["id"]: r for r in acl["rules"]}["write-own-2"]
    assert own["key_exprs"] == ["mcnd/lab/2/**"] and "put" in own["messages"]
    # the observer (mcnd status --tls) has no rule that lets what it sends in
    obs = [p for p in acl["policies"] if p["subjects"] == ["observer"]]
    assert obs == [{"rules": ["read-swarm", "send"], "subjects": ["observer"]}]
    # bad input is one line and exit 2
    assert main(["certs", str(lab), "--swarm", "lab", "--agents", "2"]) == 2
    assert main(["certs", str(swarms / "x"), "--swarm", "a/b", "--agents", "2"]) == 2
    err = capsys.readouterr().err
    assert "not an empty folder" in err and "invalid swarm name" in err


def test_certs_passwords_folder(swarms, tmp_path):
    """--passwords: a dictionary and each one's credentials, private; the zenoh configs
    hold no password (it goes in at start); unreadable or malformed files are refused."""
    from mcnd.errors import InputError
    from mcnd.net.certs import swarm_usrpwd
    from mcnd.net.session import make_zenoh_config, read_usrpwd

    pw, lab = swarms / "pw", swarms / "lab"
    who = ["agent1", "agent2", "agent3", "observer"]
    names = {p.name for p in pw.iterdir()}
    assert {f"{w}.usrpwd" for w in who} | {"passwords.txt"} <= names
    assert not any(p.suffix == ".usrpwd" for p in lab.iterdir())
    for f in [pw / "passwords.txt"] + [pw / f"{w}.usrpwd" for w in who]:
        assert f.stat().st_mode & 0o077 == 0, f
    table = dict(read_usrpwd(pw / "passwords.txt", dictionary=True))
    assert sorted(table) == who and len(set(table.values())) == 4
    assert all(len(v) >= 32 for v in table.values())
    for w in who:
        assert read_usrpwd(pw / f"{w}.usrpwd") == [(w, table[w])]
    assert table["agent2"] not in (pw / "agent2.json5").read_text()
    assert swarm_usrpwd(pw, 2) == (pw / "agent2.usrpwd", pw / "passwords.txt")
    assert swarm_usrpwd(pw, None) == (pw / "observer.usrpwd", None)
    assert swarm_usrpwd(lab, 2) is None and swarm_usrpwd(lab, None) is None
    cfg = make_zenoh_config(
        config_file=pw / "agent2.json5",
        usrpwd_file=pw / "agent2.usrpwd",
        usrpwd_dictionary=pw / "passwords.txt",
    )
    auth = json.loads(cfg.get_json("transport/auth/usrpwd"))
    assert auth == {
        "user": "agent2",
        "password": table["agent2"],
        "dictionary_file": str((pw / "passwords.txt").resolve()),
    }
    open_ = tmp_path / "open.usrpwd"
    open_.write_text("agent2:x\n")
    open_.chmod(0o644)
    bad = {"two.usrpwd": "a:b\nc:d\n", "nocolon.usrpwd": "agent2\n", "empty.usrpwd": "agent2:\n"}
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
        (tmp_path / name).chmod(0o600)
    for f, err in [(open_, "chmod 600")] + [(tmp_path / n, "user:password") for n in bad]:
        with pytest.raises(InputError, match=err):
            make_zenoh_config(usrpwd_file=f)
    # half a password folder is an error, not a swarm that silently refuses the agent
    half = tmp_path / "half"
    half.mkdir()
    shutil.copy(pw / "passwords.txt", half / "passwords.txt")
    with pytest.raises(InputError, match="not agent 2's credentials"):
        swarm_usrpwd(half, 2)


def test_user_password_over_tls(swarms, tmp_path):
    """Agent 1 of a --passwords swarm: agent 2 with its user/password joins and its put
    arrives; agent 2's certificate with a wrong password, or with none, never joins (tokens
    and puts never arrive either way); the observer joins with its own."""
    from mcnd.net.session import open_session

    pw = swarms / "pw"
    (port,) = free_ports(1)
    ep = f"tls/127.0.0.1:{port}"
    got: list[str] = []
    lock = threading.Lock()

    def on(m):
        with lock:
            got.append(m.key)

    def keys_got():
        with lock:
            return list(got)

    wrong = tmp_path / "wrong.usrpwd"
    wrong.write_text("agent2:" + "x" * 32 + "\n")
    wrong.chmod(0o600)
    tokens = "mcnd/lab/*/alive"
    auth1 = {"usrpwd_file": pw / "agent1.usrpwd", "usrpwd_dictionary": pw / "passwords.txt"}
    with open_session(listen=[ep], config_file=pw / "agent1.json5", **auth1) as a:
        hold = [a.subscribe("mcnd/lab/**", on), a.declare_token("mcnd/lab/1/alive")]
        for usrpwd in (wrong, None):  # a wrong password; no credentials at all
            with open_session(
                connect=[ep], config_file=pw / "agent2.json5", usrpwd_file=usrpwd,
                usrpwd_dictionary=pw / "passwords.txt",
            ) as c:  # fmt: skip
                hold.append(c.declare_token("mcnd/lab/2/alive"))

                def joined(c=c):
                    c.put("mcnd/lab/2/to/1/desc", b"impostor")
                    return c.tokens(tokens) != ["mcnd/lab/2/alive"] or a.tokens(tokens) != [
                        "mcnd/lab/1/alive"
                    ]

                assert stays_false(lambda: joined() or keys_got(), 4.0), (usrpwd, keys_got())
        auth2 = {"usrpwd_file": pw / "agent2.usrpwd", "usrpwd_dictionary": pw / "passwords.txt"}
        with open_session(connect=[ep], config_file=pw / "agent2.json5", **auth2) as b:
            hold.append(b.declare_token("mcnd/lab/2/alive"))
            want = ["mcnd/lab/1/alive", "mcnd/lab/2/alive"]
            wait_for(lambda: a.tokens(tokens) == want, 20, "agent 2's token with its password")
            b.put("mcnd/lab/2/to/1/desc", b"agent 2")
            wait_for(lambda: keys_got() == ["mcnd/lab/2/to/1/desc"], 10, "agent 2's put")
        with open_session(
            connect=[ep], config_file=pw / "observer.json5", usrpwd_file=pw / "observer.usrpwd"
        ) as o:
            wait_for(lambda: o.tokens(tokens) == ["mcnd/lab/1/alive"], 20, "the observer's view")
    del hold


def test_mutual_tls_and_access_control(swarms):
    from mcnd.net.session import open_session

    lab, other = swarms / "lab", swarms / "other"
    (port, plain_port) = free_ports(2)
    ep = f"tls/127.0.0.1:{port}"
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on(m):
        with lock:
            got.append((m.key, m.payload))

    def keys_got():
        with lock:
            return [k for k, _ in got]

    with open_session(listen=[ep], config_file=lab / "agent1.json5") as a:
        hold = [a.subscribe("mcnd/lab/**", on), a.declare_token("mcnd/lab/1/alive")]
        with open_session(connect=[ep], config_file=lab / "agent2.json5") as b:
            hold.append(b.declare_token("mcnd/lab/2/alive"))
            wait_for(lambda: a.tokens("mcnd/lab/*/alive") == ["mcnd/lab/1/alive", "mcnd/lab/2/alive"], 20, "agent 2's token over TLS")  # fmt: skip
            # agent 2 tries to speak as agent 1 and as agent 3: nothing of it arrives
            hold.append(b.declare_token("mcnd/lab/3/alive"))
            b.put("mcnd/lab/1/to/3/desc", b"as agent 1")
            b.put("mcnd/lab/3/to/1/desc", b"as agent 3")
            b.put("mcnd/lab/2/to/1/desc", b"as itself")  # after the others, on the same link
            wait_for(lambda: keys_got(), 10, "agent 2's own put")
            time.sleep(0.5)  # anything the spoofed puts would bring is on the link before
            assert keys_got() == ["mcnd/lab/2/to/1/desc"]
            assert "mcnd/lab/3/alive" not in a.tokens("mcnd/lab/*/alive")
            # a query to agent 1's weights and its reply pass; a reply as agent 3 does not
            hold.append(a.serve("mcnd/lab/1/weights", lambda r: (r.reply(r.key, b"W"), r.finish())))
            ask = {"since": "0", "for": "2"}
            replies = wait_for(
                lambda: list(b.request("mcnd/lab/1/weights", ask, timeout_s=2)), 20, "a reply"
            )  # the queryable's declaration travels to b first
            assert [m.payload for m in replies] == [b"W"]
            hold.append(b.serve("mcnd/lab/3/weights", lambda r: (r.reply(r.key, b"X"), r.finish())))
            hold.append(b.serve("mcnd/lab/2/weights", lambda r: (r.reply(r.key, b"Y"), r.finish())))
            ask2 = {"for": "1"}
            wait_for(lambda: list(a.request("mcnd/lab/2/weights", ask2, timeout_s=2)), 20, "reply")
            assert list(a.request("mcnd/lab/3/weights", ask2, timeout_s=2)) == []
        # the observer hears the swarm and asks it, but what it puts never arrives
        with open_session(connect=[ep], config_file=lab / "observer.json5") as o:
            wait_for(lambda: o.tokens("mcnd/lab/*/alive") == ["mcnd/lab/1/alive"], 20, "tokens")
            assert (
                wait_for(
                    lambda: list(o.request("mcnd/lab/1/weights", ask, timeout_s=2)), 20, "a reply"
                )[0].payload
                == b"W"
            )
            o.put("mcnd/lab/1/to/2/desc", b"observer as agent 1")
            hold.append(o.declare_token("mcnd/lab/4/alive"))
            time.sleep(1.0)
            assert keys_got() == ["mcnd/lab/2/to/1/desc"]
            assert a.tokens("mcnd/lab/*/alive") == ["mcnd/lab/1/alive"]
        # a certificate of another CA (same swarm name, same agent id) cannot connect
        with open_session(connect=[ep], config_file=other / "agent2.json5") as c:
            hold.append(c.declare_token("mcnd/lab/2/alive"))
            c.put("mcnd/lab/2/to/1/desc", b"other CA")
            time.sleep(2.0)
            assert a.tokens("mcnd/lab/*/alive") == ["mcnd/lab/1/alive"]
        # plain TCP cannot join: neither on the TLS port nor by asking agent 1 to connect
        with open_session(connect=[f"tcp/127.0.0.1:{port}"]) as d:
            hold.append(d.declare_token("mcnd/lab/2/alive"))
            d.put("mcnd/lab/2/to/1/desc", b"plain")
            time.sleep(2.0)
            assert a.tokens("mcnd/lab/*/alive") == ["mcnd/lab/1/alive"]
            assert d.tokens("mcnd/lab/*/alive") == ["mcnd/lab/2/alive"]
        assert keys_got() == ["mcnd/lab/2/to/1/desc"]
    del plain_port, hold


def test_start_tls_flag_checks_endpoints(swarms, tmp_path, capsys):
    from cli.main import main

    base = ["start", "--agent", "1", "--data", str(tmp_path), "--tls", str(swarms / "lab")]
    assert main(base + ["--listen", "tcp/127.0.0.1:7447"]) == 2
    assert main(base[:-1] + [str(tmp_path), "--listen", "tls/127.0.0.1:7447"]) == 2
    err = capsys.readouterr().err
    assert "a TLS swarm needs tls/ endpoints" in err and "no TLS config for agent 1" in err


def test_daemon_over_tls_hears_its_peer_and_not_an_impostor(swarms, synth_scene, tmp_path):
    """`mcnd start --tls`: agent 2 (with its certificate) reaches agent 1's inbox; what it
    puts as agent 3 never arrives, so agent 1 has no record of an agent 3."""
    import signal

    from mcnd.net.session import open_session
    from protocol import encode
    from protocol.messages import Hello
    from tests.integration.test_daemons import log_tail, read_json, start

    data = synth_scene(agents=2, frames=16, width=160, height=120)
    run = tmp_path / "run"
    run.mkdir()
    (port,) = free_ports(1)
    ep = f"tls/127.0.0.1:{port}"
    extra = ["--swarm", "lab", "--tls", str(swarms / "lab"), "--linger", "60"]
    proc = start(1, data, run, ep, [], extra)
    d = run / "agent1"
    try:
        with open_session(connect=[ep], config_file=swarms / "lab" / "agent2.json5") as t:
            tok = t.declare_token("mcnd/lab/2/alive")
            wait_for(lambda: t.tokens("mcnd/lab/1/alive"), 120, "agent 1's token over TLS")
            from mcnd.net.links import CHUNK_HEADER

            for src, seq in ((3, 1), (2, 1)):  # the impostor first, then agent 2 itself
                hello = encode(Hello(agent=src, swarm="lab"), src=src, seq=seq)
                t.put(f"mcnd/lab/{src}/to/1/control", hello, CHUNK_HEADER.pack(seq, 0, 1))
            rec = wait_for(
                lambda: (r := read_json(d / "peers" / "agent2.json")) and r["hello"] and r,
                60,
                "agent 2's hello",
            )
            assert rec["hello"]["agent"] == 2 and rec["live"]
            assert not (d / "peers" / "agent3.json").exists()
            del tok
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, log_tail(run, 1)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (d / "peers" / "agent3.json").exists()
    assert read_json(d / "peers" / "summary.json")["bad_unknown"] == 0


def test_launch_and_status_over_tls(swarms, synth_scene, tmp_path, capsys):
    """`mcnd launch --tls` on a --passwords folder: the daemons speak tls/ with their own
    certificates and user/passwords; `mcnd status --tls` joins as the observer and sees
    both, and with a wrong observer password sees none; a swarm name the certificates are
    not for is one line and exit 2."""
    import subprocess
    import sys

    from cli.main import main
    from tests.integration.test_daemons import CHEAP, ROOT, read_json

    lab = swarms / "pw"
    data = synth_scene(agents=2, frames=12, width=160, height=120)
    assert main(["launch", "--agents", "2", "--data", str(data), "--tls", str(lab)]) == 2
    assert "are for swarm 'lab', not 'default'" in capsys.readouterr().err
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "cli.main", "launch", "--agents", "2", "--data", str(data)]
    cmd += ["--out", str(run), "--swarm", "lab", "--tls", str(lab), "--linger", "60"] + CHEAP
    out = open(tmp_path / "launch.out", "w")  # noqa: SIM115
    launch = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    status = [sys.executable, "-m", "cli.main", "status", "--run", str(run), "--swarm", "lab"]
    status += ["--tls", str(lab), "--json", "--timeout", "3"]

    def both_seen():
        if not (run / "endpoints.json").exists():
            return None
        r = subprocess.run(status, cwd=ROOT, capture_output=True, text=True)
        try:
            live = json.loads(r.stdout) if r.returncode == 0 else []
        except json.JSONDecodeError:
            return None
        return live if sorted(a["agent"] for a in live) == [1, 2] else None

    try:
        wait_for(both_seen, 150, "both agents seen by the TLS observer")
        eps = read_json(run / "endpoints.json")
        assert all(ep.startswith("tls/127.0.0.1:") for ep in eps.values())
        # they hear each other over TLS
        wait_for(
            lambda: all(
                (r := read_json(run / f"agent{k}" / "peers" / f"agent{3 - k}.json")) and r["hello"]
                for k in (1, 2)
            ),
            90,
            "each agent's hello at the other",
        )
        # the observer's certificate with a wrong password sees no agent (the daemons
        # check user/passwords: without it this observer would see both)
        bad = tmp_path / "bad-observer"
        bad.mkdir()
        for f in ("observer.json5", "swarm.json"):
            shutil.copy(lab / f, bad / f)
        (bad / "observer.usrpwd").write_text("observer:" + "x" * 32 + "\n")
        (bad / "observer.usrpwd").chmod(0o600)
        r = subprocess.run(
            status[:-5] + ["--tls", str(bad), "--json", "--timeout", "3"],
            cwd=ROOT, capture_output=True, text=True,
        )  # fmt: skip
        assert r.returncode == 0 and json.loads(r.stdout) == [], (r.stdout, r.stderr[-500:])
        # plain TCP is refused as an observer of a TLS swarm
        r = subprocess.run(
            status[:-5] + ["--connect", "tcp/127.0.0.1:1", "--tls", str(lab)],
            cwd=ROOT, capture_output=True, text=True,
        )  # fmt: skip
        assert r.returncode == 2 and "needs tls/ endpoints" in r.stderr
    finally:
        launch.terminate()
        try:
            launch.wait(timeout=60)
        finally:
            if launch.poll() is None:
                launch.kill()
            print((tmp_path / "launch.out").read_text())
