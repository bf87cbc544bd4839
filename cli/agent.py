"""Multi-agent commands: `mcnd start`, `mcnd launch`, `mcnd status`, `mcnd report`."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from cli.options import (
    CameraOpt,
    ConfigOpt,
    LayoutOpt,
    LoaderOptions,
    MaxFramesOpt,
    PresetOpt,
    ResizeOpt,
    RrdOpt,
    SetOpt,
    StrideOpt,
    ViewerAddrOpt,
    ViewerImagesOpt,
    ViewerOpt,
)

_NET = "Network"

TlsOpt = Annotated[
    Path | None,
    typer.Option(
        "--tls",
        metavar="DIR",
        help="Folder made by `mcnd certs`: mutual TLS and access control (tls/ endpoints);"
        " also zenoh user/password if it holds agent<K>.usrpwd and passwords.txt"
        " (`mcnd certs --passwords`).",
        rich_help_panel=_NET,
    ),
]


def _check_swarm(name: str) -> str:
    """A swarm name that is not a valid key chunk is a usage error (exit 2), not a traceback."""
    from protocol.errors import ProtocolError
    from protocol.keys import validate_swarm

    try:
        return validate_swarm(name)
    except ProtocolError as e:
        raise typer.BadParameter(str(e), param_hint="--swarm") from None


SwarmOpt = Annotated[
    str,
    typer.Option(
        "--swarm",
        help="Swarm name (key prefix mcnd/<swarm>/).",
        rich_help_panel=_NET,
        callback=_check_swarm,
    ),
]
BudgetOpt = Annotated[
    str | None,
    typer.Option(
        "--budget",
        metavar="RATE",
        help="Per-link send budget: 250kB/s, 1MB/s, 2Mbit/s, 100000 (bytes/s) or unlimited.",
        rich_help_panel=_NET,
    ),
]
BurstOpt = Annotated[
    str | None,
    typer.Option(
        "--burst",
        metavar="SIZE",
        help="Token-bucket burst: 64kB, 1MiB, 65536.",
        rich_help_panel=_NET,
    ),
]
LingerOpt = Annotated[
    float | None,
    typer.Option(
        "--linger", metavar="SECONDS", help="Keep serving this long after the sequence ends."
    ),
]
ZenohOpt = Annotated[
    Path | None,
    typer.Option(
        "--zenoh-config", metavar="FILE", help="Zenoh JSON5 config merged in.", rich_help_panel=_NET
    ),
]


def _logging() -> None:
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def start(
    agent: Annotated[int, typer.Option("--agent", help="This agent's id (1, 2, ...).")],
    data: Annotated[
        Path, typer.Option("--data", metavar="SEQ", help="This agent's sequence folder.")
    ],
    swarm: SwarmOpt = "default",
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            metavar="RUN",
            help="Run folder; this agent writes RUN/agent<K>/ (default runs/<swarm>).",
        ),
    ] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    listen: Annotated[
        list[str] | None,
        typer.Option(
            "--listen",
            metavar="EP",
            help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable).",
            rich_help_panel=_NET,
        ),
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option(
            "--connect",
            metavar="EP",
            help="Zenoh endpoint of a peer or router (repeatable).",
            rich_help_panel=_NET,
        ),
    ] = None,
    budget: BudgetOpt = None,
    burst: BurstOpt = None,
    linger: LingerOpt = None,
    zenoh_config: ZenohOpt = None,
    tls: TlsOpt = None,
    layout: LayoutOpt = None,
    stride: StrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    resize: ResizeOpt = None,
    camera: CameraOpt = None,
    viewer: ViewerOpt = None,
    viewer_addr: ViewerAddrOpt = None,
    rrd: RrdOpt = None,
    viewer_images: ViewerImagesOpt = 10,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue from RUN/agent<K>/resume/state.pt (after a crash or a stop): same"
            " command line plus --resume.",
        ),
    ] = False,
) -> None:
    """Run one agent daemon: SLAM on SEQ in its own frame (GT poses are never read), talking
    to its peers over zenoh under a budget; verified overlaps put agents in one global frame."""
    from mcnd.agent.daemon import run_agent
    from mcnd.config import load_config
    from mcnd.errors import InputError
    from mcnd.net.links import parse_rate, parse_size
    from mcnd.viz.rerun_view import check_view_flags

    cfg = load_config(preset, config, set_ or [])
    view = None
    if check_view_flags(viewer, rrd, viewer_addr, viewer_images):
        view = (rrd, viewer_addr, viewer_images)
    if agent < 0:
        raise InputError("--agent", "agent ids are non-negative integers")
    cfg.agent.agent_id = agent
    cfg.net.swarm = swarm
    if listen:
        cfg.net.listen = list(listen)
    if connect:
        cfg.net.connect = list(connect)
    if budget is not None:
        cfg.net.budget_Bps = parse_rate(budget, "--budget")
    if burst is not None:
        cfg.net.burst_bytes = parse_size(burst, "--burst")
    if linger is not None:
        if linger < 0:
            raise InputError("--linger", "must be >= 0 seconds")
        cfg.agent.linger_s = linger
    if zenoh_config is not None:
        cfg.net.zenoh_config = str(zenoh_config)
    if tls is not None:
        from mcnd.net.certs import agent_tls_config, swarm_usrpwd

        cfg.net.zenoh_config = str(agent_tls_config(tls, agent, cfg.net, zenoh_config))
        auth = swarm_usrpwd(tls, agent)
        if auth is not None:
            cfg.net.usrpwd_file, cfg.net.usrpwd_dictionary = map(str, auth)
    sequence = LoaderOptions(layout, stride, max_frames, resize, camera).open(data)
    _logging()
    run = out if out is not None else Path("runs") / swarm
    rc = run_agent(cfg, sequence, run / f"agent{agent}", view=view, resume=resume)
    sys.exit(rc)  # typer.Exit would be swallowed with standalone_mode=False (cli/main.py)


def _agent_sets(items: list[str], agents: int) -> dict[int, list[str]]:
    """--set-agent K:SECTION.KEY=VALUE items -> {K: [SECTION.KEY=VALUE, ...]}."""
    from mcnd.errors import InputError

    out: dict[int, list[str]] = {}
    for it in items:
        k, sep, kv = it.partition(":")
        if not sep or not k.strip().isdigit() or not 1 <= int(k) <= agents:
            raise InputError("--set-agent", f"{it!r}: want K:SECTION.KEY=VALUE, K in 1..{agents}")
        out.setdefault(int(k), []).append(kv)
    return out


def launch(
    agents: Annotated[int, typer.Option("--agents", help="Number of agents (daemons).")],
    data: Annotated[
        Path,
        typer.Option("--data", metavar="DIR", help="Folder with agent1/ .. agentN/ sequences."),
    ],
    budget: BudgetOpt = None,
    burst: BurstOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", metavar="RUN", help="Run folder (default runs/launch).")
    ] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    set_agent: Annotated[
        list[str] | None,
        typer.Option(
            "--set-agent",
            metavar="K:SECTION.KEY=VALUE",
            help="Override one config key of agent K only (repeatable, after --set), "
            "e.g. 2:fusion.global_mesh=false.",
            rich_help_panel="Configuration",
        ),
    ] = None,
    linger: LingerOpt = None,
    swarm: SwarmOpt = "default",
    zenoh_config: ZenohOpt = None,
    tls: TlsOpt = None,
    layout: LayoutOpt = None,
    stride: StrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    resize: ResizeOpt = None,
    viewer: ViewerOpt = None,
    viewer_addr: ViewerAddrOpt = None,
    rrd: Annotated[
        bool,
        typer.Option(
            "--rrd",
            help="Each agent saves its live view as RUN/agent<k>/view.rrd "
            "(`rerun RUN/agent*/view.rrd` opens them as one recording).",
            rich_help_panel="Live view",
        ),
    ] = False,
    viewer_images: ViewerImagesOpt = 10,
) -> None:
    """Start N daemons on this machine on loopback, follow them, print per-link totals."""
    from mcnd.agent.launch import launch_agents
    from mcnd.config import load_config
    from mcnd.eval.linkreport import build_report, format_totals
    from mcnd.net.links import parse_rate, parse_size
    from mcnd.viz.rerun_view import check_view_flags

    load_config(preset, config, set_ or [])  # bad config fails here, not in N daemons
    own_sets = _agent_sets(set_agent or [], agents)
    for kvs in own_sets.values():
        load_config(preset, config, (set_ or []) + kvs)
    check_view_flags(viewer, Path("x.rrd") if rrd else None, viewer_addr, viewer_images)
    args: list[str] = ["--swarm", swarm]
    if viewer is not None:
        args += ["--viewer", viewer, "--viewer-images", str(viewer_images)]
        if viewer_addr is not None:
            args += ["--viewer-addr", viewer_addr]
    elif rrd:
        args += ["--viewer-images", str(viewer_images)]
    if budget is not None:
        parse_rate(budget, "--budget")
        args += ["--budget", budget]
    if burst is not None:
        parse_size(burst, "--burst")
        args += ["--burst", burst]
    if preset is not None:
        args += ["--preset", preset]
    if config is not None:
        args += ["--config", str(config.resolve())]
    for s in set_ or []:
        args += ["--set", s]
    if linger is not None:
        args += ["--linger", str(linger)]
    if zenoh_config is not None:
        args += ["--zenoh-config", str(zenoh_config.resolve())]
    if tls is not None:  # every daemon on tls/ endpoints with its own certificate
        from mcnd.errors import InputError
        from mcnd.net.certs import check_tls_swarm

        if zenoh_config is not None:
            raise InputError("--tls", "give --tls or --zenoh-config, not both")
        for k in range(1, agents + 1):
            if not (tls / f"agent{k}.json5").is_file():
                raise InputError(tls / f"agent{k}.json5", f"no TLS config for agent {k}")
        check_tls_swarm(tls, swarm)
        args += ["--tls", str(tls.resolve())]
    if layout is not None:
        args += ["--layout", layout]
    if stride != 1:
        args += ["--stride", str(stride)]
    if max_frames is not None:
        args += ["--max-frames", str(max_frames)]
    if resize is not None:
        args += ["--resize", resize]
    run = out if out is not None else Path("runs") / "launch"

    def per_agent(k: int) -> list[str]:
        extra = [a for kv in own_sets.get(k, []) for a in ("--set", kv)]
        if rrd and viewer is None:
            extra += ["--rrd", str(run / f"agent{k}" / "view.rrd")]
        return extra

    scheme = "tls" if tls is not None else "tcp"
    res = launch_agents(agents, data, run, args, per_agent_args=per_agent, scheme=scheme)
    print()
    try:
        print(format_totals(build_report(run)))
    except Exception as e:  # a run where every daemon died early has no links.json
        print(f"no link report: {e}")
    died = {k: rc for k, rc in res.exit_codes.items() if rc != 0}
    if died:
        print(
            "daemons that failed: " + ", ".join(f"agent {k} (exit {rc})" for k, rc in died.items())
        )
    sys.exit(0 if not died else 1)


def status(
    swarm: SwarmOpt = "default",
    connect: Annotated[
        list[str] | None,
        typer.Option(
            "--connect",
            metavar="EP",
            help="Endpoint of an agent or router (repeatable).",
            rich_help_panel=_NET,
        ),
    ] = None,
    run: Annotated[
        Path | None,
        typer.Option(
            "--run",
            metavar="RUN",
            help="Connect to the agents of a `mcnd launch` run (RUN/endpoints.json).",
        ),
    ] = None,
    scout: Annotated[
        bool | None,
        typer.Option(
            "--scout/--no-scout",
            help="Multicast scouting (default: on unless endpoints are given).",
            rich_help_panel=_NET,
        ),
    ] = None,
    timeout: Annotated[float, typer.Option("--timeout", help="Seconds to wait for stats.")] = 3.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    zenoh_config: ZenohOpt = None,
    tls: Annotated[
        Path | None,
        typer.Option(
            "--tls",
            metavar="DIR",
            help="Folder made by `mcnd certs`: join a TLS swarm as its observer (listens only;"
            " with observer.usrpwd if the folder has passwords).",
            rich_help_panel=_NET,
        ),
    ] = None,
    watch: Annotated[
        bool,
        typer.Option("--watch", help="Refresh a table of the live agents until interrupted."),
    ] = False,
    interval: Annotated[
        float, typer.Option("--interval", help="Seconds between refreshes (--watch).")
    ] = 2.0,
    count: Annotated[
        int, typer.Option("--count", help="Stop after N refreshes (--watch; 0: never).")
    ] = 0,
) -> None:
    """Live agents of a swarm (liveliness) and their current link stats."""
    from mcnd.agent.launch import swarm_status
    from mcnd.errors import InputError
    from mcnd.net.links import format_bytes
    from mcnd.net.session import open_session

    eps = list(connect or [])
    if run is not None:
        f = run / "endpoints.json"
        try:
            eps += list(json.loads(f.read_text()).values())
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f, f"cannot read endpoints: {e}") from None
    if watch and (interval <= 0 or count < 0):
        raise InputError("--interval/--count", "need --interval > 0 and --count >= 0")
    if watch and as_json:
        raise InputError("--watch", "prints a table; drop --json")
    listen = ["tcp/127.0.0.1:0"] if eps else None
    if tls is not None:
        from mcnd.net.certs import observer_tls_config, swarm_usrpwd

        if zenoh_config is not None:
            raise InputError("--tls", "give --tls or --zenoh-config, not both")
        zenoh_config = observer_tls_config(tls, swarm, eps)
        listen = None  # it dials the agents; nothing to open
        usrpwd = (swarm_usrpwd(tls, None) or (None,))[0]
    else:
        usrpwd = None
    with open_session(
        connect=eps,
        listen=listen,
        multicast_scouting=(not eps) if scout is None else scout,
        config_file=zenoh_config,
        usrpwd_file=usrpwd,
    ) as t:
        if watch:
            _watch(t, swarm, timeout, interval, count)
            return
        live = swarm_status(t, swarm, timeout)
    if as_json:
        out = []
        for a in live:
            s = a.stats
            out.append(
                {
                    "agent": a.agent,
                    "t_s": getattr(s, "t_s", None),
                    "links": [
                        {
                            "peer": l.peer,
                            "budget_Bps": l.budget_Bps,
                            "sent_bytes": l.sent_bytes,
                            "recv_bytes": l.recv_bytes,
                            "deferred_bytes": l.deferred_bytes,
                            "channels": {
                                c.channel: {k: v for k, v in vars(c).items() if k != "channel"}
                                for c in l.channels
                            },
                        }
                        for l in (s.links if s is not None else [])
                    ],
                }
            )
        print(json.dumps(out, indent=1))
        return
    if not live:
        print(f"no live agents in swarm {swarm!r} (within {timeout:g} s)")
        sys.exit(1)
    for a in live:
        s = a.stats
        if s is None:
            print(f"agent {a.agent}: alive, no stats yet")
            continue
        print(f"agent {a.agent}: alive, up {s.t_s:.1f} s")
        for l in s.links:
            per = ", ".join(
                f"{c.channel} {format_bytes(c.sent_bytes)}" for c in l.channels if c.sent_bytes
            )
            print(
                f"  -> {l.peer}: sent {format_bytes(l.sent_bytes)} recv {format_bytes(l.recv_bytes)}"
                f" deferred {format_bytes(l.deferred_bytes)} budget {format_bytes(l.budget_Bps)}/s"
                + (f"  ({per})" if per else "")
            )


def report(
    run: Annotated[
        Path, typer.Argument(metavar="RUN", help="Run folder (RUN/agent<k>/links.json).")
    ],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip the plots.")] = False,
    html: Annotated[
        bool,
        typer.Option("--html", help="Also write RUN/report.html: one self-contained page."),
    ] = False,
    gt: Annotated[
        Path | None,
        typer.Option(
            "--gt",
            metavar="SCENE",
            help="Ground truth for the page: SCENE/agent<k>/ (traj.txt or groundtruth.txt).",
        ),
    ] = None,
) -> None:
    """Per-link tables (bytes by channel, average and peak rate vs budget, deferred) and plots."""
    from mcnd.errors import InputError
    from mcnd.eval.linkreport import build_report, format_tables, write_plots
    from mcnd.net.links import write_json_atomic

    if gt is not None and not html:
        raise InputError("--gt", "only used with --html")
    if html:
        from mcnd.eval.htmlreport import write_html

        page = write_html(run, gt)
    rep = build_report(run)
    write_json_atomic(run / "link_report.json", rep.to_json())
    plots = [] if no_plots else write_plots(rep, run / "plots")
    if as_json:
        print(json.dumps(rep.to_json(), indent=1))
        return
    print(format_tables(rep))
    if plots:
        print(f"\nplots: {', '.join(str(p) for p in plots)}")
    if html:
        print(f"page: {page}")


def _watch(t, swarm: str, timeout: float, interval: float, count: int) -> None:
    """Refresh the status table every `interval` s (count times, or until Ctrl-C)."""
    import time

    from mcnd.agent.launch import swarm_status
    from mcnd.agent.watch import Watch, render

    w, n = Watch(), 0
    clear = sys.stdout.isatty()
    try:
        while count == 0 or n < count:
            t0 = time.monotonic()
            text = render(w.rows(swarm_status(t, swarm, timeout)), swarm, time.strftime("%H:%M:%S"))
            print(("\x1b[2J\x1b[H" if clear else "") + text, flush=True)
            n += 1
            if count and n >= count:
                break
            time.sleep(max(0.0, interval - (time.monotonic() - t0)))
    except KeyboardInterrupt:
        pass


def register(app: typer.Typer) -> None:
    app.command()(start)
    app.command()(launch)
    app.command()(status)
    app.command()(report)
