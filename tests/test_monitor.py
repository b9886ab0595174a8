"""`covfleet up`'s own view of the lab (services/lab/monitor.py), fed through a real router:
each subscription it makes must deliver, not only its handlers called directly."""
from __future__ import annotations

import pytest

from bus_helpers import free_port, start_router, wait_until, write_lab
from common.bus import open_bus
from common.files.lab import load_lab
from common.wire.keys import cmd_key, contact_key, state_key
from common.wire.messages import Contact, RobotState, WheelCommand, now_ns
from services.lab.monitor import KEEP_COMMANDS, Monitor


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    path = write_lab(tmp_path_factory.mktemp("monitor"), "montest", free_port())
    router = start_router(path)
    yield load_lab(path)
    assert router.terminate() == 0


def test_the_progress_line_shows_a_robots_bad_health_and_the_contacts_from_the_bus(lab):
    monitor = Monitor(lab)
    bus = open_bus(lab)
    try:
        low = RobotState(stamp=now_ns(), robot="r2", battery=11.2, health="battery_low")
        # a subscription is declared asynchronously: put until the monitor has it
        assert wait_until(lambda: bus.put(state_key(lab.name, "r2"), low) or "r2" in monitor.health, 5.0)
        assert monitor.health["r2"] == "battery_low 11.2 V"
        assert wait_until(lambda: bus.put(contact_key(lab.name), Contact(stamp=now_ns(), a="r1", b="r2", x=1.0, y=1.0, depth=0.0,
                                                                  duration=0.0, started=now_ns(), count=2))
                          or monitor.contacts == 2, 5.0)
        monitor.reasons["r2"] = "battery_low"
        line = monitor.line(3.0)
        assert "[battery_low 11.2 V]" in line and "contacts 2" in line
        ok = RobotState(stamp=now_ns(), robot="r2", battery=12.6, health="ok")
        assert wait_until(lambda: bus.put(state_key(lab.name, "r2"), ok) or "r2" not in monitor.health, 5.0)
        # the commands wait in Zenoh until the monitor is read: a burst beyond what it keeps
        # leaves each robot's newest reason, and never holds its session back
        for k in range(2 * KEEP_COMMANDS):
            for robot in ("r1", "r3"):
                bus.put(cmd_key(lab.name, robot), WheelCommand(stamp=now_ns(), robot=robot, v=0.0, omega=0.0, left=0.0,
                                                               right=0.0, reason="drive" if k % 2 else "arrived"))
        assert wait_until(lambda: monitor.reasons.get("r3") == "drive" and monitor.reasons.get("r1") == "drive", 5.0)
        assert "r1 drive" in monitor.line(4.0)
    finally:
        bus.close()
        monitor.close()


def test_the_convergence_check_leaves_the_commands_waiting_until_they_are_shown(lab):
    """LoopbackLab.run asks converged_for() every 50 ms: it folds in the snapshots only, so the
    robots' commands are decoded when the progress line or `reasons` shows them, the newest kept."""
    import time

    monitor = Monitor(lab)
    bus = open_bus(lab)
    try:
        def put(reason: str) -> None:
            bus.put(cmd_key(lab.name, "r1"), WheelCommand(stamp=now_ns(), robot="r1", v=0.0, omega=0.0, left=0.0,
                                                          right=0.0, reason=reason))
        assert wait_until(lambda: put("arrived") or monitor.reasons.get("r1") == "arrived", 5.0)
        decoded = monitor._commands.received
        for _ in range(20):
            put("drive")
        time.sleep(0.5)  # arrived in the monitor's ring by now
        for _ in range(10):
            assert monitor.converged_for() == 0.0
        assert monitor._commands.received == decoded
        # all 20 decoded now (and any "arrived" the wait above still had in flight)
        assert monitor.reasons["r1"] == "drive" and monitor._commands.received >= decoded + 20
    finally:
        bus.close()
        monitor.close()
