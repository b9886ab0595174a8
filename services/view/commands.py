"""`covfleet view`: the live Foxglove view of a lab. Light: the handler imports what it needs."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    from services.arguments import add_service_arguments

    p = subparsers.add_parser(
        "view", help="serve the lab live to Foxglove (WebSocket, 127.0.0.1:8765 by default)",
        description="Subscribe to covfleet/<lab>/** and serve it to Foxglove: the floor, cells, robots and "
                    "targets in 3D (/floor, /tf), the camera with its markers (/camera/*), H_a and H_r "
                    "(/coverage), and every covfleet channel as JSON. Open it in Foxglove with Open connection "
                    "-> Foxglove WebSocket, and load deploy/foxglove/covfleet-layout.json.")
    add_service_arguments(p)
    p.add_argument("--host", help="address to listen on (default: the lab file's view.host, 127.0.0.1); anything "
                                  "but loopback lets everyone on that network watch the lab (see docs/view.md)")
    p.add_argument("--port", type=int, help="TCP port (default: the lab file's view.port, 8765; 0 picks a free one)")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: until SIGTERM)")
    p.set_defaults(func=_view)


def _view(args: argparse.Namespace) -> int:
    from common.bus import BusError
    from common.errors import UsageError
    from services.service import load_lab_for, setup_logging
    from services.view.server import ViewError, serve

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    host = args.host or lab.view.host
    port = lab.view.port if args.port is None else args.port
    if not 0 <= port <= 65535:
        raise UsageError(f"--port {port}: must be 0-65535")
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds}: must be more than 0")
    try:
        return serve(lab, lab_path=args.config, host=host, port=port, duration=args.seconds)
    except ViewError as exc:
        raise UsageError(str(exc)) from None
    except BusError as exc:
        raise UsageError(f"no Zenoh router reachable at {', '.join(lab.network.connect)} ({exc}); start "
                         "`covfleet router` (or `covfleet up`) first") from None
