"""`massage router [--listen ENDPOINT] [--config FILE]`: the site router a clinic's robots meet at.

It is zenoh's own router (a session opened in mode ``router``), not a relay of ours: the
daemons (``[fleet] router`` set) connect to it as peers, and the CLI, ``massage watch``,
the recorder and the viewer connect to it as clients, so that one front desk reaches every
robot. It listens on ``--listen``, else ``[fleet] router``, else ``tcp/127.0.0.1:7446``, on
loopback unless ``[zenoh] allow_remote = true``; it connects nowhere and never scouts. Its
JSON5 (``[fleet] router_config``) carries TLS, the credentials and the per-robot access
control (config/zenoh/secure-router.json5). It prints ``router: listening on ENDPOINT``,
then ``router: ready``, and runs until SIGINT or SIGTERM. Exit codes: 0 stopped by SIGTERM,
130 by SIGINT, 2 bad config or endpoint, 3 the endpoint cannot be listened on.
"""

from __future__ import annotations

import argparse
import signal

import config
from app.errors import EXIT_INTERRUPTED, EXIT_OK
from app.signals import StopSignals


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "router",
        help="run the site router (zenoh router mode) that daemons and clients of several robots meet at",
        description="Run a zenoh router for a site of several robots: daemons with [fleet] router set connect to it, "
        "and so do the CLI, watch, the recorder and the viewer (docs/daemon.md, 'A site of several robots').",
    )
    p.add_argument("--config", metavar="FILE", help="config file overriding config/default.toml ([fleet], [zenoh])")
    p.add_argument("--listen", metavar="ENDPOINT",
                   help="where to listen, e.g. tcp/127.0.0.1:7446 (default: [fleet] router, else tcp/127.0.0.1:7446); "
                   "port 0 picks a free one")  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.net.session import open_router

    cfg = config.load(args.config)
    with StopSignals() as stop:
        session, endpoint = open_router(cfg, args.listen)
        try:
            print(f"router: listening on {endpoint}", flush=True)
            print(f"router: ready (zenoh id {session.zid()})", flush=True)
            stop.sleep_until_signalled()
        finally:
            session.close()
    print("router: stopped", flush=True)
    return EXIT_INTERRUPTED if stop.first == signal.SIGINT else EXIT_OK
