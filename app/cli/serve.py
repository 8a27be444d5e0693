"""``ellipsafe serve``: the browser demo, the live planner on a viser server (:mod:`app.web`)."""

from __future__ import annotations

import argparse
import socket

import planner
from app.cli.argtypes import add_prediction_argument, port
from planner.exceptions import EllipsafeError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``serve`` sub-command to the ``ellipsafe`` parser."""
    p = sub.add_parser("serve", help="browser demo: the live planner on a viser server")
    p.add_argument(
        "--scenario", default="two_link_hrc", help="scenario to start with (default two_link_hrc)"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)",
    )
    p.add_argument("--port", type=port, default=8080, help="port (default 8080; 0: any free port)")
    p.add_argument(
        "--no-loop",
        dest="loop",
        action="store_false",
        help="do not start the run again after the goal (the Loop checkbox starts off)",
    )
    add_prediction_argument(p, note="; the Prediction dropdown switches it")
    p.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    """Check the scenario and the address, then serve until interrupted."""
    from app.web.server import serve

    planner.load_scenario(args.scenario)  # a bad name fails here, with one line
    check_bind(args.host, args.port)  # viser would retry other ports forever
    serve(args.scenario, host=args.host, port=args.port, loop=args.loop, prediction=args.prediction)
    return 0


def check_bind(host: str, port: int) -> None:
    """Fail with one line when the address cannot be listened on."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        family, kind, proto, _, address = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(address)
    except OSError as exc:
        raise EllipsafeError(f"--host {host} --port {port}: cannot listen there ({exc})") from None
