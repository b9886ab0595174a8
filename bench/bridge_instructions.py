#!/usr/bin/env python3
"""Instructions per own-pose command of a bridge (callgrind), for any checkout: a count that
does not move with the machine's load, unlike CPU time, so two versions can be compared on a
busy machine (as bench/step_instructions.py does for the planner's step).

    .venv/bin/python bench/bridge_instructions.py                  # this tree, parked and driving
    .venv/bin/python bench/bridge_instructions.py /tmp/base11      # another tree's bridge

Runs, in the tree at ROOT, what bench/bridge_path.py times: a Bridge of a 3-robot lab on an
emulated AmigoBot's pty (AmigoLink connected, in this process), its cmd records put on a Zenoh
session without subscribers, the two neighbours' poses fed to its
guard first, then the own pose's payload decoded and Bridge.on_pose: the trust checks, rules,
guard, the write and the record. Under `valgrind --tool=callgrind --separate-threads=yes`,
CALLS commands between two time.sleep(0) calls (--dump-before=time_sleep cuts the count there),
only the calling thread's count (the emulator, the link's reader and Zenoh's threads are
others); `parked` has the target at the robot (reason arrived, most of the loopback lab's
commands), `drive` a target across the room (the guard's full path). Instructions are not time:
cache misses, the cost of a lab's commands on cold caches, do not show. A few minutes per tree
(Python's and Zenoh's start-up under valgrind). A script that prints numbers, not a test.
"""
from __future__ import annotations

import glob
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CALLS = 30
WARMUP = 10


def _child(root: str, mode: str) -> None:
    sys.path.insert(0, root)

    from common.bus import Bus, open_session
    from common.files.lab import parse_lab
    from common.wire.keys import cmd_key, pose_key
    from common.wire.messages import RobotPose, Target, WheelCommand, decode, encode, encoding_of, now_ns
    from services.robot_bridge.service import Bridge
    from services.tracker.synthetic import NOTES_REGION

    from emulated_bridge import emulated_robot_and_link, isolated_config   # this tree's bench/

    lab = parse_lab({"region": {"vertices": [list(p) for p in NOTES_REGION]}, "name": "bench",
                     "robots": [{"id": f"r{i}", "marker": 10 + i, "port": "/dev/null"} for i in range(3)]})
    conf = isolated_config()
    emu, link = emulated_robot_and_link(lab, connect_timeout=60.0, sip_timeout=30.0)   # valgrind's pace
    try:
        with Bus(open_session(conf), "bench") as bus:
            pub = bus.publisher(cmd_key("bench", "r0"), WheelCommand)
            bridge = Bridge(lab, "r0", link, pub.put, lambda _m: None, logging.getLogger("bench"))
            bridge.set_braking(link.connect().config)
            bridge.link_status = "up"
            encoding = encoding_of(RobotPose)
            goal = (-0.7, 0.0) if mode == "parked" else (0.7, 0.1)

            def payload(robot: str, x: float, y: float, seq: int) -> bytes:
                t = now_ns()
                return encode(RobotPose(stamp=t - 30_000_000, sent=t, seq=seq, robot=robot, x=x, y=y, theta=0.3,
                                        uncertainty=0.03, marker=10))

            def command(k: int) -> None:
                t = now_ns()
                bridge.on_target(Target(stamp=t, robot="r0", seq=k, x=goal[0], y=goal[1],
                                        valid_until=t + 60_000_000_000), "")
                for robot, (x, y) in (("r1", (0.5, 0.4)), ("r2", (-0.2, -0.4))):
                    bridge.guard.on_pose(decode(encoding, payload(robot, x, y, k), RobotPose), pose_key("bench", robot))
                own = payload("r0", -0.7, 0.0, k)
                time.sleep(0)      # callgrind: the count of this part ends here
                bridge.on_pose(decode(encoding, own, RobotPose), pose_key("bench", "r0"))
                time.sleep(0)      # ... and of the command here
                time.sleep(0.1)    # a new rate-gate token and SIP

            for k in range(WARMUP + CALLS):
                command(k)
            print(dict(bridge.reasons), file=sys.stderr)
    finally:
        link.close()
        emu.stop()


def instructions(root: str, mode: str) -> int:
    """Median Ir per command (decode + Bridge.on_pose) on the calling thread."""
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind not found (apt-get install valgrind)")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        proc = subprocess.run(["valgrind", "--tool=callgrind", "--dump-before=time_sleep", "--separate-threads=yes",
                               f"--callgrind-out-file={out}", sys.executable, __file__, "--child", root, mode],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if proc.returncode != 0:
            raise SystemExit(proc.stderr[-3000:])
        reasons = [line for line in proc.stderr.splitlines() if line.startswith("{")]
        # the main thread's dumps (-01), in order: each sleep(0) pair brackets one command
        parts = sorted(glob.glob(out + ".*-01"), key=lambda p: int(p.rsplit(".", 1)[1].split("-")[0]))
        counts = []
        for part in parts:
            with open(part) as f:
                counts.append(next((int(line.split()[1]) for line in f if line.startswith("totals:")), 0))
    # each command is bracketed by two sleep(0) calls and followed at once by sleep(0.1): its
    # part is the one before a part of (almost) nothing (link.connect may sleep too, so the
    # parts are not counted from the start)
    commands = [c for c, after in zip(counts, counts[1:]) if after < 20_000][WARMUP:WARMUP + CALLS]
    commands.sort()
    print(f"  reasons {reasons[-1] if reasons else '?'}; {len(commands)} commands, Ir min {commands[0]:,} "
          f"max {commands[-1]:,}", file=sys.stderr)
    return commands[len(commands) // 2]


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] == "--child":
        _child(args[1], args[2])
        return 0
    root = str(Path(args[0] if args else ".").resolve())
    for mode in [a for a in args[1:]] or ["parked", "drive"]:
        print(f"{root} {mode}: {instructions(root, mode):,} instructions per command (decode + Bridge.on_pose), "
              f"median of {CALLS}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
