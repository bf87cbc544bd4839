"""Authenticated swarms: a swarm CA, one certificate per agent, a zenoh config per agent.

`make_swarm_certs(out, swarm, agents)` writes into `out`:

- `ca.pem`, `ca.key`: the swarm's certificate authority (EC P-256, self-signed;
  keep `ca.key` off the robots: it only signs new agents);
- `agent<K>.pem`, `agent<K>.key`: agent K's certificate (CN
  `mcnd-<swarm>-agent<K>`, for TLS server and client use) signed by the CA;
- `observer.pem`, `observer.key`, `observer.json5`: the same for an observer
  (`mcnd status --tls OUT`): it may listen and ask on the whole swarm and
  speak nowhere (CN `mcnd-<swarm>-observer`);
- `swarm.json`: the swarm name and the agent ids, so a daemon started with
  another `--swarm` fails with one line instead of being denied everything;
- with `passwords`: `passwords.txt`, zenoh's user/password dictionary (one
  `user:password` a line: `agent<K>` and `observer`, random passwords) and
  `agent<K>.usrpwd`, `observer.usrpwd`: each one's own `user:password`
  (all mode 600). `mcnd start --tls OUT` then also authenticates with zenoh's
  user/password scheme (`transport.auth.usrpwd`): agent K presents its
  credentials and accepts only sessions whose credentials are in the
  dictionary (so a robot holds the dictionary: every agent's password); the
  observer presents its own and holds no dictionary (it accepts nothing);
- `agent<K>.json5`: a zenoh config for agent K, self-contained (certificates
  and key inline, base64) so it can be copied to the robot alone: TLS with
  mutual authentication against the swarm CA, and an access-control policy
  under which what arrives from agent K (put, reply, queryable, liveliness
  token) must lie under its own prefix `mcnd/<swarm>/<K>/**` (its
  `to/<dst>` keys, its weights queryable, its stats, its alive token),
  while subscribing and querying are allowed on the whole swarm; anything
  else, and anything from a peer without a certificate of the swarm, is
  denied (zenoh checks its ingress; every agent holds the same rules).

The certificates are made with the `openssl` command (OpenSSL 1.1.1 or 3.x).
Use the config with `--zenoh-config OUT/agent<K>.json5` and `tls/` endpoints
(`--listen tls/0.0.0.0:7447 --connect tls/<peer>:7447`); see `tls_config`.
"""

from __future__ import annotations

import base64
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mcnd.errors import InputError
from protocol import keys
from protocol.errors import ProtocolError

if TYPE_CHECKING:
    from mcnd.config import NetConfig

#: Every zenoh ACL message kind (zenoh 1.x).
ACL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
#: What any agent may do on the whole swarm's keys: listen and ask.
READ_MESSAGES = (
    "declare_subscriber",
    "query",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
#: What agent K may do only under its own prefix: speak (checked where it arrives).
WRITE_MESSAGES = ("put", "delete", "reply", "declare_queryable", "liveliness_token")
#: zenoh's user/password dictionary in a `mcnd certs --passwords` folder.
PASSWORDS = "passwords.txt"


def common_name(swarm: str, agent: int | None) -> str:
    """The certificate's CN: agent K's, or the observer's (agent None)."""
    return f"mcnd-{swarm}-observer" if agent is None else f"mcnd-{swarm}-agent{agent}"


def _name(agent: int | None) -> str:
    """File stem of agent K's files (agent<K>), or the observer's (agent None)."""
    return "observer" if agent is None else f"agent{agent}"


@dataclass(frozen=True)
class SwarmCerts:
    """Paths written by make_swarm_certs."""

    out: Path
    swarm: str
    agents: tuple[int, ...]
    passwords: bool = False

    def credentials(self, agent: int | None) -> Path:
        """agent K's (or the observer's) user:password file (with passwords)."""
        return self.out / f"{_name(agent)}.usrpwd"

    @property
    def dictionary(self) -> Path:
        return self.out / PASSWORDS

    @property
    def ca(self) -> Path:
        return self.out / "ca.pem"

    def cert(self, agent: int) -> Path:
        return self.out / f"agent{agent}.pem"

    def key(self, agent: int) -> Path:
        return self.out / f"agent{agent}.key"

    def config(self, agent: int) -> Path:
        return self.out / f"agent{agent}.json5"

    @property
    def observer_config(self) -> Path:
        return self.out / "observer.json5"


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise InputError("openssl", "the openssl command is needed to make certificates")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["failed"])[-1]
        raise InputError("openssl", f"{args[0]}: {last}")


def _new_key(path: Path, cwd: Path) -> None:
    _openssl(
        "genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path),
        cwd=cwd,
    )  # fmt: skip
    os.chmod(path, 0o600)


def _write_private(path: Path, text: str) -> None:
    """A new file only its owner may read (mode 600 from the start)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def make_swarm_certs(
    out: str | Path,
    swarm: str,
    agents: int | list[int],
    days: int = 365,
    passwords: bool = False,
) -> SwarmCerts:
    """The swarm CA, agent certificates 1..N (or the given ids) and per-agent zenoh configs;
    with `passwords`, zenoh user/password credentials too (see the module doc)."""
    try:
        keys.validate_swarm(swarm)
        ids = list(range(1, agents + 1)) if isinstance(agents, int) else list(agents)
        if not ids:
            raise ProtocolError("need at least one agent")
        for a in ids:
            keys.validate_agent(a)
    except ProtocolError as e:
        raise InputError("--swarm/--agents", str(e)) from None
    if days < 1:
        raise InputError("--days", f"must be >= 1, got {days}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "output exists and is not an empty folder")
    out.mkdir(parents=True, exist_ok=True)
    res = SwarmCerts(out, swarm, tuple(ids), passwords)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        _new_key(out / "ca.key", t)
        _openssl(
            "req", "-x509", "-new", "-key", str(out / "ca.key"), "-sha256", "-days", str(days),
            "-subj", f"/CN=mcnd-{swarm}-ca",
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign",
            "-out", str(res.ca),
            cwd=t,
        )  # fmt: skip
        names = [(f"agent{a}", common_name(swarm, a)) for a in ids]
        for name, cn in names + [("observer", common_name(swarm, None))]:
            key = out / f"{name}.key"
            _new_key(key, t)
            ext = t / f"{name}.ext"
            ext.write_text(
                "basicConstraints=critical,CA:FALSE\n"
                "keyUsage=critical,digitalSignature\n"
                "extendedKeyUsage=serverAuth,clientAuth\n"
                f"subjectAltName=DNS:{cn},DNS:localhost,IP:127.0.0.1\n"
            )
            csr = t / f"{name}.csr"
            _openssl("req", "-new", "-key", str(key), "-subj", f"/CN={cn}", "-out", str(csr), cwd=t)
            _openssl(
                "x509", "-req", "-in", str(csr), "-CA", str(res.ca), "-CAkey", str(out / "ca.key"),
                "-CAcreateserial", "-CAserial", str(t / "ca.srl"), "-days", str(days), "-sha256",
                "-extfile", str(ext), "-out", str(out / f"{name}.pem"),
                cwd=t,
            )  # fmt: skip
    for name in [f"agent{a}" for a in ids] + ["observer"]:
        doc = tls_config(res.ca, out / f"{name}.pem", out / f"{name}.key", swarm, ids)
        cfg = out / f"{name}.json5"
        cfg.write_text(json.dumps(doc, indent=1) + "\n")
        os.chmod(cfg, 0o600)  # it holds the private key
    (out / "swarm.json").write_text(json.dumps({"swarm": swarm, "agents": ids}) + "\n")
    if passwords:
        lines = []
        for a in [*ids, None]:
            line = f"{_name(a)}:{secrets.token_urlsafe(24)}\n"  # [A-Za-z0-9_-]: no ':'
            _write_private(res.credentials(a), line)
            lines.append(line)
        _write_private(res.dictionary, "".join(lines))
    return res


def swarm_usrpwd(folder: str | Path, agent: int | None) -> tuple[Path, Path | None] | None:
    """(credentials file, dictionary file) of agent K (observer: agent None, no dictionary)
    in a `mcnd certs --passwords` folder; None where the folder has no passwords.

    An agent's credentials without the dictionary (it could accept no peer), or the
    dictionary without the agent's credentials (it could reach no peer), is an error."""
    folder = Path(folder)
    cred, dic = folder / f"{_name(agent)}.usrpwd", folder / PASSWORDS
    if not cred.is_file():
        if agent is not None and dic.is_file():
            raise InputError(cred, f"{PASSWORDS} is here but not agent {agent}'s credentials")
        return None
    if agent is None:
        return cred, None
    if not dic.is_file():
        raise InputError(dic, f"agent {agent} has credentials but the folder no {PASSWORDS}")
    return cred, dic


def _b64(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode()


def tls_config(
    ca: Path, cert: Path, key: Path, swarm: str, agents: list[int] | tuple[int, ...]
) -> dict:
    """A zenoh config (as a dict) for mutual TLS against `ca` and the swarm's access control.

    Names are not verified on connect (robots' addresses are not known when
    certificates are made): a peer is who its certificate, signed by the
    swarm CA, says it is, and the access control keys off its common name.
    """
    prefix = f"mcnd/{swarm}"
    rules = [
        {
            "id": "read-swarm",
            "messages": list(READ_MESSAGES),
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        }
    ]
    subjects, policies = [], []
    # what this agent sends, to anyone (each receiver checks its own ingress)
    rules.append(
        {
            "id": "send",
            "messages": list(WRITE_MESSAGES),
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        }
    )
    for a in agents:
        rules.append(
            {
                "id": f"write-own-{a}",
                "messages": list(WRITE_MESSAGES),
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{prefix}/{a}/**"],
            }
        )
        subjects.append({"id": f"agent{a}", "cert_common_names": [common_name(swarm, a)]})
        policies.append(
            {"rules": ["read-swarm", "send", f"write-own-{a}"], "subjects": [f"agent{a}"]}
        )
    # the observer (mcnd status): listens and asks; no ingress rule lets it speak (what
    # an agent sends it passes by "send", the agent's egress)
    subjects.append({"id": "observer", "cert_common_names": [common_name(swarm, None)]})
    policies.append({"rules": ["read-swarm", "send"], "subjects": ["observer"]})
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate_base64": _b64(ca),
                    "listen_private_key_base64": _b64(key),
                    "listen_certificate_base64": _b64(cert),
                    "connect_private_key_base64": _b64(key),
                    "connect_certificate_base64": _b64(cert),
                    "enable_mtls": True,
                    "verify_name_on_connect": False,
                }
            }
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }


def agent_tls_config(
    folder: str | Path, agent: int, net: NetConfig, other_config: str | Path | None = None
) -> Path:
    """The zenoh config of `agent` in a `mcnd certs` folder, after checking the endpoints.

    A TLS swarm speaks only `tls/` endpoints (a tcp/ one would be an open
    door, and could not reach the others anyway); `--tls` replaces
    `--zenoh-config`, so both at once is an error.
    """
    folder = Path(folder)
    cfg = folder / f"agent{agent}.json5"
    if not cfg.is_file():
        raise InputError(cfg, f"no TLS config for agent {agent} (made by `mcnd certs`?)")
    if other_config is not None:
        raise InputError("--tls", "give --tls or --zenoh-config, not both")
    check_tls_endpoints(list(net.listen) + list(net.connect))
    check_tls_swarm(folder, net.swarm)
    return cfg


def observer_tls_config(folder: str | Path, swarm: str, endpoints: list[str]) -> Path:
    """The observer's zenoh config in a `mcnd certs` folder (`mcnd status --tls`)."""
    cfg = Path(folder) / "observer.json5"
    if not cfg.is_file():
        raise InputError(cfg, "no observer TLS config (made by `mcnd certs`?)")
    check_tls_endpoints(endpoints)
    check_tls_swarm(folder, swarm)
    return cfg


def check_tls_endpoints(endpoints: list[str]) -> None:
    """A TLS swarm speaks only `tls/` endpoints (a tcp/ one would be an open door, and
    could not reach the others anyway)."""
    plain = [ep for ep in endpoints if not ep.startswith("tls/")]
    if plain or not endpoints:
        raise InputError(
            "--listen/--connect", f"a TLS swarm needs tls/ endpoints, got {plain or 'none'}"
        )


def check_tls_swarm(folder: str | Path, swarm: str) -> None:
    """The certificates' swarm (swarm.json) is the one asked for: under another name
    the access control would deny every message without a word."""
    f = Path(folder) / "swarm.json"
    if not f.is_file():
        return  # a folder from before swarm.json: the access control still holds
    try:
        made = json.loads(f.read_text())["swarm"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f, f"cannot read the swarm name: {e}") from None
    if made != swarm:
        raise InputError(
            "--swarm", f"the certificates in {folder} are for swarm {made!r}, not {swarm!r}"
        )
