"""`covfleet router`: a Zenoh router as a thin Python process (zenohd is not installable here).

It listens on the lab's `network.router_listen` endpoints (or --listen), multicast scouting
and gossip off, declares its liveliness token and status queryable like every service, and
runs until SIGTERM/SIGINT. Its Zenoh runtime threads are a router's own (common/bus.py
ROUTER_RUNTIME: the sockets' reactor on tx's thread). Before any client connects it declares
each robot's pose key, so that a pose goes to the robot's own bridge first and to the recorder
last (declare_pose_route_order). When it is ready it prints one
line to stdout: `covfleet router: listening on <endpoints>` (scripts and tests wait for it).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from common.files.lab import LabConfig
from common.wire.keys import all_robots_key, pose_key
from services.service import Service

if TYPE_CHECKING:
    import zenoh


def run_router(lab: LabConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
               instance: str = "main", duration: float | None = None) -> int:
    """Route the lab's traffic until stopped (or for `duration` s); returns an exit status."""
    endpoints = list(listen if listen else lab.network.router_listen)
    config = {"listen": endpoints, "connect": list(connect or []), "lease_ms": lab.network.lease_ms}
    with Service("router", instance, lab, mode="router", listen=endpoints, connect=connect,
                 config=config, open_retry=0.0) as svc:
        order = declare_pose_route_order(svc.bus.session, lab)
        print(f"covfleet router: listening on {' '.join(endpoints)} (lab {lab.name})", flush=True)
        svc.wait(duration)
        del order
    return 0


def declare_pose_route_order(session: zenoh.Session, lab: LabConfig) -> list[zenoh.KeyExpr]:
    """Declare each robot's pose key, then the wildcard over them, in the router's own tables before
    any client connects (returns the key expressions: keep them while routing).

    Zenoh routes a sample to the subscribers of the resources matching its key in the order of that
    resource's match list, face by face within each (dispatcher/resource.rs get_matches, then
    match_resource: the resources that exist when it is made, by address, then each later one
    appended). A pose key made first is its own match list's head, and a resource declared after it
    goes behind: robot/<id>/pose (the robot's own bridge), robot/*/pose (the other bridges, the
    planner), then the recorder's covfleet/<lab>/** and any later subscriber. Without this the
    recorder, which starts first, was written each pose before any bridge."""
    return [session.declare_keyexpr(key) for key in
            [pose_key(lab.name, r.id) for r in lab.robots] + [all_robots_key(lab.name, "pose")]]
