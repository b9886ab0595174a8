"""Whether one session's callback on Zenoh's receiving thread holds another session of the same
process (a bridge: its own pose's callback and its e-stop's session), on the runtime threads
$ZENOH_RUNTIME gives (covfleet's CLIENT_RUNTIME when unset, common/bus.py). Prints the delay of
each sample to the second session, put 50 ms into a 0.5 s callback of the first's. The router
runs on its own (ROUTER_RUNTIME).

    .venv/bin/python bench/reactor_hold.py                            # CLIENT_RUNTIME, app on rx: ~450 ms
    ZENOH_RUNTIME='()' .venv/bin/python bench/reactor_hold.py         # Zenoh's default: ~0.5 ms

With app (whose reactor owns a client's sockets: zenoh.open runs there) handed over to rx, the
reactor is polled only by a parked rx worker; while one worker runs the callback the other sleeps
off the reactor, and nothing else the process receives is read until the callback returns. Why a
bridge can take that anyway: tests/test_bus.py, test_an_estop_held_behind_a_waiting_direct_callback_...
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import zenoh  # noqa: E402

from bus_helpers import free_port, start_router, write_lab  # noqa: E402
from common.bus import open_bus  # noqa: E402
from common.files.lab import load_lab  # noqa: E402


def main() -> None:
    lab_file = write_lab(Path(tempfile.mkdtemp(prefix="covfleet-hold-")), "hold", free_port())
    lab = load_lab(lab_file)
    runtime = os.environ.pop("ZENOH_RUNTIME", None)  # the router on its own (ROUTER_RUNTIME)
    router = start_router(lab_file)
    if runtime is not None:
        os.environ["ZENOH_RUNTIME"] = runtime  # this process's first session reads it
    try:
        busy, other, pub = open_bus(lab), open_bus(lab), open_bus(lab)
        got: dict[str, float] = {}

        def slow(sample: zenoh.Sample) -> None:  # a callback on Zenoh's thread that waits
            got.setdefault("busy", time.monotonic())
            time.sleep(0.5)

        busy.session.declare_subscriber("hold/busy", zenoh.handlers.Callback(slow, indirect=False))
        other.session.declare_subscriber("hold/other", lambda s: got.setdefault("other", time.monotonic()))
        time.sleep(0.5)
        threads = sorted(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))
        print(f"ZENOH_RUNTIME={runtime or '(unset)'}; Zenoh's threads: "
              f"{' '.join(t for t in threads if t.split('-')[0] in ('rx', 'tx', 'app', 'acc', 'net'))}")
        for _ in range(3):
            got.clear()
            pub.session.put("hold/busy", b"x")
            time.sleep(0.05)
            t = time.monotonic()
            pub.session.put("hold/other", b"y")
            time.sleep(1.0)
            print(f"  the second session's sample after {(got.get('other', float('nan')) - t) * 1e3:.1f} ms")
        for b in (busy, other, pub):
            b.close()
    finally:
        router.terminate()


if __name__ == "__main__":
    main()
