"""`covfleet acl`: the router's Zenoh configuration (mutual TLS + access control) from the lab file.

Roles are certificate common names (`covfleet certs` issues them): router, planner, tracker,
recorder, operator, bridge-<robot id> for every robot of the lab file, and sim only when asked
(the loopback lab; a real lab has no simulator). What each may do, seen from the router
("ingress" = what a role sends to the router, "egress" = what the router forwards to it):

- every role of the lab may subscribe to (and receive) everything of the lab, learn every
  declaration, see liveliness, declare its own liveliness token and status queryable;
- publishing is per role: the planner targets and cells, the tracker poses and camera data,
  each bridge only its own robot's cmd and state, the operator the e-stop (+ trials and
  teleop: OPERATOR_PUBLISHES), the simulator its truth; only the operator queries the
  services' status (everyone may query the router's: `covfleet doctor`'s clock offset);
- a certificate of the lab's CA with any other CN connects but can do nothing (default deny);
  a session without one never connects (enable_mtls).

Adding a robot is one [[robots]] entry: re-run `covfleet acl` and `covfleet certs`, restart the router.
"""
from __future__ import annotations

import json
from typing import Any

from common.wire.keys import check_id
from common.files.lab import LabConfig

# Key expressions below are relative to covfleet/<lab>/ (common/keys.py's layout).
PLANNER_PUBLISHES = ("robot/*/target", "planner/cells", "trial/event", "trial/summary")
# tracker/**: camera frames, detections and calibration data of the tracker (view, issue 13)
TRACKER_PUBLISHES = ("robot/*/pose", "tracker/**")
# The operator's console: the e-stop, teleop (covfleet teleop), and trial requests to the
# planner's queryable (covfleet trial start|stop|home, docs/lab-sessions.md)
OPERATOR_PUBLISHES = ("fleet/estop", "robot/*/teleop")
OPERATOR_QUERIES = ("svc/**", "trial/control")
SIM_PUBLISHES = ("sim/truth",)
BRIDGE_PUBLISHES = ("robot/{robot}/cmd", "robot/{robot}/state")

SERVICE_ROLES = ("router", "planner", "tracker", "recorder", "operator")


def bridge_role(robot_id: str) -> str:
    """Certificate CN of a robot's bridge: `bridge-<id>`."""
    return f"bridge-{check_id(robot_id, 'robot id')}"


def lab_roles(lab: LabConfig, *, sim: bool = False) -> list[str]:
    """Every certificate role of this lab: the services, one bridge per robot, sim if asked."""
    return [*SERVICE_ROLES, *(bridge_role(r.id) for r in lab.robots), *(("sim",) if sim else ())]


def _service_of(role: str) -> tuple[str, str]:
    """(service, instance pattern) of the liveliness token and status queryable a role declares."""
    if role.startswith("bridge-"):
        return "bridge", role.removeprefix("bridge-")
    return role, "*"


def router_config(lab: LabConfig, *, sim: bool = False) -> dict[str, Any]:
    """The router's Zenoh JSON5 document (as a dict): scouting off, mutual TLS, access control.

    The lab file's [network] section still gives mode, endpoints, lease and the router's own
    certificate (covfleet sets those itself); this is its `network.router_config_file`."""
    prefix = f"covfleet/{check_id(lab.name, 'lab name')}"

    def keys(*rel: str) -> list[str]:
        return [f"{prefix}/{r}" if r else prefix for r in rel]

    roles = lab_roles(lab, sim=sim)
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> str:
        rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
                      "key_exprs": key_exprs})
        return rule_id

    # -- what every role of the lab may do: subscribe to anything, learn who is there ------------
    common = [
        rule("subscribe_all", "ingress", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
             keys("**")),
        rule("receive_all", "egress", ["put", "delete"], keys("**")),
        rule("learn_declarations", "egress",
             ["declare_subscriber", "declare_queryable", "liveliness_token", "declare_liveliness_subscriber"],
             keys("**")),
        rule("replies_reach_askers", "egress", ["reply"], keys("**")),  # liveliness and status replies
        rule("status_queries_reach_services", "egress", ["query"], keys("svc/**")),
        rule("trial_requests_reach_planner", "egress", ["query"], keys("trial/control")),
        # the router's status: `covfleet doctor` measures each machine's clock offset with it
        rule("query_router_status", "ingress", ["query"], keys("svc/router/*/status")),
    ]
    policies.append({"id": "every_role", "subjects": list(roles), "rules": common})

    publishes: dict[str, tuple[str, ...]] = {
        "planner": PLANNER_PUBLISHES, "tracker": TRACKER_PUBLISHES, "operator": OPERATOR_PUBLISHES,
        "router": (), "recorder": (),
    }
    if sim:
        publishes["sim"] = SIM_PUBLISHES
    for robot in lab.robots:
        publishes[bridge_role(robot.id)] = tuple(k.format(robot=robot.id) for k in BRIDGE_PUBLISHES)

    for role in roles:
        rid = role.replace("-", "_")
        own: list[str] = []
        if publishes[role]:
            own.append(rule(f"{rid}_publishes", "ingress", ["put"], keys(*publishes[role])))
        service, instance = _service_of(role)
        own.append(rule(f"{rid}_alive", "ingress", ["liveliness_token"], keys(f"alive/{service}/{instance}")))
        own.append(rule(f"{rid}_status", "ingress", ["declare_queryable", "reply"],
                        keys(f"svc/{service}/{instance}/status")))
        if role == "operator":
            own.append(rule("operator_queries", "ingress", ["query"], keys(*OPERATOR_QUERIES)))
        if role == "planner":  # its trial queryable (services/planner/trial.py)
            own.append(rule("planner_trials", "ingress", ["declare_queryable", "reply"], keys("trial/control")))
        if role == "sim":  # the simulator's fault-injection queryable (tests only)
            own.append(rule("sim_faults", "ingress", ["declare_queryable", "reply"], keys("svc/sim/**")))
        policies.append({"id": role, "subjects": [role], "rules": own})

    return {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": {
            "enable_mtls": True,               # every client presents a certificate of the lab CA
            "verify_name_on_connect": True,
            "close_link_on_expiration": True,  # an expired certificate ends its session
        }}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": [{"id": role, "cert_common_names": [role]} for role in roles],
            "policies": policies,
        },
    }


def router_config_text(lab: LabConfig, *, sim: bool = False, source: str = "the lab file") -> str:
    """router_config as JSON5 text (JSON with a header comment)."""
    roles = ", ".join(lab_roles(lab, sim=sim))
    header = (f"// Generated by `covfleet acl --config {source}`{' --sim' if sim else ''}: do not edit, re-run it\n"
              f"// after changing the lab file's robots (a robot = a bridge-<id> role).\n"
              f"// Lab covfleet/{lab.name}; roles (certificate common names): {roles}.\n"
              "// Every role may subscribe to everything of the lab; each publishes only its own keys;\n"
              "// anyone else (another CN, no certificate, plain TCP) can do nothing.\n")
    return header + json.dumps(router_config(lab, sim=sim), indent=2) + "\n"
