"""A bridge's guard takes in a neighbour's cmd records (BridgeGuard.on_command) with the origin
its records' clock gives (StampChannel.origin, common/trust/clock.py): the hold clocks it
feeds are those a HeldClocks fed with that origin has, for records on time, late, ahead of
this clock, refused, without a seq, and from a robot the lab does not have."""
from __future__ import annotations

from common.files.lab import parse_lab
from common.guard import HeldClocks
from common.trust.clock import StampChannel
from common.wire.messages import WheelCommand
from services.robot_bridge import guard as bridge_guard
from services.robot_bridge.guard import BridgeGuard
from services.tracker.synthetic import NOTES_REGION

S = 1_000_000_000
T0 = 1_800_000_000 * S


def test_the_neighbours_records_feed_the_hold_clocks_with_their_channels_origin(monkeypatch):
    lab = parse_lab({"region": {"vertices": [list(p) for p in NOTES_REGION]}, "name": "t",
                     "robots": [{"id": f"r{i}", "marker": 10 + i, "port": "/dev/null"} for i in range(3)]})
    guard = BridgeGuard(lab, "r0")
    clock = [T0]
    monkeypatch.setattr(bridge_guard, "wall_clock_ns", lambda: clock[0])
    want = HeldClocks()
    channels = {r: StampChannel(lab.bridge.future_tolerance, lab.bridge.clock_window) for r in ("r1", "r2")}
    # (receipt after the last, robot, stamp's lead (+) or lag (-) on this clock, v, reason, seq)
    plan = []
    for k in range(60):
        plan.append((33_000_000, "r1", -2_000_000 - 1_000_000 * (k % 7), 0.0, "drive", k + 1))
        plan.append((1_000_000, "r2", 250_000_000 if k in (10, 11) else -3_000_000, 0.1 * (k % 2), "arrived",
                     None if k == 20 else k + 1))
    plan += [(5_000_000, "r1", 5 * S, 0.0, "drive", 61),       # beyond future_tolerance: refused
             (5_000_000, "r1", -1_000_000, 0.0, "drive", 62),
             (5_000_000, "r9", 0, 0.0, "drive", 1)]              # no such robot: ignored
    for dt, robot, lead, v, reason, seq in plan:
        clock[0] += dt
        cmd = WheelCommand.model_construct(stamp=clock[0] + lead, robot=robot, v=v, omega=0.0, left=v, right=v,
                                           reason=reason, seq=seq)
        guard.on_command(cmd)
        ch = channels.get(robot)
        if ch is None:
            continue
        ok = ch.accept(cmd.stamp, clock[0]) is None
        made = ch.origin(cmd.stamp, clock[0], clock[0]) / 1e9 if ok else None
        want.on_command(robot, clock[0] / 1e9, v, 0.0, reason, seq=seq if ok else None, made=made)
    got = guard.holds
    assert vars(got).keys() == vars(want).keys()
    for name in vars(want):
        assert getattr(got, name) == getattr(want, name), name
    assert want.made and want.trails and "r9" not in want.seq
