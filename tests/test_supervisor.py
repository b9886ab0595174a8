"""The lab supervisor's stop order: planner first, then the rest in reverse start order, with
the bridges (neighbours of one kind) stopped together. Real processes and real signals."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from services.lab.supervisor import Fleet, Proc, _groups_by_role

# each process notes when SIGTERM reached it, takes 1 s to finish, then notes its exit
CHILD = r"""
import signal, sys, time
name, out = sys.argv[1], sys.argv[2]
def term(*_):
    with open(out, "a") as f: f.write(f"term {name} {time.monotonic()!r}\n")
    time.sleep(1.0)
    with open(out, "a") as f: f.write(f"exit {name} {time.monotonic()!r}\n")
    sys.exit(0)
signal.signal(signal.SIGTERM, term)
open(out + "." + name, "w").close()
while True: time.sleep(0.05)
"""


def _proc(name: str) -> Proc:
    """A Proc as Fleet.start makes it: its role is the first of its args (the bridges' id too)."""
    role, _, robot = name.partition("-")
    return Proc(name, None, Path(f"{name}.log"), (role, "--robot", robot) if robot else (role,))


def groups(names: list[str]) -> list[list[str]]:
    return [[p.name for p in g] for g in _groups_by_role([_proc(n) for n in names])]


def test_groups_keep_the_order_and_join_only_neighbouring_bridges():
    assert groups(["planner", "bridge-r3", "bridge-r2", "bridge-r1", "tracker", "sim", "router"]) == [
        ["planner"], ["bridge-r3", "bridge-r2", "bridge-r1"], ["tracker"], ["sim"], ["router"]]
    assert groups(["bridge-r1", "tracker", "bridge-r2"]) == [["bridge-r1"], ["tracker"], ["bridge-r2"]]
    assert groups(["sim", "router"]) == [["sim"], ["router"]]
    # by role, not by name: a service named like a bridge is not one
    odd = [Proc("bridge-r1", None, Path("a.log"), ("bridge", "--robot", "r1")),
           Proc("bridge-cam", None, Path("b.log"), ("tracker",))]
    assert [[p.name for p in g] for g in _groups_by_role(odd)] == [["bridge-r1"], ["bridge-cam"]]


def test_stop_takes_the_planner_first_the_bridges_together_and_the_world_last(tmp_path: Path):
    fleet = Fleet(tmp_path / "lab.toml", tmp_path)
    out = tmp_path / "events"
    for name in ["sim", "bridge-r1", "bridge-r2", "planner"]:  # start order
        popen = subprocess.Popen([sys.executable, "-c", CHILD, name, str(out)])
        role, _, robot = name.partition("-")
        fleet.procs.append(Proc(name, popen, tmp_path / f"{name}.log", (role, "--robot", robot) if robot else (role,)))
    deadline = time.monotonic() + 20
    while not all(Path(f"{out}.{n}").exists() for n in ["sim", "bridge-r1", "bridge-r2", "planner"]):
        assert time.monotonic() < deadline, "the children did not start"
        time.sleep(0.05)

    codes = fleet.stop()

    assert codes == {"planner": 0, "bridge-r2": 0, "bridge-r1": 0, "sim": 0}
    ev = {(kind, name): float(t) for kind, name, t in (line.split() for line in out.read_text().splitlines())}
    bridges = ["bridge-r1", "bridge-r2"]
    assert all(ev[("term", b)] > ev[("exit", "planner")] for b in bridges)  # planner gone first
    assert max(ev[("term", b)] for b in bridges) < min(ev[("exit", b)] for b in bridges)  # together
    assert ev[("term", "sim")] > max(ev[("exit", b)] for b in bridges)  # the robots' world last
