"""The `up` process's own view of the lab's bus: the newest snapshot, each robot's last command
reason, and which services are alive (for the progress line and the start-up waits)."""
from __future__ import annotations

import threading
import time

from common.wire.keys import parse_key

# Samples each of the monitor's subscriptions keeps until it is read (the newest; older ones are
# dropped, never waited for): seconds of the loopback lab's commands and states, and far more
# snapshots and contacts than arrive between two reads of `covfleet up`'s 50 ms loop, so that a
# burst of malformed ones is still each decoded and counted (tests/test_bad_input.py sends ~40)
KEEP_COMMANDS = 256
KEEP_STATES = 64
KEEP_SNAPSHOTS = 64
KEEP_CONTACTS = 16


class Monitor:
    """The `up` process's own view of the lab: snapshots, commands and liveliness.

    The snapshots, commands, states and contacts wait in Zenoh (drained delivery, the newest
    few of each: common.bus, newest=True) until the monitor is read, each read taking what it
    shows: the progress line (all), the convergence test of `LoopbackLab.run`'s loop (every
    50 ms: the snapshots) or an attribute below. As
    callbacks, each robot's command record woke this process's Python right after its bridge
    wrote it, while the other bridges still computed theirs on the same cores. What it shows is
    as of the read; convergence is timed from the read that first saw the converged snapshot
    (up to a loop period after its arrival). Liveliness stays a callback (the start-up waits)."""

    def __init__(self, lab) -> None:
        from common.bus import open_bus
        from common.wire.keys import alive_all, all_robots_key, cells_key, contact_key
        from common.wire.messages import Contact, CoverageSnapshot, RobotState, WheelCommand

        self.bus = open_bus(lab, retry_for=10.0)
        self.lock = threading.Lock()
        self._snapshot: CoverageSnapshot | None = None
        self.converged_since: float | None = None
        self._reasons: dict[str, str] = {}
        self.alive: set[str] = set()  # "service/instance" of every live token
        self._health: dict[str, str] = {}  # robot -> RobotState.health when not ok
        self._contacts = 0  # bodies that touched, as the simulator counts them
        self._snapshots = self.bus.subscribe(cells_key(lab.name), CoverageSnapshot, self._on_snapshot,
                                             channel=KEEP_SNAPSHOTS, newest=True)
        self._commands = self.bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, self._on_cmd,
                                            channel=KEEP_COMMANDS, newest=True)
        self._contact_sub = self.bus.subscribe(contact_key(lab.name), Contact, self._on_contact,
                                               channel=KEEP_CONTACTS, newest=True)
        self._states = self.bus.subscribe(all_robots_key(lab.name, "state"), RobotState, self._on_state,
                                          channel=KEEP_STATES, newest=True)
        self._drained = [self._snapshots, self._commands, self._contact_sub, self._states]
        self.bus.subscribe_alive(alive_all(lab.name), self._on_alive)

    def take(self) -> None:
        """Fold in what has arrived since the last read (never under self.lock: the handlers take it)."""
        for sub in self._drained:
            sub.drain()

    # Each read folds in only what it shows: `LoopbackLab.run` asks converged_for() every 50 ms,
    # and decoding every robot's commands and states for it (~75 a second in the loopback lab)
    # was CPU on the cores the control path shares, for nothing when no progress line is shown.
    # The others wait in their rings (the newest kept) until line() or their property is read.
    @property
    def snapshot(self):
        self._snapshots.drain()
        return self._snapshot

    @property
    def reasons(self) -> dict[str, str]:
        self._commands.drain()
        return self._reasons

    @property
    def health(self) -> dict[str, str]:
        self._states.drain()
        return self._health

    @property
    def contacts(self) -> int:
        self._contact_sub.drain()
        return self._contacts

    def _on_contact(self, msg, _key) -> None:
        with self.lock:
            self._contacts = max(self._contacts, msg.count)

    def _on_state(self, st, _key) -> None:
        with self.lock:
            if st.health in ("ok", "unknown"):
                self._health.pop(st.robot, None)
            else:
                self._health[st.robot] = f"{st.health} {st.battery:.1f} V"

    def _on_snapshot(self, snap, _key) -> None:
        with self.lock:
            self._snapshot = snap
            if snap.converged:
                self.converged_since = self.converged_since or time.monotonic()
            else:
                self.converged_since = None

    def _on_cmd(self, cmd, _key) -> None:
        with self.lock:
            self._reasons[cmd.robot] = cmd.reason

    def _on_alive(self, key: str, alive: bool) -> None:
        info = parse_key(key)
        name = f"{info.service}/{info.instance}"
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(name)

    def converged_for(self) -> float:
        self._snapshots.drain()
        with self.lock:
            return 0.0 if self.converged_since is None else time.monotonic() - self.converged_since

    def line(self, elapsed: float) -> str:
        self.take()
        with self.lock:
            snap = self._snapshot
            reasons = dict(self._reasons)
            health = dict(self._health)
            contacts = self._contacts
        tracked = snap is not None and any(not r.held for r in snap.robots)
        ha = f"{snap.Ha:6.2f} %" if tracked else "   -    "
        rnd = f"round {snap.plan_round:3d}" if snap else "round   -"
        robots = "  ".join(f"{rid} {reasons.get(rid, '-'):<12}" + (f" [{health[rid]}]" if rid in health else "")
                           for rid in sorted(reasons))
        return f"{elapsed:6.1f} s  H_a {ha}  {rnd}  contacts {contacts}  {robots}"

    def close(self) -> None:
        self.bus.close()
