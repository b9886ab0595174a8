"""What runs in the Zenoh hop tracker -> router -> bridge, pose by pose: a loopback-lab run as in
bench/latency.py, traced for a few seconds with Linux perf (scheduler switches and wake-ups, the
sockets' send and receive calls, the bridges' writes to their ptys), then each pose followed from
the tracker's socket through the router to every receiver. Prints tables. Needs perf and the
right to trace (root, or kernel.perf_event_paranoid <= -1).

    .venv/bin/python bench/hop_timeline.py [--seconds 12] [--trace 4] [--keep DIR]

Per pose (by its `sent`, matched to the tracker's first send after it): when the router read it,
in what order it wrote it to the receivers' sockets (each receiver's place and time after the
router's read), when each receiver's Zenoh thread read it, and for the pose's own bridge when its
pty write (the command bytes) came, with that bridge thread's run and wait time in between (on a
core, runnable but waiting for one, or sleeping: the GIL or a lock). Also what else ran on the two
cores in each pose's window (router read -> command written), by process and thread. Timestamps
are perf's CLOCK_MONOTONIC moved onto CLOCK_REALTIME, the clock of the poses' `sent` stamps.
"""
from __future__ import annotations

import argparse
import bisect
import collections
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

EVENTS = ("sched:sched_switch", "sched:sched_wakeup", "syscalls:sys_enter_sendto", "syscalls:sys_exit_sendto",
          "syscalls:sys_enter_recvfrom", "syscalls:sys_exit_recvfrom", "syscalls:sys_enter_write")


def socket_inodes(pid: int) -> dict[int, int]:
    """fd -> socket inode of a process."""
    out = {}
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", target)
        if m:
            out[int(fd.name)] = int(m.group(1))
    return out


def pty_fds(pid: int) -> set[int]:
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            if os.readlink(fd).startswith("/dev/pts/") or os.readlink(fd) == "/dev/ptmx":
                out.add(int(fd.name))
        except OSError:
            continue
    return out


def tcp_table() -> dict[int, tuple[int, int]]:
    """socket inode -> (local port, remote port) of every loopback TCP socket."""
    out = {}
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, remote, inode = f[1], f[2], int(f[9])
            out[inode] = (int(local.rsplit(":", 1)[1], 16), int(remote.rsplit(":", 1)[1], 16))
    return out


def threads_of(pid: int) -> dict[int, str]:
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out[int(task.name)] = (task / "comm").read_text().strip()
        except OSError:
            continue
    return out


def snapshot(procs: dict[str, int]) -> dict:
    """Who is who: threads of each service, the router's fd -> the service at its other end,
    each service's fd of its link(s) to the router, each bridge's pty fds."""
    tcp = tcp_table()
    by_port: dict[int, tuple[str, int]] = {}  # local port -> (service, fd)
    socks = {name: socket_inodes(pid) for name, pid in procs.items()}
    for name, fds in socks.items():
        for fd, inode in fds.items():
            if inode in tcp:
                by_port[tcp[inode][0]] = (name, fd)
    router_fd_peer: dict[int, str] = {}
    client_fds: dict[str, set[int]] = collections.defaultdict(set)
    for fd, inode in socks["router"].items():
        if inode not in tcp:
            continue
        local, remote = tcp[inode]
        peer = by_port.get(remote)
        if peer is not None and peer[0] != "router":
            router_fd_peer[fd] = peer[0]
            client_fds[peer[0]].add(peer[1])
    tid_name = {}
    for name, pid in procs.items():
        for tid, comm in threads_of(pid).items():
            tid_name[tid] = (name, comm)
    return {"router_fd_peer": router_fd_peer, "client_fds": dict(client_fds), "tid_name": tid_name,
            "ptys": {name: pty_fds(pid) for name, pid in procs.items() if name.startswith("bridge-")},
            "pids": dict(procs)}


LINE = re.compile(r"^\s*(?P<comm>.+?)\s+(?P<tid>\d+)\s+\[(?P<cpu>\d+)\]\s+(?P<ts>\d+\.\d+):\s+(?P<event>[\w:]+):\s*(?P<rest>.*)$")


def parse(script_text: str):
    """perf script lines -> (ts ns, cpu, tid, comm, event, fields dict)."""
    for line in script_text.splitlines():
        m = LINE.match(line)
        if not m:
            continue
        ts = int(m.group("ts").replace(".", "")) * (10 ** (9 - len(m.group("ts").split(".")[1])))
        ev = m.group("event")
        rest = m.group("rest")
        fields = {}
        if ev.startswith("syscalls:sys_exit"):
            v = rest.strip().split()[-1] if rest.strip() else ""
            try:
                fields["ret"] = int(v, 16) if v.startswith("0x") else int(v)
            except ValueError:
                pass
        elif ev.startswith("syscalls:"):
            for k, v in re.findall(r"(\w+): (0x[0-9a-f]+|-?\d+)", rest):
                fields[k] = int(v, 16) if v.startswith("0x") else int(v)
        elif ev == "sched:sched_switch":
            mm = re.match(r"prev_comm=(.*?) prev_pid=(\d+) prev_prio=\d+ prev_state=(\S+) ==> next_comm=(.*?) next_pid=(\d+)", rest)
            if mm:
                fields = {"prev_pid": int(mm.group(2)), "prev_state": mm.group(3), "next_pid": int(mm.group(5)),
                          "next_comm": mm.group(4), "prev_comm": mm.group(1)}
        elif ev == "sched:sched_wakeup":
            mm = re.match(r"comm=(.*?) pid=(\d+) prio=\d+ target_cpu=(\d+)", rest)
            if mm:
                fields = {"pid": int(mm.group(2)), "comm": mm.group(1)}
        yield ts, int(m.group("cpu")), int(m.group("tid")), m.group("comm"), ev, fields


def record(procs: dict[str, int], seconds: float, out: Path) -> tuple[dict, str]:
    snap = snapshot(procs)
    data = out / "perf.data"
    cmd = ["perf", "record", "-q", "-a", "-k", "monotonic", "-o", str(data)]
    # the syscalls of the lab's threads only (perf's own writes of the trace would flood it): its
    # threads' ids span a range that perf, started later, is above (unless the ids wrapped)
    tids = [int(t) for t in snap["tid_name"]]
    only_lab = f"common_pid >= {min(tids)} && common_pid <= {max(tids)}"
    for e in EVENTS:
        cmd += ["-e", e] + (["--filter", only_lab] if e.startswith("syscalls:") else [])
    subprocess.run(cmd + ["--", "sleep", str(seconds)], check=True, stderr=subprocess.DEVNULL)
    text = subprocess.run(["perf", "script", "-i", str(data), "-F", "comm,tid,cpu,time,event,trace", "--ns"],
                          check=True, capture_output=True, text=True).stdout
    snap["tid_name"].update({tid: v for tid, v in snapshot(procs)["tid_name"].items()})
    # perf stamps CLOCK_MONOTONIC (it refuses CLOCK_REALTIME); the poses' `sent` is time.time_ns()
    snap["realtime_less_monotonic"] = time.time_ns() - time.monotonic_ns()
    return snap, text


def analyse(snap: dict, text: str, poses: list[tuple[str, int]]) -> dict:
    """Follow each pose (robot, sent ns) through the trace."""
    tid_name = {int(k): tuple(v) for k, v in snap["tid_name"].items()}
    router_fd_peer = {int(k): v for k, v in snap["router_fd_peer"].items()}
    client_fds = {k: set(v) for k, v in snap["client_fds"].items()}
    ptys = {k: set(v) for k, v in snap["ptys"].items()}
    svc_of = lambda tid: tid_name.get(tid, (None, None))[0]  # noqa: E731
    sends = collections.defaultdict(list)  # service -> [(ts, tid, fd, len)]
    router_reads = []   # (ts_exit, tid, fd, bytes)
    router_writes = []  # (ts_enter, tid, peer, len)
    client_reads = collections.defaultdict(list)  # service -> [(ts_exit, tid, bytes)]
    pty_writes = collections.defaultdict(list)    # bridge -> [(ts, tid)]
    pending_recv = {}
    switches = []  # (ts, cpu, prev_tid, prev_state, next_tid, next_comm, prev_comm)
    wakeups = []   # (ts, cpu, waker tid, wakee tid)
    offset = snap["realtime_less_monotonic"]
    for ts, cpu, tid, comm, ev, f in parse(text):
        ts += offset
        svc = svc_of(tid)
        if ev == "sched:sched_switch" and f:
            switches.append((ts, cpu, f["prev_pid"], f["prev_state"], f["next_pid"], f["next_comm"], f["prev_comm"]))
        elif ev == "sched:sched_wakeup" and f:
            wakeups.append((ts, cpu, tid, f["pid"]))
        elif svc is None:
            continue
        elif ev == "syscalls:sys_enter_sendto":
            if svc == "router":
                peer = router_fd_peer.get(f.get("fd"))
                if peer:
                    router_writes.append((ts, tid, peer, f.get("len")))
            elif f.get("fd") in client_fds.get(svc, ()):
                sends[svc].append((ts, tid, f.get("fd"), f.get("len")))
        elif ev == "syscalls:sys_enter_recvfrom":
            pending_recv[tid] = f.get("fd")
        elif ev == "syscalls:sys_exit_recvfrom":
            fd = pending_recv.pop(tid, None)
            ret = f.get("ret", -1)
            if ret is None or ret <= 0 or ret > 2 ** 62:
                continue
            if svc == "router":
                if fd in router_fd_peer:
                    router_reads.append((ts, tid, router_fd_peer[fd], ret))
            elif fd in client_fds.get(svc, ()):
                client_reads[svc].append((ts, tid, ret))
        elif ev == "syscalls:sys_enter_write" and svc in ptys and f.get("fd") in ptys[svc]:
            pty_writes[svc].append((ts, tid))
    return {"sends": sends, "router_reads": router_reads, "router_writes": router_writes,
            "client_reads": client_reads, "pty_writes": pty_writes, "switches": switches, "wakeups": wakeups,
            "tid_name": tid_name}


def first_after(rows, t, key=lambda r: r[0]):
    lo, hi = 0, len(rows)
    while lo < hi:
        mid = (lo + hi) // 2
        if key(rows[mid]) < t:
            lo = mid + 1
        else:
            hi = mid
    return rows[lo] if lo < len(rows) else None


def pose_receiver(name: str) -> bool:
    """The services that subscribe to the poses (the monitor, the tracker and sim do not: a
    write of the router to them after a pose is another message)."""
    return name.startswith("bridge-") or name in ("recorder", "planner", "view")


def follow(a: dict, poses: list[tuple[str, int, int | None]], window_ns: int = 3_000_000):
    """Per pose (robot, sent ns, command written ns or None): its path through the trace."""
    tracker_sends = sorted(a["sends"].get("tracker", []))
    rr = sorted(r for r in a["router_reads"] if r[2] == "tracker")
    rr_batches = [x for x in rr if x[3] > 2]
    rw = sorted(a["router_writes"])
    creads = {k: sorted(v) for k, v in a["client_reads"].items()}
    ptyw = {k: sorted(v) for k, v in a["pty_writes"].items()}
    out = []
    for robot, sent, written in poses:
        s = first_after(tracker_sends, sent)
        if s is None or s[0] - sent > window_ns:
            continue
        # Zenoh reads a batch's 2-byte length first, then the batch: the time of the batch's read
        r = first_after(rr_batches, s[0])
        if r is None or r[0] - s[0] > window_ns:
            continue
        # the router's first write to each peer after its read (a frame's poses travel in one
        # batch from the tracker, and on to each receiver)
        order, seen = [], set()
        for w in rw[bisect.bisect_left(rw, (r[0],)):]:
            if w[0] > r[0] + window_ns:
                break
            if w[2] not in seen and pose_receiver(w[2]):
                seen.add(w[2])
                order.append((w[2], w[0] - r[0], w[1]))
        reads = {}
        for peer, t_w, _tid in order:
            c = first_after(creads.get(peer, []), r[0] + t_w)
            if c is not None and c[0] - (r[0] + t_w) < window_ns:
                reads[peer] = (c[0] - r[0], c[1])
        bridge = f"bridge-{robot}"
        cmd = None
        if bridge in reads:
            pw = first_after(ptyw.get(bridge, []), r[0] + reads[bridge][0])
            if pw is not None and pw[0] - r[0] < window_ns:
                cmd = (pw[0] - r[0], pw[1])
        out.append({"robot": robot, "sent": sent, "tracker_send": s[0] - sent, "router_read": r[0] - sent,
                    "router_read_abs": r[0], "order": order, "reads": reads, "cmd": cmd, "written": written})
    return out


def cpu_in_windows(a: dict, windows: list[tuple[int, int]]) -> dict[tuple[str, str], float]:
    """ns each (service or other process, thread name) ran on a core inside the windows."""
    tid_name = a["tid_name"]
    running = {}  # cpu -> (tid, comm, since)
    spans = []
    for ts, cpu, prev, _st, nxt, ncomm, pcomm in a["switches"]:
        if cpu in running:
            tid, comm, since = running[cpu]
            spans.append((since, ts, tid, comm))
        running[cpu] = (nxt, ncomm, ts)
    spans.sort()
    windows = sorted(windows)
    total = collections.Counter()
    j = 0
    for ws, we in windows:
        while j < len(spans) and spans[j][1] < ws - 50_000_000:
            j += 1
        k = j
        while k < len(spans) and spans[k][0] < we:
            s, e, tid, comm = spans[k]
            ov = min(e, we) - max(s, ws)
            if ov > 0 and tid != 0:
                name = tid_name.get(tid)
                total[(name[0], name[1]) if name else ("other", comm)] += ov
            k += 1
    return total


def state_in_window(a: dict, tid: int, start: int, end: int) -> dict[str, int]:
    """ns a thread was running, runnable (waiting for a core) or sleeping within [start, end]."""
    state, since = None, start
    out = collections.Counter()
    for ts, cpu, prev, pst, nxt, _nc, _pc in a["switches"]:
        if ts < start - 100_000_000:
            continue
        if ts > end:
            break
        if prev == tid:
            new = "runnable" if pst.startswith("R") else "sleeping"
        elif nxt == tid:
            new = "running"
        else:
            continue
        if ts >= start and state is not None:
            out[state] += ts - max(since, start)
        state, since = new, ts
    if state is not None:
        out[state] += end - max(since, start)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=12.0, help="lab run")
    ap.add_argument("--trace", type=float, default=4.0, help="s traced, from the run's middle")
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--keep", type=Path, help="keep the trace, the snapshot and the poses in this folder")
    args = ap.parse_args()
    if shutil.which("perf") is None:
        sys.exit("hop_timeline: perf is not installed")
    from common.runs import load_run
    from services.lab.up import LoopbackLab

    out = Path(tempfile.mkdtemp(prefix="covfleet-hop-"))
    load0 = os.getloadavg()
    with LoopbackLab(out, robots=args.robots, lab_name="latency", mode="continuous") as lab:
        procs = {p.name: p.popen.pid for p in lab.fleet.procs}
        procs["monitor"] = os.getpid()
        t0 = time.monotonic()
        lab.run((args.seconds - args.trace) / 2, settle=1e9)
        snap, text = record(procs, args.trace, out)
        lab.run(max(0.0, args.seconds - (time.monotonic() - t0)), settle=1e9)
    run = load_run(out / "run.mcap")
    poses = []
    for robot, ps in run.poses.items():
        written = {c.pose_stamp: c.stamp for c in run.commands.get(robot, []) if c.pose_stamp is not None
                   and c.reason in ("drive", "arrived")}
        for p in ps:
            if p.sent is not None:
                poses.append((robot, p.sent, written.get(p.stamp)))
    poses.sort(key=lambda p: p[1])
    if args.keep:
        import json
        args.keep.mkdir(parents=True, exist_ok=True)
        (args.keep / "perf.txt").write_text(text)
        (args.keep / "snapshot.json").write_text(json.dumps({**snap, "ptys": {k: list(v) for k, v in snap["ptys"].items()},
                                                              "client_fds": {k: list(v) for k, v in snap["client_fds"].items()}}))
        (args.keep / "poses.json").write_text(json.dumps(poses))
    report(snap, text, poses, load0)


def report(snap: dict, text: str, poses, load0) -> None:
    a = analyse(snap, text, poses)
    rows = follow(a, poses)
    rows = [r for r in rows if r["cmd"] is not None]
    if not rows:
        sys.exit("hop_timeline: no pose followed to its command (is perf allowed to trace?)")
    med = lambda v: statistics.median(v) / 1e3 if v else float("nan")  # noqa: E731  ns -> us
    print(f"{len(rows)} poses followed to their command; load average {load0[0]:.2f} at the start, "
          f"{os.getloadavg()[0]:.2f} at the end")
    print()
    print("| step (µs after the pose's `sent`, median) | all | " + " | ".join(sorted({r['robot'] for r in rows})) + " |")
    robots = sorted({r["robot"] for r in rows})
    print("|---|---|" + "---|" * len(robots))

    def line(label, fn):
        vals = [fn(r) for r in rows]
        cells = [med([v for v in vals if v is not None])]
        for rb in robots:
            cells.append(med([fn(r) for r in rows if r["robot"] == rb and fn(r) is not None]))
        print(f"| {label} | " + " | ".join(f"{c:.0f}" for c in cells) + " |")

    line("tracker's send (its tx thread's sendto)", lambda r: r["tracker_send"])
    line("router's read", lambda r: r["router_read"])
    line("router's write to the pose's bridge", lambda r: next((r["router_read"] + t for p, t, _ in r["order"]
                                                                 if p == f"bridge-{r['robot']}"), None))
    line("the bridge's Zenoh thread read it", lambda r: r["router_read"] + r["reads"][f"bridge-{r['robot']}"][0]
         if f"bridge-{r['robot']}" in r["reads"] else None)
    line("command bytes written (pty write)", lambda r: r["router_read"] + r["cmd"][0])
    print()
    # the router's order
    places = collections.defaultdict(list)
    delays = collections.defaultdict(list)
    reads = collections.defaultdict(list)
    for r in rows:
        for k, (peer, t, _tid) in enumerate(r["order"]):
            who = "own bridge" if peer == f"bridge-{r['robot']}" else ("other bridge" if peer.startswith("bridge") else peer)
            places[who].append(k + 1)
            delays[who].append(t)
            if peer in r["reads"]:
                reads[who].append(r["reads"][peer][0])
    print("the router's writes of a pose, by receiver: place in its order (1 = first), µs from its read of the "
          "tracker's socket to its write to the receiver, to the receiver's Zenoh thread's read (medians)")
    print()
    print("| receiver | n | place, median (min-max) | router write µs | receiver read µs |")
    print("|---|---|---|---|---|")
    for who in sorted(places, key=lambda w: statistics.median(places[w])):
        p = places[who]
        print(f"| {who} | {len(p)} | {statistics.median(p):g} ({min(p)}-{max(p)}) | {med(delays[who]):.0f} | "
              f"{med(reads[who]):.0f} |")
    orders = collections.Counter(tuple(("own" if p == f"bridge-{r['robot']}" else p) for p, _t, _ in r["order"])
                                 for r in rows)
    print()
    print("most common orders:")
    for o, n in orders.most_common(4):
        print(f"  {n}: {' '.join(o)}")
    # what woke each receiver's threads between the router's write and its Zenoh thread's read
    tn = a["tid_name"]
    wk = sorted(a["wakeups"])
    chains = collections.defaultdict(collections.Counter)
    for r in rows:
        for peer, t_w, _tid in r["order"]:
            if peer not in r["reads"]:
                continue
            t0, t1 = r["router_read_abs"] + t_w, r["router_read_abs"] + r["reads"][peer][0]
            seq = []
            for ts, _cpu, waker, wakee in wk[bisect.bisect_left(wk, (t0,)):]:
                if ts > t1:
                    break
                if tn.get(wakee, (None,))[0] == peer:
                    src = tn.get(waker, ("?", "?"))
                    seq.append(f"{'router ' if src[0] == 'router' else ''}{src[1]} -> {tn[wakee][1]}")
            who = "own bridge" if peer == f"bridge-{r['robot']}" else ("other bridge" if peer.startswith("bridge") else peer)
            chains[who][", ".join(seq) or "(none: already awake)"] += 1
    print()
    print("the wake-ups in each receiver from the router's write to its Zenoh thread's read (most common chains)")
    print()
    print("| receiver | chain (waker -> wakee) | share |")
    print("|---|---|---|")
    for who, c in sorted(chains.items()):
        total = sum(c.values())
        for chain, k in c.most_common(2):
            print(f"| {who} | {chain} | {100 * k / total:.0f} % |")
    # the bridge's own thread between its read and the pty write
    st = collections.Counter()
    for r in rows:
        own = f"bridge-{r['robot']}"
        tid = r["reads"][own][1]
        start = r["router_read_abs"] + r["reads"][own][0]
        end = r["router_read_abs"] + r["cmd"][0]
        for k, v in state_in_window(a, tid, start, end).items():
            st[k] += v
    n = len(rows)
    print()
    print("the own bridge's Zenoh thread from its read to the command bytes, µs per pose (mean): " +
          ", ".join(f"{k} {v / n / 1e3:.0f}" for k, v in sorted(st.items())) +
          " (sleeping: waiting for the GIL or a lock; runnable: for a core)")
    # each service's threads over the whole trace, per camera frame
    # the frames the tracker put in the trace (a frame's poses within a few ms, frames 67 ms apart)
    t_first, t_last = a["switches"][0][0], a["switches"][-1][0]
    sents = sorted(p[1] for p in poses if t_first <= p[1] <= t_last)
    frames = 1 + sum(1 for x, y in zip(sents, sents[1:]) if y - x > 20_000_000)
    run_ns, wakes = thread_totals(a)
    print()
    print(f"each service's threads over the trace, per camera frame ({frames} frames put): CPU µs and "
          "wake-ups (switches out to sleep)")
    print()
    print("| process | thread | CPU µs per frame | wake-ups per frame |")
    print("|---|---|---|---|")
    for (svc, comm), v in sorted(run_ns.items(), key=lambda kv: (kv[0][0], -kv[1])):
        if svc == "other" or v / frames < 5_000:
            continue
        print(f"| {svc} | {comm} | {v / frames / 1e3:.0f} | {wakes[(svc, comm)] / frames:.1f} |")
    # who ran on the cores in the window router read -> command written
    windows = [(r["router_read_abs"], r["router_read_abs"] + r["cmd"][0]) for r in rows]
    cpu = cpu_in_windows(a, windows)
    total_window = sum(e - s for s, e in windows)
    print()
    print(f"on the cores in the windows router read -> command written ({total_window / n / 1e3:.0f} µs per pose, "
          f"2 cores): µs per pose by thread ('other': processes outside the lab)")
    print()
    print("| process | thread | µs per pose |")
    print("|---|---|---|")
    for (svc, comm), v in cpu.most_common(20):
        print(f"| {svc} | {comm} | {v / n / 1e3:.0f} |")


def thread_totals(a: dict) -> tuple[collections.Counter, collections.Counter]:
    """Per (service, thread name): ns on a core and switches out to sleep, over the trace (the
    threads of one name in a process summed: rx-0 and rx-1 apart, the interpreter's `python` together)."""
    tid_name = a["tid_name"]
    running = {}
    run_ns, wakes = collections.Counter(), collections.Counter()
    for ts, cpu, prev, pst, nxt, ncomm, pcomm in a["switches"]:
        if cpu in running:
            tid, since = running[cpu]
            name = tid_name.get(tid)
            if name:
                run_ns[name] += ts - since
                if not pst.startswith("R"):
                    wakes[name] += 1
        running[cpu] = (nxt, ts)
    return run_ns, wakes


if __name__ == "__main__":
    main()
