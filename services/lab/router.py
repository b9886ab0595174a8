"""`covfleet router`: a Zenoh router as a thin Python process (zenohd is not installable here).

It listens on the lab's `network.router_listen` endpoints (or --listen), multicast scouting
and gossip off, declares its liveliness token and status queryable like every service, and
runs until SIGTERM/SIGINT. Its Zenoh runtime threads are a router's own (common/bus.py
ROUTER_RUNTIME: the sockets' reactor on tx's thread). When it is ready it prints one
line to stdout: `covfleet router: listening on <endpoints>` (scripts and tests wait for it).
"""
from __future__ import annotations


from common.files.lab import LabConfig
from services.service import Service


def run_router(lab: LabConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
               instance: str = "main", duration: float | None = None) -> int:
    """Route the lab's traffic until stopped (or for `duration` s); returns an exit status."""
    endpoints = list(listen if listen else lab.network.router_listen)
    config = {"listen": endpoints, "connect": list(connect or []), "lease_ms": lab.network.lease_ms}
    with Service("router", instance, lab, mode="router", listen=endpoints, connect=connect,
                 config=config, open_retry=0.0) as svc:
        print(f"covfleet router: listening on {' '.join(endpoints)} (lab {lab.name})", flush=True)
        svc.wait(duration)
    return 0
