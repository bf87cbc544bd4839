"""`mcnd certs`: a swarm CA, one certificate per agent and each agent's zenoh TLS config."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def certs(
    out: Annotated[Path, typer.Argument(metavar="OUT", help="Folder to write (new or empty).")],
    swarm: Annotated[str, typer.Option("--swarm", help="Swarm name (key prefix mcnd/<swarm>/).")],
    agents: Annotated[int, typer.Option("--agents", help="Agents 1..N get a certificate.")],
    days: Annotated[int, typer.Option("--days", help="Validity of the certificates.")] = 365,
    passwords: Annotated[
        bool,
        typer.Option(
            "--passwords",
            help="Also zenoh user/password authentication: OUT/passwords.txt (the dictionary"
            " every agent checks peers against) and OUT/agent<K>.usrpwd, OUT/observer.usrpwd"
            " (each one's user:password), all mode 600; `--tls OUT` uses them.",
        ),
    ] = False,
) -> None:
    """Make OUT/ca.pem (+ ca.key, keep it safe), OUT/agent<K>.pem/.key and OUT/agent<K>.json5,
    OUT/observer.json5 (for `mcnd status --tls OUT`: listens, never speaks), OUT/swarm.json.

    Start agent K with `mcnd start --tls OUT --listen tls/HOST:PORT --connect tls/PEER:PORT`
    (or `--zenoh-config OUT/agent<K>.json5`): mutual TLS against the swarm CA, and an
    access control that lets agent K speak only under mcnd/<swarm>/<K>/. With --passwords,
    each session also presents its user:password and accepts only those in passwords.txt
    (robot K needs agent<K>.json5, agent<K>.usrpwd and passwords.txt).
    """
    from mcnd.net.certs import make_swarm_certs

    res = make_swarm_certs(out, swarm, agents, days, passwords)
    print(
        f"{out}: swarm CA {res.ca.name} and agents {res.agents[0]}..{res.agents[-1]}"
        f" (agent<K>.pem, agent<K>.key, agent<K>.json5), observer.json5"
        + (", passwords.txt and agent<K>.usrpwd, observer.usrpwd" if passwords else "")
        + "; keep ca.key off the agents"
    )


def register(app: typer.Typer) -> None:
    app.command()(certs)
