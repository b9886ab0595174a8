#!/usr/bin/env python3
"""Gaps between SIPs at the link under random byte corruption: what test_link's 1 % test sees,
for long enough to show the tail (the link drops after 1 s without a SIP).

    nice .venv/bin/python bench/sip_gaps.py . --seconds 300
    nice .venv/bin/python bench/sip_gaps.py /tmp/old-tree --seconds 300     # another checkout
    nice .venv/bin/python bench/sip_gaps.py . --sim-runs 20000 [--no-resync]

One emulated AmigoBot (the tree's emulator, on a pty) and the tree's AmigoLink, driving at
0.2 m/s; for SECONDS the emulator corrupts each byte in both directions with probability
CORRUPT (XOR with a random non-zero byte, as test_link does). Prints the SIPs received, the
parser's counters (resyncs only where the tree has them), link losses with their reasons, how
many gaps between two SIPs exceeded 0.3 / 0.45 / 0.7 / 1.0 s, and the longest gaps. A script
that prints numbers, not a test; wall-clock gaps, so give the load (`uptime`) beside them.

--sim-runs N leaves out the clocks, ptys and threads: N runs of the 1 % test's 3 s (30 SIP
periods, after 10 to start from a steady stream) through the tree's PacketParser alone, each
emulator-like 33-byte SIP corrupted the same way and fed as pyserial reads it (1 byte, then 32)
with no quiet gap between SIPs (a stream at 100 ms, as the emulator's near idle). Prints, per
longest gap in SIP periods, the fraction of runs: what the parser alone costs, without stalls.
--no-resync runs it with resync_inside=False (the parser before the mend, on this tree).
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="the checkout whose services/robot_bridge to run (e.g. .)")
    ap.add_argument("--seconds", type=float, default=120.0, help="seconds of corruption (default 120)")
    ap.add_argument("--corrupt", type=float, default=0.01, help="fraction of bytes corrupted (default 0.01)")
    ap.add_argument("--seed", type=int, default=None, help="the emulator's fault seed (default: random)")
    ap.add_argument("--sim-runs", type=int, default=0, help="parser-only simulation of N 3 s runs")
    ap.add_argument("--no-resync", action="store_true", help="with --sim-runs: resync_inside=False")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(args.root).resolve()))
    if args.sim_runs:
        return simulate(args)
    from services.robot_bridge.emulator import EmulatedRobot
    from services.robot_bridge.link import AmigoLink

    times: list[float] = []
    downs: list[tuple[float, str]] = []
    lock = threading.Lock()

    def on_state(_status) -> None:
        with lock:
            times.append(time.monotonic())

    def on_link(up: bool, reason: str) -> None:
        if not up:
            downs.append((time.monotonic(), reason))

    robot = EmulatedRobot("robot0", seed=args.seed).start()
    link = AmigoLink(robot.pty_path, on_state=on_state, on_link=on_link)
    try:
        link.connect()
        link.set_velocity(0.2, 0.0)
        time.sleep(0.5)
        t0 = time.monotonic()
        robot.corrupt_fraction = args.corrupt
        time.sleep(args.seconds)
        robot.corrupt_fraction = 0.0
        t1 = time.monotonic()
        c = link.counters
    finally:
        link.close()
        robot.stop()
    with lock:
        window = [t for t in times if t0 <= t <= t1]
    gaps = sorted(((b - a, a - t0) for a, b in zip(window, window[1:])), reverse=True)
    print(f"root {args.root}: {args.seconds:g} s at {args.corrupt:g} corrupted bytes, "
          f"{len(window)} SIPs ({robot.sips_sent} sent in all)")
    print(f"  counters: bad_checksums {c.bad_checksums}, garbage_bytes {c.garbage_bytes}, "
          f"resyncs {getattr(c, 'resyncs', 'n/a (not in this tree)')}, link_losses {c.link_losses}")
    print(f"  link losses: {[(round(t - t0, 2), why) for t, why in downs if t0 <= t <= t1] or 'none'}")
    print("  gaps over " + ", ".join(f"{lim:g} s: {sum(g > lim for g, _ in gaps)}" for lim in (0.3, 0.45, 0.7, 1.0)))
    print("  longest: " + ", ".join(f"{g:.3f} s at +{at:.1f} s" for g, at in gaps[:5]))
    return 0


def simulate(args) -> int:
    import random
    from collections import Counter

    from services.robot_bridge import arcos

    rng = random.Random(args.seed)
    sips = [arcos.encode_sip(arcos.SipRaw(moving=True, x=k, y=0, th=0, left_vel=200, right_vel=200,
                                          battery=126, stall_bumpers=0, control=0, flags=1, compass=0,
                                          grip_state=0, anport=1, analog=0, digin=0, digout=0,
                                          battery_x10=126, charge_state=0)) for k in range(64)]
    kwargs = {"resync_inside": False} if args.no_resync else {}
    warm, slots = 10, 30
    longest = Counter()
    for _ in range(args.sim_runs):
        parser = arcos.PacketParser(**kwargs)
        last_good = warm - 1
        worst = 0
        for k in range(warm + slots):
            wire = bytes(b ^ rng.randrange(1, 256) if rng.random() < args.corrupt else b for b in sips[k % 64])
            if k < warm:
                wire = sips[k % 64]
            got = parser.feed(wire[:1]) + parser.feed(wire[1:])
            if got:
                if k >= warm:
                    worst = max(worst, k - last_good)
                last_good = k
        worst = max(worst, warm + slots - 1 - last_good)     # still open when the run ends
        longest[worst] += 1
    label = "resync_inside=False" if args.no_resync else "default"
    print(f"root {args.root} ({label}): {args.sim_runs} simulated 3 s runs at {args.corrupt:g} corrupted bytes")
    tail = 0
    for periods in sorted(longest, reverse=True):
        tail += longest[periods]
        print(f"  longest gap >= {periods:2d} SIP periods ({periods / 10:.1f} s): {tail / args.sim_runs:.5f} of runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
