#!/usr/bin/env python3
"""A zenoh router in Python (no zenohd package is needed): routes between mcnd agents.

    python deployments/lan/router.py                       # tcp/0.0.0.0:7447
    python deployments/lan/router.py --listen tcp/10.0.0.5:7447
    python deployments/lan/router.py --config deployments/lan/router.json5

Runs until SIGINT/SIGTERM. Agents connect with `--connect tcp/HOST:7447`
(or agent-via-router.json5).
"""

from __future__ import annotations

import argparse
import signal
import threading

from mcnd.net.session import open_session


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--listen", action="append", help="endpoint (repeatable); default tcp/0.0.0.0:7447"
    )
    ap.add_argument("--config", help="zenoh JSON5 config file")
    args = ap.parse_args()
    listen = args.listen or (None if args.config else ["tcp/0.0.0.0:7447"])
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    with open_session(mode="router", listen=listen, config_file=args.config) as t:
        print(
            f"zenoh router {t.zid} listening on {listen or 'the config file endpoints'}", flush=True
        )
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
