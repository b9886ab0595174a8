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


# ----------------------------------------------------------------------------- deploy/install.sh
INSTALL = REPO / "deploy" / "install.sh"


def install(root: Path, *args: str) -> subprocess.CompletedProcess:
    res = subprocess.run(["bash", str(INSTALL), *args, "--root", str(root)], capture_output=True, text=True,
                         timeout=600)
    return res


def tree(root: Path) -> dict[str, tuple[int, str]]:
    """path -> (mode, content or link target) of everything install.sh writes outside the venv."""
    import hashlib
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if rel.startswith("opt/covfleet/venv"):
            continue
        st = p.lstat()
        if p.is_symlink():
            out[rel] = (st.st_mode, "-> " + str(p.readlink()))
        elif p.is_file():
            out[rel] = (st.st_mode, hashlib.sha256(p.read_bytes()).hexdigest())
        else:
            out[rel] = (st.st_mode, "dir")
    return out


def throwaway_root(tmp_path: Path) -> Path:
    """A root with this host's account files (useradd/groupadd --prefix edit these copies)."""
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    for name in ("passwd", "group", "shadow", "gshadow", "login.defs"):
        if Path("/etc", name).exists():
            shutil.copy2(Path("/etc", name), root / "etc" / name)
    return root


def test_install_refuses_a_bad_role_and_bad_options(tmp_path):
    root = throwaway_root(tmp_path)
    for args, says in ((["robot"], "ROLE 'robot' is not one of"),
                       (["robot-host"], "say which robots"),
                       (["robot-host", "--robot", "r 1"], "not a robot id"),
                       (["camera", "--camera", str(tmp_path / "none.yaml")], "no such file"),
                       (["router", "--certs", str(tmp_path)], "no ca.pem")):
        res = install(root, *args)
        assert res.returncode == 2 and says in res.stderr, (args, res.stderr)
    assert not (root / "opt").exists() and "covfleet" not in (root / "etc" / "passwd").read_text()


@pytest.mark.slow
@pytest.mark.deploy
@pytest.mark.skipif(shutil.which("useradd") is None or shutil.which("systemctl") is None,
                    reason="needs useradd (passwd) and systemctl (systemd)")
def test_install_sh_twice_in_a_throwaway_root(tmp_path):
    """A robot host that is also the lab's router and planner computer (a small lab): the user
    with dialout, the venv with the bridge and recorder extras only (no OpenCV, no matplotlib),
    /etc/covfleet with the lab file, the router's ACL generated from it, the certificates of its
    roles only, the units enabled and none started, the planner's not even enabled (it moves
    the robots). The second run changes nothing, and keeps an operator's edit of the lab file."""
    import os
    import tomllib

    root = throwaway_root(tmp_path)
    lab = tmp_path / "lab.toml"
    lab.write_text((REPO / "deploy" / "lab.toml").read_text().replace(
        '[[robots]]\nid = "r3"', '[[robots]]\nid = "r4"\nmarker = 13\n[[robots]]\nid = "r3"'))
    certs = tmp_path / "certs"
    res = subprocess.run([sys.executable, "-m", "services.cli", "certs", "--config", str(lab), "--out", str(certs)],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert not (certs / "sim.pem").exists() and (certs / "bridge-r4.pem").exists()

    def both() -> None:
        for args in (["robot-host", "--robot", "r1", "--robot", "r4"], ["router"], ["planner"]):
            res = install(root, *args, "--lab", str(lab), "--certs", str(certs))
            assert res.returncode == 0, res.stdout + res.stderr
            assert "found numpy" in res.stdout, res.stdout

    both()
    first = tree(root)
    passwd = (root / "etc" / "passwd").read_text()
    assert passwd.count("\ncovfleet:") + passwd.startswith("covfleet:") == 1
    group = {line.split(":")[0]: line.strip().split(":")[3].split(",") for line in (root / "etc" / "group").open()}
    assert "covfleet" in group["dialout"] and "covfleet" not in group.get("video", [])
    etc = root / "etc" / "covfleet"
    assert (etc / "lab.toml").read_text() == lab.read_text()
    assert sorted(p.name for p in (etc / "certs").iterdir()) == sorted(
        ["ca.pem", "router.pem", "router.key", "bridge-r1.pem", "bridge-r1.key", "bridge-r4.pem", "bridge-r4.key",
         "planner.pem", "planner.key", "recorder.pem", "recorder.key"])
    assert (etc / "certs" / "bridge-r1.key").stat().st_mode & 0o777 == 0o640
    assert not (etc / "certs" / "ca.key").exists()
    acl = (etc / "zenoh" / "router.json5").read_text()
    assert '"bridge-r4"' in acl and "covfleet acl" in acl
    wants = root / "etc" / "systemd" / "system" / "multi-user.target.wants"
    assert sorted(p.name for p in wants.iterdir()) == ["covfleet-bridge@r1.service", "covfleet-bridge@r4.service",
                                                       "covfleet-recorder.service", "covfleet-router.service"]
    assert (root / "etc" / "systemd" / "system" / "covfleet-planner.service").is_file()
    # the venv has the bridge's extra and not the camera's or the desk's
    venv_py = root / "opt" / "covfleet" / "venv" / "bin" / "python"
    probe = subprocess.run([str(venv_py), "-c", "import importlib.util as u; print([m for m in "
                            "('serial', 'cv2', 'matplotlib', 'mcap', 'zenoh') if u.find_spec(m)])"],
                           capture_output=True, text=True, check=True)
    assert probe.stdout.strip() == "['serial', 'mcap', 'zenoh']", probe.stdout
    assert tomllib.loads((etc / "lab.toml").read_text())["network"]["connect"] == ["tls/127.0.0.1:7447"]

    both()  # again: nothing changes
    assert tree(root) == first
    assert (root / "etc" / "passwd").read_text() == passwd

    edited = (etc / "lab.toml").read_text() + "\n# operator's note\n"
    (etc / "lab.toml").write_text(edited)
    res = install(root, "router", "--lab", str(lab), "--certs", str(certs))
    assert res.returncode == 0 and "kept the existing" in res.stdout, res.stdout
    assert (etc / "lab.toml").read_text() == edited and (etc / "lab.toml.new").read_text() == lab.read_text()
    assert os.access(venv_py, os.X_OK)


# ----------------------------------------------------------------------------- extras per role
# What each process of the lab may NOT import: the packages of the extras its machine's role
# does not install (pyproject.toml; services/lab/extras.py ROLE_EXTRAS).
NOT_ON_THE_ROLE = {
    "router": {"cv2", "matplotlib", "mcap", "serial"},
    "planner": {"cv2", "matplotlib", "mcap", "serial"},
    "recorder": {"cv2", "matplotlib", "serial"},
    "tracker": {"matplotlib", "mcap", "serial"},
    "bridge": {"cv2", "matplotlib", "mcap"},
}
SITECUSTOMIZE = '''
import os, sys
_blocked = {m for m in os.environ.get("COVFLEET_TEST_BLOCK", "").split(",") if m}
class _NotInstalled:
    """As if the package were not installed: its import raises ModuleNotFoundError."""
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in _blocked:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, _NotInstalled())
'''


def blocking_env(tmp_path: Path, blocked: set[str]) -> dict[str, str]:
    import os
    site = tmp_path / "block-site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    return {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{REPO}", "COVFLEET_TEST_BLOCK": ",".join(sorted(blocked)),
            "RUST_LOG": "error", "PYTHONUNBUFFERED": "1"}


def test_pyproject_has_one_extra_per_role_and_doctor_asks_for_its_pins():
    import tomllib

    from services.lab.doctor import MIN_VERSIONS
    from services.lab.extras import EXTRA_FOR_MODULE, ROLE_EXTRAS

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    base = {re.split(r"[<>=]", d)[0]: d for d in project["dependencies"]}
    assert set(base) == {"numpy", "shapely", "pydantic", "eclipse-zenoh"}  # no OpenCV, matplotlib, mcap, pyserial
    extras = project["optional-dependencies"]
    for role, names in ROLE_EXTRAS.items():
        assert all(n in extras for n in names), role
    for module, (extra, dist) in EXTRA_FOR_MODULE.items():
        assert any(d.startswith(dist) for d in extras[extra]), (module, extra)
    pins = {**base, **{re.split(r"[<>=]", d)[0]: d for e in ("bridge", "tracker", "recorder") for d in extras[e]}}
    names = {"zenoh": "eclipse-zenoh", "cv2": "opencv-python-headless", "serial": "pyserial"}
    for module, minimum in MIN_VERSIONS.items():
        assert f">={minimum}" in pins[names.get(module, module)], (module, pins[names.get(module, module)])


def test_a_command_without_its_extra_names_the_extra_to_install(tmp_path):
    env = blocking_env(tmp_path, {"cv2", "matplotlib", "mcap"})  # a robot host: the bridge extra only
    run = lambda *a: subprocess.run([sys.executable, "-m", "services.cli", *a], capture_output=True, text=True,
                                    timeout=60, cwd=tmp_path, env=env)
    assert run("--help").returncode == 0  # every command is listed, none is imported
    lab = tmp_path / "lab.toml"
    lab.write_text((REPO / "deploy" / "lab.toml").read_text())
    res = run("tracker", "render", "--config", str(lab), "--out", str(tmp_path / "x.png"))
    assert res.returncode == 2 and "covfleet[tracker]" in res.stderr and "Traceback" not in res.stderr, res.stderr
    (tmp_path / "run.mcap").write_bytes(b"\x89MCAP0\r\n")
    res = run("analyze", str(tmp_path / "run.mcap"))
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "covfleet[recorder]" in res.stderr or "covfleet[analysis]" in res.stderr, res.stderr


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_each_role_runs_the_lab_with_only_its_extras(tmp_path):
    """The loopback lab with every process unable to import what its machine would not have
    (a robot host's bridge without OpenCV, matplotlib or mcap; the planner without any extra):
    the robots are driven and the recorder records, so the role extras are enough."""
    from services.lab.up import Fleet, LoopbackLab

    class RoleFleet(Fleet):
        def start(self, name: str, *args: str):
            role = "bridge" if name.startswith("bridge") else name
            self.env = blocking_env(tmp_path, NOT_ON_THE_ROLE.get(role, set()))  # sim: the loopback world
            return super().start(name, *args)

    lab = LoopbackLab(tmp_path / "lab", robots=2, lab_name="roles", figure=False)  # summary.json is what is checked
    lab.fleet = RoleFleet(lab.lab_path, lab.out_dir)
    with lab:
        lab.run(15.0, settle=0.5)
        statuses = {(s.service, s.instance): s for s in lab.monitor.bus.query_status("covfleet/roles/svc/*/*/status")}
        for rid in ("r1", "r2"):
            assert statuses[("bridge", rid)].counters.get("reason_drive", 0) > 0, statuses[("bridge", rid)].counters
        assert statuses[("tracker", "main")].counters.get("truth_received", 0) > 0
    assert lab.summary["messages_recorded"] > 100, lab.summary
    assert all(code == 0 for code in lab.exit_codes.values()), lab.exit_codes
    for log in (lab.out_dir / "logs").glob("*.log"):
        assert "ModuleNotFoundError" not in log.read_text(), log.name


# ----------------------------------------------------------------------------- shipped files
LOOPBACK_HOSTS = ("127.", "localhost", "[::1]", "::1")


def test_every_shipped_lab_file_is_loopback_only():
    """deploy/lab.toml (and any lab file in the repository) connects and listens on loopback only:
    anything run with it on a laptop or in CI talks to no network."""
    from common.files.lab import load_lab

    files = [p for p in REPO.rglob("*.toml") if p.name != "pyproject.toml"
             and not any(part in (".venv", "build") for part in p.parts)]
    assert REPO / "deploy" / "lab.toml" in files
    for path in files:
        network = load_lab(path).network
        for endpoint in network.connect + network.listen + network.router_listen:
            host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
            assert host.startswith(LOOPBACK_HOSTS), f"{path.name}: {endpoint} is not loopback"
        assert not network.multicast_scouting, path


def test_the_sample_lab_file_is_tls_with_client_certificates_by_default():
    from common.files.lab import load_lab

    lab = load_lab(REPO / "deploy" / "lab.toml")
    assert all(e.startswith("tls/") for e in lab.network.connect + lab.network.router_listen)
    assert lab.network.tls is not None and "{role}" in lab.network.tls.certificate
    assert lab.resolve(lab.network.config_file) == REPO / "deploy" / "zenoh" / "client.json5"
    assert lab.resolve(lab.network.router_config_file) == REPO / "deploy" / "zenoh" / "router.json5"


@pytest.mark.parametrize("name", ["client.json5", "router.json5"])
def test_every_shipped_zenoh_config_turns_scouting_and_gossip_off(name):
    import zenoh

    conf = zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / name))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("transport/link/tls/enable_mtls") == "true"


def test_tls_paths_name_this_process_role(tmp_path, monkeypatch):
    """`{role}` in [network.tls]: a Service's own role, else $COVFLEET_ROLE, else operator."""
    from common.bus import zenoh_config
    from common.files.lab import NetworkSection, TlsSection

    net = NetworkSection(connect=["tls/127.0.0.1:7447"], tls=TlsSection(
        root_ca_certificate="certs/ca.pem", certificate="certs/{role}.pem", private_key="certs/{role}.key"))
    get = lambda conf: conf.get_json("transport/link/tls/connect_certificate")  # noqa: E731
    monkeypatch.delenv("COVFLEET_ROLE", raising=False)
    assert get(zenoh_config(net, base_dir=tmp_path)) == f'"{tmp_path}/certs/operator.pem"'
    assert get(zenoh_config(net, base_dir=tmp_path, role="bridge-r2")) == f'"{tmp_path}/certs/bridge-r2.pem"'
    monkeypatch.setenv("COVFLEET_ROLE", "planner")
    assert get(zenoh_config(net, base_dir=tmp_path)) == f'"{tmp_path}/certs/planner.pem"'
    assert get(zenoh_config(net, base_dir=tmp_path, role="tracker")) == f'"{tmp_path}/certs/tracker.pem"'


# ----------------------------------------------------------------------------- covfleet certs
def _x509(path: Path, *args: str) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", *args], capture_output=True, text=True,
                          check=True).stdout


def test_covfleet_certs_one_per_role_of_the_lab_file_no_sim_unless_asked(tmp_path):
    lab = tmp_path / "lab.toml"
    robots = '[[robots]]\nid = "a"\nmarker = 10\n[[robots]]\nid = "b"\nmarker = 11\n'
    lab.write_text(f'name = "c"\n{robots}[network]\nconnect = ["tls/localhost:7447", "tls/127.0.0.2:7447"]\n')
    out = tmp_path / "certs"
    from tests.cli_helpers import covfleet_in_process  # six runs of one command: no interpreter start-up each

    run = lambda *a: covfleet_in_process("certs", "--config", str(lab), "--out", str(out), *a, timeout=120)  # noqa: E731
    res = run("--name", "planner.lab")
    assert res.returncode == 0, res.stderr
    roles = ["router", "planner", "tracker", "recorder", "operator", "bridge-a", "bridge-b"]
    assert sorted(p.stem for p in out.glob("*.pem")) == sorted(["ca", *roles])
    for role in roles:
        assert _x509(out / f"{role}.pem", "-subject", "-nameopt", "sep_comma_plus_space").strip().endswith(f"CN={role}")
        assert (out / f"{role}.key").stat().st_mode & 0o777 == 0o640
    assert (out / "ca.key").stat().st_mode & 0o777 == 0o600
    san = _x509(out / "router.pem", "-ext", "subjectAltName")
    assert "DNS:localhost" in san and "IP Address:127.0.0.2" in san and "DNS:planner.lab" in san
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), *(str(out / f"{r}.pem") for r in roles)],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # again: nothing re-issued; a robot added: only its bridge
    lab.write_text(lab.read_text().replace("[network]", '[[robots]]\nid = "c"\nmarker = 12\n[network]'))
    res = run()
    assert res.returncode == 0 and "issued" in res.stdout and "kept" in res.stdout, res.stdout
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(after) - set(before) == {"bridge-c.pem", "bridge-c.key"}
    assert all(after[name] == data for name, data in before.items())
    assert run("--sim").returncode == 0 and (out / "sim.pem").exists()
    assert run("--renew").returncode == 0 and (out / "planner.pem").read_bytes() != before["planner.pem"]
    assert (out / "ca.pem").read_bytes() == before["ca.pem"]
    # a lab file with no tls/ endpoint: the router's certificate would name nobody
    plain = tmp_path / "plain.toml"
    plain.write_text('[network]\nconnect = ["tcp/127.0.0.1:7447"]\n')
    res = covfleet_in_process("certs", "--config", str(plain), "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "tls/HOST:PORT" in res.stderr, res.stderr
