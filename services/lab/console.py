"""Operator commands on a running lab: `covfleet status` (who is alive, their counters) and
`covfleet estop` (engage or release the fleet e-stop). Both are short-lived bus clients."""
from __future__ import annotations

import socket
import sys
import time

from common.bus import open_bus
from common.keys import alive_all, all_robots_key, estop_key, parse_key, status_all
from common.lab import LabConfig
from common.messages import EStop, ServiceStatus, WheelCommand, now_ns

# Counters worth a glance; the full set is in --json.
_HEADLINE = ("published", "received", "dropped", "loop_overruns", "messages", "bytes", "step_errors",
             "write_errors")


def _age(ns: int) -> str:
    s = max(0.0, (now_ns() - ns) / 1e9)
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


def lab_status(lab: LabConfig, *, timeout: float = 1.0) -> tuple[list[str], list[ServiceStatus]]:
    """(alive token keys, status replies) of every service of the lab."""
    with open_bus(lab, retry_for=2.0) as bus:
        alive = bus.alive_keys(alive_all(lab.name), timeout=timeout)
        statuses = bus.query_status(status_all(lab.name), timeout=timeout)
    return alive, statuses


def print_status(lab: LabConfig, alive: list[str], statuses: list[ServiceStatus], out=sys.stdout) -> None:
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
        print(f"  {info.service}/{info.instance}: pid {st.pid}, up {_age(st.started)}, v{st.version}"
              + (f"; {shown}" if shown else "") + _health(st.counters), file=out)


TRIAL_STATES = ("idle", "running", "holding", "homing", "homed")  # the planner's trial_state counter


def _health(c: dict[str, int]) -> str:
    """A bridge's battery and health (services/robot_bridge/guard.py), the planner's trial state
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


def send_estop(lab: LabConfig, *, engaged: bool, reason: str, wait: float = 1.0
               ) -> tuple[EStop, bool, list[str], set[str]]:
    """Publish an EStop and wait up to `wait` s for every live bridge to confirm it.

    Returns (message, whether any subscriber matched, the robots whose bridge is alive, the
    robots whose bridge confirmed: a `cmd` with reason "estop" after an engage, any other
    reason after a release). A publication the router's access control drops still
    "matches" (the recorder subscribes), so only the bridges' own commands are proof."""
    msg = EStop(stamp=now_ns(), engaged=engaged, reason=reason[:256],
                source=f"cli@{socket.gethostname()}"[:256])
    confirmed: set[str] = set()

    def on_cmd(cmd: WheelCommand, _key: str) -> None:
        if cmd.stamp >= msg.stamp and (cmd.reason == "estop") == engaged:
            confirmed.add(cmd.robot)

    with open_bus(lab, retry_for=2.0) as bus:
        bridges = sorted(parse_key(k).instance for k in bus.alive_keys(alive_all(lab.name, "bridge"), timeout=0.5))
        bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, on_cmd)
        pub = bus.publisher(estop_key(lab.name), EStop)
        deadline = time.monotonic() + wait
        while not pub.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        matched = pub.matching
        pub.put(msg)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and not set(bridges) <= confirmed:
            time.sleep(0.02)
        time.sleep(0.05)  # let it leave before the session closes
    return msg, matched, bridges, confirmed
