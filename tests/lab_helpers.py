"""What the module-scoped loopback-lab fixtures share (test_faults, test_lab_session, test_time_trust)."""
from __future__ import annotations


def close_lab(lab, *, all_ended: bool = True) -> None:
    """End a LoopbackLab a fixture started: its monitor, then every process (their exit statuses
    in lab.exit_codes). all_ended: assert that no process outlives the module."""
    if lab.monitor is not None:
        lab.monitor.close()
        lab.monitor = None
    lab.exit_codes = lab.fleet.stop()
    if all_ended:
        for p in lab.fleet.procs:  # nothing may outlive the module
            assert p.popen.poll() is not None, f"{p.name} still running"
