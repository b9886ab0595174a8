#!/usr/bin/env python3
"""Instructions the recorder's writer spends on a recording's messages (callgrind), for the
writer of any checkout: a count that does not move with the machine's load, unlike CPU time
(bench/recorder.py --replay, the same path timed).

    .venv/bin/python bench/writer_instructions.py RUN.mcap                 # this tree
    .venv/bin/python bench/writer_instructions.py RUN.mcap /tmp/base11     # another tree's writer

The recording's raw covfleet messages (e.g. the run.mcap bench/latency.py leaves in
/tmp/covfleet-latency-*/) go through the tree's Recorder._write on one thread with the view
channels on as the service has them (none counts as lagged: VIEW_MAX_LAG_NS lifted), under
`valgrind --tool=callgrind` (Debian/apt package valgrind). The first WARM messages are written
before the count starts (channels and schemas registered, caches filled); the count is cut at
two time.sleep(0) calls (callgrind's --dump-before=time_sleep) and printed per message, per
recorded second and per camera frame (the tracker's poses over the robots). Also per message
kind, from a second run that counts each kind alone (--kinds), and by shared object (the
interpreter, zstd, GEOS, numpy, ...: callgrind's self cost). About 2-4 min per tree.
"""
from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from recorder import recorded_traffic  # bench/recorder.py, beside this script

WARM = 300


def _child(root: str, path: str, kinds: str) -> None:
    sys.path.insert(0, root)
    import services.recorder.recorder as recorder_module
    from services.recorder.recorder import Recorder, RecorderSettings
    from services.view.record import VIEW_MIN_INTERVAL_NS, view_deriver

    # under valgrind the replay runs ~50x slower than it was recorded: no message may count as
    # lagged (raw only), or the count would depend on the slowdown
    recorder_module.VIEW_MAX_LAG_NS = 1 << 62

    info, raw = recorded_traffic(path)
    with tempfile.TemporaryDirectory(prefix="covfleet-bench-") as tmp:
        rec = Recorder(RecorderSettings(out_dir=Path(tmp), name="replay"), lab="replay", key_expr="covfleet/**")
        rec.derive = view_deriver(info, extra="recorder", min_interval_ns=VIEW_MIN_INTERVAL_NS)
        rec.check()
        rec._open_next()
        shift = time.time_ns() + 10**9 - raw[0][3]
        items = [(t, e, p, lt + shift, None) for t, e, p, lt in raw]
        for item in items[:WARM]:
            rec._write(item)
        if not kinds:
            time.sleep(0)
            for item in items[WARM:]:
                rec._write(item)
            time.sleep(0)
        else:  # each kind's messages counted alone, the others written between the counts
            for kind in kinds.split(","):
                time.sleep(0)
                for item in items[WARM:]:
                    if item[0].rsplit("/", 1)[-1] == kind:
                        rec._write(item)
                time.sleep(0)
        rec.stop()
        if rec.view_lagged or rec.derive.errors:
            raise SystemExit(f"lagged {rec.view_lagged}, view errors {rec.derive.errors}: the count is not the writer's")


def self_cost_by_library(part: str) -> dict[str, int]:
    """Ir by shared object (callgrind's self cost: a function's own instructions, not its
    callees') of one callgrind dump: where the count goes, the interpreter, zstd, GEOS, ..."""
    import collections
    import re

    names: dict[str, str] = {}
    out: collections.Counter = collections.Counter()
    current, skip = "?", False
    for line in open(part, errors="replace"):
        if line.startswith(("ob=", "cob=")):
            m = re.match(r"c?ob=\((\d+)\)(?: (.*))?", line.rstrip("\n"))
            if m and m.group(2):
                names[m.group(1)] = m.group(2).rsplit("/", 1)[-1]
            if line.startswith("ob="):
                current = names.get(m.group(1), "?") if m else "?"
        elif line.startswith("calls="):
            skip = True  # the next cost line is the call's inclusive cost, not this function's own
        elif line[:1].isdigit() or line[:1] in "+-*":
            if skip:
                skip = False
            else:
                fields = line.split()
                if len(fields) >= 2:
                    out[current] += int(fields[1])
    return dict(out)


def count(root: str, path: str, kinds: str = "", libraries: dict | None = None) -> list[int]:
    """Ir of each counted part (callgrind dumps between the sleeps); `libraries`, when given,
    gets the first counted part's self cost by shared object."""
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind not found (apt-get install valgrind)")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        subprocess.run(["valgrind", "--tool=callgrind", "--dump-before=time_sleep", f"--callgrind-out-file={out}",
                        sys.executable, os.path.abspath(__file__), "--child", os.path.abspath(root),
                        os.path.abspath(path), kinds],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=root)
        parts = sorted(glob.glob(out + ".*"), key=lambda p: int(p.rsplit(".", 1)[1]))
        if libraries is not None and len(parts) > 1:
            libraries.update(self_cost_by_library(parts[1]))
        totals = []
        for part in parts[1:]:
            with open(part) as f:
                totals.append(next(int(line.split()[1]) for line in f if line.startswith("totals:")))
        # parts: the counted stretches, with the writing between them (--kinds) in every other
        return totals[0::2] if kinds else totals[:1]


def main() -> int:
    args = sys.argv[1:]
    if args and args[0] == "--child":
        _child(args[1], args[2], args[3] if len(args) > 3 else "")
        return 0
    if not args:
        print(__doc__)
        return 2
    path, root = args[0], (args[1] if len(args) > 1 and not args[1].startswith("--") else ".")
    _info, raw = recorded_traffic(path)
    counted = raw[WARM:]
    seconds = (counted[-1][3] - counted[0][3]) / 1e9
    robots = len({t for t, *_ in counted if t.endswith("/pose")})
    frames = sum(t.endswith("/pose") for t, *_ in counted) / max(1, robots)
    libraries: dict[str, int] = {}
    (total,) = count(root, path, libraries=libraries)
    print(f"recorder writer of {root} on {Path(path).name}: {len(counted)} messages over {seconds:.1f} s recorded "
          f"({frames:.0f} camera frames), view channels on, callgrind")
    print(f"{total / 1e6:.1f}M instructions: {total / len(counted) / 1e3:.1f}k per message, "
          f"{total / seconds / 1e6:.2f}M per recorded second, {total / frames / 1e6:.3f}M per camera frame")
    own = sum(libraries.values()) or 1
    print("self cost by library: " + ", ".join(f"{lib} {ir / own * 100:.1f} %" for lib, ir in
                                               sorted(libraries.items(), key=lambda kv: -kv[1])[:10]))
    if "--kinds" in args:
        kinds = sorted({t.rsplit("/", 1)[-1] for t, *_ in counted})
        per = count(root, path, ",".join(kinds))
        print("| kind | messages | M instructions | k per message |")
        print("|---|---|---|---|")
        for kind, ir in sorted(zip(kinds, per), key=lambda kv: -kv[1]):
            n = sum(t.rsplit("/", 1)[-1] == kind for t, *_ in counted)
            print(f"| {kind} | {n} | {ir / 1e6:.1f} | {ir / n / 1e3:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
