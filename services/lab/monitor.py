"""The `up` process's own view of the lab's bus: the newest snapshot, each robot's last command
reason, and which services are alive (for the progress line and the start-up waits)."""
from __future__ import annotations

import threading
import time

from common.wire.keys import parse_key


class Monitor:
    """The `up` process's own view of the lab: snapshots, commands and liveliness."""

    def __init__(self, lab) -> None:
        from common.bus import open_bus
        from common.wire.keys import alive_all, all_robots_key, cells_key, contact_key
        from common.wire.messages import Contact, CoverageSnapshot, RobotState, WheelCommand

        self.bus = open_bus(lab, retry_for=10.0)
        self.lock = threading.Lock()
        self.snapshot: CoverageSnapshot | None = None
        self.converged_since: float | None = None
        self.reasons: dict[str, str] = {}
        self.alive: set[str] = set()  # "service/instance" of every live token
        self.health: dict[str, str] = {}  # robot -> RobotState.health when not ok
        self.bus.subscribe(cells_key(lab.name), CoverageSnapshot, self._on_snapshot)
        self.bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, self._on_cmd)
        self.bus.subscribe_alive(alive_all(lab.name), self._on_alive)
        self.contacts = 0  # bodies that touched, as the simulator counts them
        self.bus.subscribe(contact_key(lab.name), Contact, self._on_contact)
        self.bus.subscribe(all_robots_key(lab.name, "state"), RobotState, self._on_state)

    def _on_contact(self, msg, _key) -> None:
        with self.lock:
            self.contacts = max(self.contacts, msg.count)

    def _on_state(self, st, _key) -> None:
        with self.lock:
            if st.health in ("ok", "unknown"):
                self.health.pop(st.robot, None)
            else:
                self.health[st.robot] = f"{st.health} {st.battery:.1f} V"

    def _on_snapshot(self, snap, _key) -> None:
        with self.lock:
            self.snapshot = snap
            if snap.converged:
                self.converged_since = self.converged_since or time.monotonic()
            else:
                self.converged_since = None

    def _on_cmd(self, cmd, _key) -> None:
        with self.lock:
            self.reasons[cmd.robot] = cmd.reason

    def _on_alive(self, key: str, alive: bool) -> None:
        info = parse_key(key)
        name = f"{info.service}/{info.instance}"
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(name)

    def converged_for(self) -> float:
        with self.lock:
            return 0.0 if self.converged_since is None else time.monotonic() - self.converged_since

    def line(self, elapsed: float) -> str:
        with self.lock:
            snap = self.snapshot
            reasons = dict(self.reasons)
            health = dict(self.health)
        tracked = snap is not None and any(not r.held for r in snap.robots)
        ha = f"{snap.Ha:6.2f} %" if tracked else "   -    "
        rnd = f"round {snap.plan_round:3d}" if snap else "round   -"
        robots = "  ".join(f"{rid} {reasons.get(rid, '-'):<12}" + (f" [{health[rid]}]" if rid in health else "")
                           for rid in sorted(reasons))
        return f"{elapsed:6.1f} s  H_a {ha}  {rnd}  contacts {self.contacts}  {robots}"

    def close(self) -> None:
        self.bus.close()
