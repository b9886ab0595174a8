"""Operator commands on a running lab: `covfleet status` (who is alive, their counters) and
`covfleet estop` (engage or release the fleet e-stop). Both are short-lived bus clients."""
from __future__ import annotations

import socket
import sys
import time

from common.bus import open_bus
from common.wire.keys import alive_all, all_robots_key, estop_key, parse_key, status_all
from common.files.lab import LabConfig
from common.errors import CovfleetError
from common.wire.messages import EStop, EStopVerdict, RobotState, ServiceStatus, now_ns

# Counters worth a glance; the full set is in --json.
_HEADLINE = ("published", "received", "dropped", "loop_overruns", "messages", "bytes", "step_errors",
             "write_errors")


def _age(ns: int) -> str:
    s = max(0.0, (now_ns() - ns) / 1e9)
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


# s: a service whose clock is further off than this from the operator's gets a warning
CLOCK_WARN = 0.05


def lab_status(lab: LabConfig, *, timeout: float = 1.0,
               offsets: dict[tuple[str, str], tuple[float, float]] | None = None
               ) -> tuple[list[str], list[ServiceStatus]]:
    """(alive token keys, status replies) of every service of the lab. When `offsets` is given it
    is filled with each service's clock offset from this machine's, (offset s, ± bound s): the
    reply's stamp against the query's round trip (service clock - this clock), each reply timed
    as it comes (Bus.status_replies)."""
    with open_bus(lab, retry_for=2.0) as bus:
        alive = bus.alive_keys(alive_all(lab.name), timeout=timeout)
        sent = time.time_ns()
        replies = bus.status_replies(status_all(lab.name), timeout=timeout)
    if offsets is not None:
        for st, arrived in replies:
            offsets[(st.service, st.instance)] = ((st.stamp - (sent + arrived) / 2) / 1e9, (arrived - sent) / 2e9)
    return alive, [st for st, _arrived in replies]


def clock_warnings(offsets: dict[tuple[str, str], tuple[float, float]], limit: float = CLOCK_WARN) -> list[str]:
    """One line per service whose clock is surely more than `limit` s off this machine's."""
    return [f"{svc}/{inst}: clock {off:+.3f} s (±{bound * 1e3:.0f} ms) off this machine's; keep the lab's clocks "
            f"synchronised (docs/time-and-trust.md)"
            for (svc, inst), (off, bound) in sorted(offsets.items()) if abs(off) - bound > limit]


def print_status(lab: LabConfig, alive: list[str], statuses: list[ServiceStatus], out=None,
                 offsets: dict[tuple[str, str], tuple[float, float]] | None = None) -> None:
    out = out if out is not None else sys.stdout  # the stream of the call, not of the import
    by_id = {(s.service, s.instance): s for s in statuses}
    print(f"lab {lab.name}: {len(alive)} service(s) alive", file=out)
    for key in alive:
        try:
            info = parse_key(key)
        except ValueError:
            print(f"  {key}", file=out)
            continue
        st = by_id.get((info.service, info.instance))
        if st is None:
            print(f"  {info.service}/{info.instance}: alive, no status reply", file=out)
            continue
        shown = ", ".join(f"{k} {st.counters[k]}" for k in _HEADLINE if k in st.counters)
        clock = ""
        if offsets and (info.service, info.instance) in offsets:
            off, bound = offsets[(info.service, info.instance)]
            clock = f", clock {off:+.3f} s ±{bound * 1e3:.0f} ms"
        print(f"  {info.service}/{info.instance}: pid {st.pid}, up {_age(st.started)}, v{st.version}{clock}"
              + (f"; {shown}" if shown else "") + _health(st.counters), file=out)
    for line in clock_warnings(offsets or {}):
        print(f"WARNING {line}", file=out)


TRIAL_STATES = ("idle", "running", "holding", "homing", "homed")  # the planner's trial_state counter


def _health(c: dict[str, int]) -> str:
    """A bridge's battery and health (services/robot_bridge/health.py), the planner's trial state
    (services/planner/trial.py), from their status counters."""
    if "trial_state" in c and 0 <= c["trial_state"] < len(TRIAL_STATES):
        return f"; trial {TRIAL_STATES[c['trial_state']]}"
    if "battery_mv" not in c:
        return ""
    volts = f"{c['battery_mv'] / 1000:.1f} V" if c["battery_mv"] else "not reported"
    level = ("LOW: stopped" if c.get("health_battery_low") else "below warn" if c.get("health_battery_warn")
             else "ok")
    return (f"; battery {volts} ({level}; warn {c.get('battery_warn_mv', 0) / 1000:.1f} V, "
            f"stop {c.get('battery_stop_mv', 0) / 1000:.1f} V)")


def estop_answer(robot: str, verdict: EStopVerdict | None, *, engaged: bool, wait: float,
                 alive: bool = True) -> tuple[bool, str]:
    """(whether the robot's bridge did what the e-stop asked, the words for the operator) from the
    verdict its RobotState carried for that e-stop (None: none seen within `wait` s; alive: its
    bridge's liveliness token was seen)."""
    what = "engage" if engaged else "release"
    if verdict is None:
        if not alive:
            return False, (f"no answer within {wait:g} s, and no live bridge seen for it (not running or hung, or "
                           f"this machine's certificate cannot see it): check {robot}")
        return False, (f"no answer within {wait:g} s (the bridge is hung or cannot hear this machine, or this "
                       f"machine may not publish the e-stop): check {robot}")
    clock = f"{robot}'s clock (future_tolerance {verdict.future_tolerance:g} s); check the operator machine's clock"
    why = verdict.refused
    if why == "release_too_old":
        return False, f"release refused: stamped {verdict.behind:.1f} s before {clock}"
    if why == "stamp_future":
        return False, f"{what} refused: stamped {-verdict.behind:.1f} s after {clock}"
    if why == "stamp_out_of_range":
        return False, f"{what} refused: its stamp is out of range; check the operator machine's clock"
    if why == "release_not_newer":
        return False, (f"release refused: made before the engage reached {robot} by {robot}'s clock (stamped "
                       f"{verdict.behind:.1f} s before it); send it again, and if it is refused again check the "
                       f"operator machine's clock")
    if engaged:
        if not verdict.latched:
            return False, "engage not taken: the robot is not held"
        if -verdict.behind > verdict.future_tolerance:  # honoured all the same: a stop is always safe
            return True, f"engaged (stamped {-verdict.behind:.1f} s after {clock})"
        return True, "engaged"
    if verdict.latched:  # refused for no reason above: still held
        return False, "release not taken: the robot is still held"
    return True, "released" if why is None else "released (it was not engaged)"


class EStopNotConfirmed(CovfleetError):
    """Some live bridge did not do what `covfleet estop` asked (refused it, or gave no answer)."""


def send_estop(lab: LabConfig, *, engaged: bool, reason: str, wait: float = 1.0
               ) -> tuple[EStop, bool, list[str], dict[str, EStopVerdict | None]]:
    """Publish an EStop and wait up to `wait` s for every bridge's answer to it.

    Returns (message, whether any subscriber matched, the robots whose bridge's liveliness token
    was seen, each robot of the lab file (and of a live bridge) -> its bridge's verdict on this
    message, None when none came). A hung bridge may have no token any more (the liveliness
    query goes unanswered), so every robot of the lab file is waited for. A bridge answers in its RobotState (`estops`: what it
    made of the newest e-stop of each source, matched here by stamp and source), so a release
    it refused (e.g. stamped too long before its clock) is told apart from a bridge that never
    heard it. A publication the router's access control drops still "matches" (the recorder
    subscribes), so only the bridges' own answers are proof."""
    msg = EStop(stamp=now_ns(), engaged=engaged, reason=reason[:256],
                source=f"cli@{socket.gethostname()}"[:256])
    verdicts: dict[str, EStopVerdict] = {}

    def on_state(st: RobotState, _key: str) -> None:
        for v in st.estops:
            if v.estop_stamp == msg.stamp and v.source == msg.source and v.engaged == engaged:
                verdicts[st.robot] = v

    with open_bus(lab, retry_for=2.0) as bus:
        bridges = sorted(parse_key(k).instance for k in bus.alive_keys(alive_all(lab.name, "bridge"), timeout=0.5))
        bus.subscribe(all_robots_key(lab.name, "state"), RobotState, on_state)
        pub = bus.publisher(estop_key(lab.name), EStop)
        deadline = time.monotonic() + wait
        while not pub.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        matched = pub.matching
        pub.put(msg)
        deadline = time.monotonic() + wait
        robots = sorted({r.id for r in lab.robots} | set(bridges))
        while time.monotonic() < deadline and not set(robots) <= set(verdicts):
            time.sleep(0.02)
        time.sleep(0.05)  # let it leave before the session closes
    return msg, matched, bridges, {r: verdicts.get(r) for r in robots}
