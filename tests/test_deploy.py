"""Deployment (issue 15): hardened systemd units, the per-role installs and their extras.

The units are checked by systemd's own tools (`systemd-analyze security --offline=yes` and
`systemd-analyze verify`, from Debian's systemd package, which .ci/run installs when missing).
"""
from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = sorted((REPO / "deploy" / "systemd").glob("*.service"))
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd_analyze = pytest.mark.skipif(SYSTEMD_ANALYZE is None,
                                           reason="systemd-analyze is not installed (.ci/run installs it)")
# the one device each role may open (DevicePolicy=closed allows nothing else)
DEVICES = {"covfleet-bridge@.service": {"char-ttyUSB rw", "char-ttyACM rw"},
           "covfleet-tracker.service": {"char-video4linux rw"}}
GROUPS = {"covfleet-bridge@.service": "dialout", "covfleet-tracker.service": "video"}


def read_unit(path: Path) -> configparser.ConfigParser:
    ini = configparser.ConfigParser(interpolation=None, strict=False, empty_lines_in_values=False)
    ini.optionxform = str  # systemd keys are case-sensitive

    # repeated keys (DeviceAllow, SystemCallFilter) are kept as newline-joined values
    class Multi(dict):
        def __setitem__(self, key, value):
            if key in self and isinstance(value, list) and isinstance(self[key], list):
                self[key].extend(value)
            else:
                super().__setitem__(key, value)
    ini._dict = Multi  # type: ignore[attr-defined]
    ini.read(path)
    return ini


def exposure(unit: Path) -> float:
    res = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=yes", str(unit)], capture_output=True, text=True,
                         timeout=60)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", res.stdout)
    assert match, res.stdout + res.stderr
    return float(match.group(1))


def test_every_role_has_its_units():
    assert {u.name for u in UNITS} == {"covfleet-router.service", "covfleet-planner.service",
                                      "covfleet-recorder.service", "covfleet-tracker.service",
                                      "covfleet-bridge@.service"}


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_unit_is_sandboxed_runs_as_covfleet_and_stops_on_a_bad_lab_file(unit):
    ini = read_unit(unit)
    svc, head = ini["Service"], ini["Unit"]
    assert svc["User"] == "covfleet" and svc["Group"] == "covfleet"
    for key, value in (("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                       ("NoNewPrivileges", "yes"), ("DevicePolicy", "closed"), ("StateDirectory", "covfleet"),
                       ("LogsDirectory", "covfleet"), ("RestartPreventExitStatus", "2"), ("Restart", "on-failure"),
                       ("CapabilityBoundingSet", "")):
        assert svc.get(key) == value, f"{unit.name}: {key}={svc.get(key)!r}, want {value!r}"
    # a start limit: a crash loop ends (the old units had StartLimitIntervalSec=0, for ever)
    assert int(head["StartLimitIntervalSec"]) > 0 and int(head["StartLimitBurst"]) > 0
    # a router away restarts ~every RestartSec + 5 s of retries; that must stay under the limit
    cycle = float(svc["RestartSec"]) + 5.0
    assert int(head["StartLimitBurst"]) * cycle > int(head["StartLimitIntervalSec"]), unit.name
    allowed = {v.strip() for v in svc.get("DeviceAllow", "").splitlines() if v.strip()}
    assert allowed == DEVICES.get(unit.name, set()), unit.name
    if unit.name in DEVICES:
        assert svc["SupplementaryGroups"] == GROUPS[unit.name]
        assert svc.get("PrivateDevices", "no") == "no" and "PrivateUsers" not in svc  # groups must stay real
    else:
        assert svc["PrivateDevices"] == "yes" and "SupplementaryGroups" not in svc


@needs_systemd_analyze
@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_unit_exposure_is_at_most_4(unit):
    score = exposure(unit)
    print(f"\n{unit.name}: exposure {score}")
    assert score <= 4.0, f"{unit.name}: systemd-analyze security rates it {score} (> 4.0)"


@needs_systemd_analyze
def test_an_unsandboxed_unit_scores_unsafe(tmp_path):
    """The measure tells the difference: the units of before this issue rated 9.2."""
    plain = tmp_path / "plain.service"
    plain.write_text("[Service]\nUser=covfleet\nExecStart=/bin/true\n")
    assert exposure(plain) > 9.0


@needs_systemd_analyze
def test_units_verify_clean(tmp_path):
    """`systemd-analyze verify` on copies whose ExecStart is an existing covfleet binary (verify
    checks that it exists); any warning (an unknown or misspelt key, a bad value) fails."""
    covfleet = Path(sys.executable).parent / "covfleet"
    assert covfleet.exists(), covfleet
    copies = []
    for unit in UNITS:
        text = unit.read_text().replace("/opt/covfleet/venv/bin/covfleet", str(covfleet))
        name = unit.name.replace("@.service", "@r1.service")
        (tmp_path / name).write_text(text)
        copies.append(str(tmp_path / name))
    res = subprocess.run([SYSTEMD_ANALYZE, "verify", *copies], capture_output=True, text=True, timeout=120)
    output = "\n".join(line for line in (res.stdout + res.stderr).splitlines() if line.strip())
    assert res.returncode == 0 and not output, output
    # and it does catch a misspelt key
    bad = tmp_path / "bad.service"
    bad.write_text((tmp_path / "covfleet-planner.service").read_text().replace("StartLimitBurst", "StartLimitBursts"))
    res = subprocess.run([SYSTEMD_ANALYZE, "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert "StartLimitBursts" in res.stderr
