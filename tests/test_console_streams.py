"""The commands' printers write to the stream in place when they are called, not the one in
place when their module was imported: a default argument `out=sys.stdout` is bound once, at
import, so a caller that redirects sys.stdout afterwards (contextlib.redirect_stdout, the
tests' in-process `covfleet status`) got nothing, the text going to a stream long replaced
(test_lab_session's status checks came out empty after test_bridge_safety had imported the
console under pytest's capture)."""
from __future__ import annotations

import contextlib
import io

from bus_helpers import free_port, write_lab
from common.files.lab import load_lab
from services.lab.console import print_status
from services.ops.introspect import print_topics


def test_print_status_writes_to_the_stdout_of_the_call(tmp_path):
    lab = load_lab(write_lab(tmp_path, "streams", free_port()))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_status(lab, [], [])
    assert buf.getvalue().startswith("lab streams: 0 service(s) alive"), buf.getvalue()


def test_print_topics_writes_to_the_stdout_of_the_call():
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_topics([], 1.0)
    assert "no message in 1 s" in buf.getvalue(), buf.getvalue()
