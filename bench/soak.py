"""Soak: the loopback lab with 8 robots for 10 minutes; does anything drift, drop or grow?

    .venv/bin/python bench/soak.py                      # 8 robots, 10 min, a row every 60 s
    .venv/bin/python bench/soak.py --minutes 2 --robots 4 --interval 20

Every service is asked for its status (the bus counters every service carries) at each row:
- loop overruns of each periodic service (planner 0.1 s, bridges 0.1 s, sim 0.02 s),
- drops: malformed/refused inputs counted by subscribers, plus the recorder's queue drops,
- the recorder's count of bus samples against the sum of what every service published
  (`published` of its typed publishers); the difference is what Zenoh dropped or what was
  still in flight when the statuses were read (a few ms of traffic),
- resident memory (VmRSS from /proc/<pid>/status) of each service process.
At the end: RSS growth of each service from the first row (after warm-up) to the last, and
the recorded file's message count. Not part of CI (it takes the whole machine for minutes).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_kib(pid: int) -> int | None:
    """Resident set size of a process (KiB), from /proc; None once it has exited."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


class Tally:
    """Liveliness changes the recorder also records (they are in its count but were not published)."""

    def __init__(self) -> None:
        self.alive_changes = 0
        self.lock = threading.Lock()

    def on_alive(self, _key: str, _alive: bool) -> None:
        with self.lock:
            self.alive_changes += 1


def statuses(lab) -> dict[str, dict[str, int]]:
    """name -> counters of every service of the lab (router, recorder, sim, tracker, planner, bridge-<id>)."""
    from common.wire.keys import status_all

    out = {}
    for st in lab.monitor.bus.query_status(status_all(lab.lab.name), timeout=3.0):
        name = st.service if st.instance == "main" else f"{st.service}-{st.instance}"
        out[name] = dict(st.counters)
    return out


def row(lab, tally: Tally, t: float) -> dict:
    st = statuses(lab)
    published = sum(c.get("published", 0) for name, c in st.items() if name != "recorder")
    rec = st.get("recorder", {})
    with tally.lock:
        alive_changes = tally.alive_changes
    recorded = rec.get("received", 0) - alive_changes
    drops = sum(c.get("dropped", 0) for name, c in st.items() if name != "recorder") + rec.get("dropped", 0)
    overruns = {name: c.get("loop_overruns", 0) for name, c in st.items() if "loop_overruns" in c}
    rss = {p.name: rss_kib(p.popen.pid) for p in lab.fleet.procs}
    snap = lab.monitor.snapshot
    return {"t": t, "Ha": snap.Ha if snap else float("nan"), "published": published, "recorded": recorded,
            "missing": published - recorded, "drops": drops, "rec_dropped": rec.get("dropped", 0),
            "overruns": overruns, "rss": rss, "statuses": st}


def print_row(r: dict, names: list[str]) -> None:
    over = sum(r["overruns"].values())
    worst = max(r["overruns"].items(), key=lambda kv: kv[1], default=("-", 0))
    rss = "  ".join(f"{(r['rss'].get(n) or 0) / 1024:6.1f}" for n in names)
    print(f"{r['t'] / 60:6.1f} {r['Ha']:7.2f} {r['published']:10d} {r['recorded']:10d} {r['missing']:8d} "
          f"{r['drops']:6d} {over:8d} {worst[0]:>10}:{worst[1]:<5d}  {rss}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="how long to run (default 10)")
    ap.add_argument("--robots", type=int, default=8, help="emulated robots (default 8)")
    ap.add_argument("--interval", type=float, default=60.0, help="s between rows (default 60)")
    ap.add_argument("--out", help="output folder (default: a new temporary folder)")
    args = ap.parse_args(argv)
    if args.minutes <= 0 or args.robots < 1 or args.interval <= 0:
        ap.error("--minutes and --interval must be > 0 and --robots >= 1")

    from common.wire.keys import alive_all
    from services.lab.up import LoopbackLab

    out = Path(args.out or tempfile.mkdtemp(prefix="covfleet-soak-"))
    print(f"soak: {args.robots} robots for {args.minutes:g} min in {out}", flush=True)
    lab = LoopbackLab(out, robots=args.robots, lab_name="soak", mode="experiment")
    tally = Tally()
    rows: list[dict] = []
    with lab:
        lab.monitor.bus.subscribe_alive(alive_all(lab.lab.name), tally.on_alive)
        names = [p.name for p in lab.fleet.procs]
        short = [n.replace("bridge-", "b") for n in names]
        print(f"\n{'min':>6} {'H_a %':>7} {'published':>10} {'recorded':>10} {'missing':>8} {'drops':>6} "
              f"{'overruns':>8} {'worst':>16}  " + "  ".join(f"{n[:6]:>6}" for n in short) + "   (RSS MiB)",
              flush=True)
        t0 = time.monotonic()
        next_row = min(args.interval, 30.0)  # a first row early: the warm-up baseline for RSS growth
        end = args.minutes * 60
        while True:
            now = time.monotonic() - t0
            if now >= end:
                break
            lab.fleet.check()
            if now >= next_row:
                rows.append(row(lab, tally, now))
                print_row(rows[-1], names)
                next_row += args.interval
            time.sleep(0.2)
        rows.append(row(lab, tally, time.monotonic() - t0))
        print_row(rows[-1], names)
    summary = lab.summary or {}

    first, last = rows[0], rows[-1]
    minutes = (last["t"] - first["t"]) / 60 or float("nan")
    print(f"\nover {last['t'] / 60:.1f} min with {args.robots} robots (file: {summary.get('messages_recorded')} "
          f"messages in {out / 'run.mcap'}; exit codes {summary.get('exit_codes')})")
    pct = 100.0 * last["missing"] / last["published"] if last["published"] else 0.0
    print(f"published {last['published']}, recorder got {last['recorded']} ({last['missing']} missing = "
          f"{pct:.3f} %, includes in-flight at the status read), drops {last['drops']} "
          f"(recorder queue {last['rec_dropped']})")
    in_run = last["missing"] - first["missing"]
    print(f"lost during the run (missing at the last row minus at the first, so startup and in-flight "
          f"offsets cancel): {in_run} of {last['published'] - first['published']} published")
    print(f"\n{'service':>12} {'RSS first MiB':>14} {'RSS last MiB':>13} {'growth MiB':>11} {'MiB/min':>8} "
          f"{'loop overruns':>14} {'published':>10}")
    for n in names:
        a, b = first["rss"].get(n), last["rss"].get(n)
        st = last["statuses"].get(n, {})
        if a is None or b is None:
            print(f"{n:>12} {'exited':>14}")
            continue
        print(f"{n:>12} {a / 1024:14.1f} {b / 1024:13.1f} {(b - a) / 1024:11.2f} {(b - a) / 1024 / minutes:8.3f} "
              f"{st.get('loop_overruns', 0):14d} {st.get('published', 0):10d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
