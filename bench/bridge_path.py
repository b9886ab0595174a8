"""A bridge's own share of the control path, in this thread's CPU time: from a pose's payload to
its command written to the serial port (decode as the subscriber does, then Bridge.on_pose:
the trust checks, the safety rules and the feedback law, the collision guard, the ARCOS
encoding and write, the cmd record published) and each part of it. Prints a table.

    .venv/bin/python bench/bridge_path.py [--poses 400]
    .venv/bin/python bench/bridge_path.py --rules 2000    # the trust checks and safety rules alone
    .venv/bin/python bench/bridge_path.py --arrived       # the robot parked at its target (no guard work)
    .venv/bin/python bench/bridge_path.py --neighbours near   # they drive and turn near, with cmd records

Real parts: a Bridge of a 3-robot lab on an emulated AmigoBot's pty (AmigoLink connected), the
two other robots' poses fed to its collision guard before each of its own, a target inside the
region (or, --arrived, at the robot: a parked robot, the reason of most of the loopback lab's
commands once its robots have reached the optimum), the braking and speed cap a bridge takes
from the robot's CONFIGpac, a real publisher for the cmd record on a Zenoh session without
subscribers. --neighbours near / far: the two others drive and turn (0.05 m/s, up to 1 rad/s)
0.5 m from the robot (within every range of its guard's rules) or across the room (beyond
them: CollisionGuard.ignores), each with its bridge's cmd record of every frame (robot/*/cmd,
gapless), so the guard bounds them by their records (common.guard.commanded_reach) where that
can change the command; with no `bridge.decel` in the lab, a neighbour is bounded by v_max
(1 m/s), the records' costliest case (--decel 0.5: the fleet's cap). CPU time
(time.thread_time), so the number holds on a loaded machine better than wall time; the first
20 poses are left out (warm-up).
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


WARMUP = 20


# (x, y) of the two neighbours and the own target per --neighbours: still as before, near
# (within the guard's ranges of the robot at about (-0.7, 0)), far (beyond them: 1.5 m away,
# 1.1 m from the target)
SCENES = {"still": (((0.5, 0.4), (-0.2, -0.4)), (0.7, 0.1)),
          "near": (((-0.35, 0.35), (-0.35, -0.35)), (0.7, 0.1)),
          "far": (((0.8, 0.4), (0.8, -0.4)), (-0.3, 0.0))}


def run(poses: int, period: float, arrived: bool = False, neighbours: str = "still",
        decel: float | None = None) -> tuple[list[float], dict[str, list[float]], dict[str, int]]:
    from common.bus import Bus, open_session
    from common.files.lab import parse_lab
    from common.wire.keys import cmd_key, pose_key
    from common.wire.messages import RobotPose, Target, WheelCommand, decode, encode, encoding_of, now_ns
    from services.robot_bridge.service import Bridge
    from services.tracker.synthetic import NOTES_REGION

    from emulated_bridge import emulated_robot_and_link, isolated_config   # this tree's bench/

    doc = {"region": {"vertices": [list(p) for p in NOTES_REGION]}, "name": "bench",
           "robots": [{"id": f"r{i}", "marker": 10 + i, "port": "/dev/null"} for i in range(3)]}
    if decel is not None:
        doc["bridge"] = {"decel": decel}
    lab = parse_lab(doc)
    (n1, n2), goal = SCENES[neighbours]
    moving = neighbours != "still"
    conf = isolated_config()
    emu, link = emulated_robot_and_link(lab)
    parts: dict[str, list[float]] = {}
    total: list[float] = []
    try:
        with Bus(open_session(conf), "bench") as bus:
            pub = bus.publisher(cmd_key("bench", "r0"), WheelCommand)
            bridge = Bridge(lab, "r0", link, pub.put, lambda _m: None, logging.getLogger("bench"))
            ident = link.connect()
            bridge.set_braking(ident.config)   # as the service does: the lab's speed cap follows from it
            bridge.link_status = "up"
            time.sleep(0.3)  # a SIP or two: the prediction uses the robot's measured speed

            def timed(obj, name: str, label: str) -> None:
                fn = getattr(obj, name)

                def wrapper(*a, **kw):
                    t0 = time.thread_time()
                    try:
                        return fn(*a, **kw)
                    finally:
                        parts.setdefault(label, []).append(time.thread_time() - t0)
                setattr(obj, name, wrapper)

            for obj, name, label in ((bridge.controller, "on_pose", "trust checks (controller.on_pose)"),
                                     (bridge.controller, "decide", "safety rules + feedback law (decide)"),
                                     (bridge.health, "apply", "robot health (health.apply)"),
                                     (bridge.guard, "apply", "collision guard (guard.apply)"),
                                     (bridge.guard, "neighbours", "  of it: the neighbours' bounds (guard.neighbours)"),
                                     (link, "set_velocity", "ARCOS encoding + serial write (set_velocity)"),
                                     (bridge, "_put_record", "cmd record published (after the write)")):
                timed(obj, name, label)
            encoding = encoding_of(RobotPose)

            def payload(robot: str, x: float, y: float, seq: int, theta: float = 0.3) -> bytes:
                t = now_ns()
                return encode(RobotPose(stamp=t - 30_000_000, sent=t, seq=seq, robot=robot, x=x, y=y, theta=theta,
                                        uncertainty=0.03, marker=10))

            for k in range(poses + WARMUP):
                step = 0.001 * (k % 100)  # slow motion, kept inside the region and apart
                t = now_ns()
                tx, ty = (-0.7 + step, 0.0) if arrived else goal
                bridge.on_target(Target(stamp=t, robot="r0", seq=k, x=tx, y=ty, valid_until=t + 2_000_000_000), "")
                for robot, (x, y) in (("r1", n1), ("r2", n2)):
                    if moving:   # driving along x at 0.05 m/s and back, turning at up to 1 rad/s
                        w = math.sin(k / 10)
                        theta = 0.3 + 10 * (1 - math.cos(k / 10)) * period
                        bridge.guard.on_command(WheelCommand(stamp=now_ns(), robot=robot, v=0.05 * math.cos(k / 20),
                                                             omega=w, left=0.0, right=0.0, reason="drive", seq=k + 1),
                                                cmd_key("bench", robot))
                        x += 0.05 * 20 * math.sin(k / 20) * period
                    else:
                        theta = 0.3
                    bridge.guard.on_pose(decode(encoding, payload(robot, x, y + (0 if moving else step), k, theta),
                                                RobotPose), pose_key("bench", robot))
                own = payload("r0", -0.7 + step, 0.0, k)
                t0 = time.thread_time()
                bridge.on_pose(decode(encoding, own, RobotPose), pose_key("bench", "r0"))
                if k >= WARMUP:
                    total.append(time.thread_time() - t0)
                time.sleep(period)
            reasons = dict(bridge.reasons)
    finally:
        link.close()
        emu.stop()
    return total, {k: v[WARMUP:] for k, v in parts.items()}, reasons


def rules_cpu(poses: int) -> float:
    """The trust checks and safety rules alone, in a loop without I/O: median CPU µs per pose of
    BridgeController.on_pose + decide + one more origin (what guard.apply asks), a new target
    every planner period (0.1 s: two targets per three poses at 15 fps); steadier than the whole path, for side-by-side runs of two trees."""
    from common.files.lab import parse_lab
    from common.wire.messages import RobotPose, Target, now_ns
    from services.robot_bridge.safety import BridgeController
    from services.tracker.synthetic import NOTES_REGION

    lab = parse_lab({"region": {"vertices": [list(p) for p in NOTES_REGION]}, "name": "bench",
                     "robots": [{"id": f"r{i}", "marker": 10 + i, "port": "/dev/null"} for i in range(3)]})
    ctl = BridgeController("r0", lab.region_polygon(), lab.robot("r0").uncertainty, lab.bridge, frame_period=1 / 15)
    ctl.decel, ctl.rot_decel = 0.5, 5.0
    t0, period = now_ns(), 66_666_667
    ctl.on_target(Target(stamp=t0, robot="r0", seq=0, x=0.7, y=0.1, valid_until=t0 + 10**12), t0)
    times = []
    for k in range(poses + WARMUP):
        sent = t0 + k * period
        pose = RobotPose(stamp=sent - 30_000_000, sent=sent, seq=k, robot="r0", x=-0.7 + 0.0005 * (k % 100), y=0.0,
                         theta=0.3, uncertainty=0.03, marker=10)
        received = sent + 300_000
        c = time.thread_time()
        ctl.on_pose(pose, received, received / 1e9)
        d = ctl.decide(received + 200_000, (0.2, 0.1))
        ctl.poses.origin("r0", received + 200_000)
        times.append(time.thread_time() - c)
        if d.reason != "drive":
            raise RuntimeError(f"pose {k}: {d.reason}, not drive: the loop no longer measures the rules' full path")
        if (2 * k) // 3 != (2 * k + 2) // 3:  # the next pose falls in a new planner period
            ctl.on_target(Target(stamp=received, robot="r0", seq=k, x=0.7, y=0.1, valid_until=received + 10**12),
                          received)
    return 1e6 * statistics.median(times[WARMUP:])


def bounds_cpu(commands: int, neighbours: str, decel: float | None, age: float = 0.03) -> tuple[float, float]:
    """The neighbours' bounds alone (BridgeGuard.neighbours, as guard.apply asks them), in a loop
    without I/O on a simulated 30 Hz clock: each frame every neighbour's pose (`age` s old at the
    command) and its bridge's cmd record (made 10 ms before the command) come in, then the
    command's bounds are timed. (median, p90) CPU µs per command, for the two neighbours."""
    from dataclasses import replace

    import services.robot_bridge.guard as bridge_guard
    from common.files.lab import parse_lab, stop_margin
    from common.wire.messages import RobotPose, WheelCommand
    from services.tracker.synthetic import NOTES_REGION

    doc = {"region": {"vertices": [list(p) for p in NOTES_REGION]}, "name": "bench",
           "robots": [{"id": f"r{i}", "marker": 10 + i, "port": "/dev/null"} for i in range(3)]}
    if decel is not None:
        doc["bridge"] = {"decel": decel}
    lab = parse_lab(doc)
    guard = bridge_guard.BridgeGuard(lab, "r0")
    # the guard's speed cap as guard.apply sets it for a robot braking at 0.5 m/s² (the emulator's)
    guard.core.limits = replace(guard.core.limits, v_max=min(lab.bridge.v_max, 0.5 * stop_margin(lab)))
    (n1, n2), goal = SCENES[neighbours]
    moving = neighbours != "still"
    clock = [1_800_000_000_000_000_000]
    real = bridge_guard.wall_clock_ns
    bridge_guard.wall_clock_ns = lambda: clock[0]
    frame = 33_333_333
    times = []
    try:
        for k in range(commands + 200):         # 200 frames (6.7 s) of records first: a full trail
            now = clock[0] + frame
            for robot, (x, y) in (("r1", n1), ("r2", n2)):
                w = math.sin(k / 10) if moving else 0.0
                theta = 0.3 + (10 * (1 - math.cos(k / 10)) / 30 if moving else 0.0)
                clock[0] = now - 10_000_000
                guard.on_command(WheelCommand(stamp=clock[0], robot=robot, v=0.05 * math.cos(k / 20) if moving else 0.0,
                                              omega=w, left=0.0, right=0.0, reason="drive" if moving else "arrived",
                                              seq=k + 1))
                stamp = now - round(age * 1e9)
                guard.on_pose(RobotPose(stamp=stamp, sent=stamp, seq=k, robot=robot,
                                        x=x + (0.05 * 20 * math.sin(k / 20) / 30 if moving else 0.0), y=y,
                                        theta=theta, uncertainty=0.03, marker=11), receive_ns=stamp)
            clock[0] = now
            own = ((-0.7, 0.0, 0.0), 0.032, goal)
            c = time.thread_time()
            guard.neighbours(now, 0, own)
            if k >= 200:
                times.append(time.thread_time() - c)
    finally:
        bridge_guard.wall_clock_ns = real
    times.sort()
    return 1e6 * statistics.median(times), 1e6 * times[int(0.9 * len(times))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=400)
    ap.add_argument("--period", type=float, default=1 / 15, help="s between poses (the camera's frame period)")
    ap.add_argument("--arrived", action="store_true", help="the target at the robot: every command 'arrived'")
    ap.add_argument("--neighbours", choices=sorted(SCENES), default="still",
                    help="the two others: still (as before), or driving and turning with cmd records near or far")
    ap.add_argument("--decel", type=float, default=None,
                    help="the lab's bridge.decel (m/s²): the fleet's speed cap bounds the neighbours (default: v_max)")
    ap.add_argument("--bounds", type=int, default=0,
                    help="instead: the neighbours' bounds alone (guard.neighbours) over this many commands (CPU µs)")
    ap.add_argument("--rules", type=int, default=0,
                    help="instead: the trust checks and safety rules alone over this many poses (CPU µs per pose)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.bounds:
        med, p90 = bounds_cpu(args.bounds, args.neighbours, args.decel)
        print(f"the two neighbours' bounds per command, neighbours {args.neighbours}"
              f"{'' if args.decel is None else f', bridge.decel {args.decel}'}: {med:.1f} us CPU median, "
              f"p90 {p90:.1f} (of {args.bounds}); load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
        return
    if args.rules:
        print(f"trust checks + safety rules per pose: {rules_cpu(args.rules):.1f} us CPU (median of {args.rules}); "
              f"load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
        return
    total, parts, reasons = run(args.poses, args.period, args.arrived, args.neighbours, args.decel)
    ms = lambda v, q=0.5: 1e3 * sorted(v)[min(len(v) - 1, int(q * len(v)))]  # noqa: E731
    print(f"bridge per pose, this thread's CPU time, {len(total)} poses, neighbours {args.neighbours}"
          f"{'' if args.decel is None else f', bridge.decel {args.decel}'} (commands: {reasons}); "
          f"load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print()
    print("| part | median ms | p90 ms |")
    print("|---|---|---|")
    print(f"| **payload -> decode -> command written and recorded (whole)** | **{ms(total):.3f}** | {ms(total, .9):.3f} |")
    for label, v in parts.items():
        print(f"| {label} | {ms(v):.3f} | {ms(v, .9):.3f} |")
    print(f"(median of the whole {statistics.median(total) * 1e3:.3f} ms)")


if __name__ == "__main__":
    main()
