"""Lab security (issues 7 and 15): the generated Zenoh configuration on 127.0.0.1.

A real `covfleet router` process loads the ACL that `covfleet acl --config LAB.toml` wrote from
the test's lab file (mutual TLS + access control), through the lab file's [network] section;
certificates are made by `covfleet certs --config LAB.toml` (one CA, one certificate per role,
CN = role; the extra "intruder" by deploy/make-certs.sh with the same CA). Every client is a real
Zenoh session opened with common.bus.zenoh_config from a [network] section naming that role's
certificate, as a service on that machine would open it.

What is shown:
- every allowed flow of the lab's roles arrives (planner -> targets, tracker -> poses, bridge ->
  its own cmd/state, operator -> e-stop, the recorder sees everything);
- every denied flow does not (a bridge commanding another robot, anyone but the planner
  publishing targets, anyone but the tracker publishing poses, a certified machine with an
  unknown role publishing or reading anything), checked by observers that would have received
  it, after a canary sent later by the same session has arrived;
- every role of the lab may subscribe to everything (a bridge reads other robots' poses);
- status queries and liveliness work through the ACL; a bridge cannot fake another's token;
- sessions with no certificate, a certificate of another CA, or plain TCP are refused.

Note: a session always receives its own puts locally (that never touches the network), so
each flow's observers are other sessions.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from common.bus import Bus, BusError, open_session, zenoh_config
from common.files.lab import NetworkSection, TlsSection, load_lab
from services.lab.labfile import free_port
from tests.cli_helpers import covfleet_in_process

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parents[1]
MAKE_CERTS = REPO / "deploy" / "make-certs.sh"
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router.json5"
CLIENT_CONFIG = REPO / "deploy" / "zenoh" / "client.json5"
LAB = "seclab"
ROLES = ["router", "planner", "tracker", "recorder", "operator", "sim", "bridge-r1", "bridge-r2", "bridge-r3"]
INTRUDER = "intruder"  # a certificate of the lab's CA whose CN has no role in the ACL
SETTLE = 0.6     # s for declarations to propagate through the router
DENY_WAIT = 1.0  # s a denied message gets to (not) arrive after its canary arrived


def make_certs(out: Path, *roles: str) -> None:
    res = subprocess.run(["sh", str(MAKE_CERTS), "-d", str(out), "-s", "localhost,127.0.0.1", *roles],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=60, cwd=cwd or REPO, env={**os.environ, "RUST_LOG": "error"})


def generate(lab_path: Path, certs: Path, acl: Path) -> None:
    """`covfleet certs` and `covfleet acl` (with the loopback lab's sim role) from a lab file,
    through services.cli.main in this process (tests/cli_helpers.py): what they write is what
    is tested, not a fresh interpreter's start."""
    res = covfleet_in_process("certs", "--config", str(lab_path), "--out", str(certs), "--sim")
    assert res.returncode == 0, res.stderr
    res = covfleet_in_process("acl", "--config", str(lab_path), "--sim", "--out", str(acl))
    assert res.returncode == 0, res.stderr


def role_network(endpoint: str, certs: Path, role: str) -> NetworkSection:
    return NetworkSection(mode="client", connect=[endpoint], lease_ms=3000, config_file=str(CLIENT_CONFIG),
                          tls=TlsSection(root_ca_certificate=str(certs / "ca.pem"),
                                         certificate=str(certs / f"{role}.pem"),
                                         private_key=str(certs / f"{role}.key")))


class Inbox:
    """Payloads received by one subscriber, with their keys."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, str]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_string()))

    def payloads(self) -> set[str]:
        with self.lock:
            return {p for _, p in self.items}


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


class SecureLab:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.certs = root / "certs"
        self.other_certs = root / "other-ca"
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.lab_path = root / "lab.toml"
        self.acl_path = root / "router.json5"
        # The router machine's lab file as deploy/README.md describes it (the shared lab file;
        # {role} is `router` for the router process).
        self.lab_path.write_text(f'''name = "{LAB}"
[[robots]]
id = "r1"
marker = 10
[[robots]]
id = "r2"
marker = 11
[[robots]]
id = "r3"
marker = 12
[network]
mode = "client"
connect = ["{self.endpoint}"]
router_listen = ["{self.endpoint}"]
router_config_file = "router.json5"
lease_ms = 3000
[network.tls]
root_ca_certificate = "certs/ca.pem"
certificate = "certs/{{role}}.pem"
private_key = "certs/{{role}}.key"
''')
        generate(self.lab_path, self.certs, self.acl_path)
        assert sorted(p.stem for p in self.certs.glob("*.pem")) == sorted(["ca", *ROLES])
        make_certs(self.certs, INTRUDER)  # same CA (make-certs.sh keeps DIR/ca.*), a CN without a role
        make_certs(self.other_certs, "planner", "bridge-r1")  # a different CA, same role names
        self.log_path = root / "router.log"
        self.sessions: dict[str, zenoh.Session] = {}
        env = {**os.environ, "RUST_LOG": "error", "PYTHONUNBUFFERED": "1", "COVFLEET_ROLE": "router"}
        with open(self.log_path, "wb") as log:
            self.router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config",
                                            str(self.lab_path)], stdout=log, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL, env=env, cwd=REPO, start_new_session=True)
        ok = wait_until(lambda: self.router.poll() is not None or "listening on" in self.log_path.read_text(), 30)
        assert ok and self.router.poll() is None, f"router did not start:\n{self.log_path.read_text()}"

    def session(self, role: str) -> zenoh.Session:
        if role not in self.sessions:
            conf = zenoh_config(role_network(self.endpoint, self.certs, role), base_dir=self.root)
            self.sessions[role] = open_session(conf, retry_for=5.0, what=f" as {role}")
        return self.sessions[role]

    def close(self) -> None:
        for s in self.sessions.values():
            try:
                s.close()
            except Exception:
                pass
        self.router.terminate()
        try:
            self.router.wait(10)
        except subprocess.TimeoutExpired:
            self.router.kill()
            self.router.wait()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    secure = SecureLab(tmp_path_factory.mktemp("security"))
    try:
        yield secure
    finally:
        secure.close()


def k(rest: str) -> str:
    return f"covfleet/{LAB}/{rest}"


# (publisher role, key, subscriber role, subscriber key expression): the lab's normal flows.
ALLOWED = [
    ("planner", "robot/r1/target", "bridge-r1", "robot/r1/target"),
    ("planner", "robot/r2/target", "bridge-r2", "robot/r2/target"),
    ("planner", "robot/r3/target", "recorder", "**"),
    ("planner", "planner/cells", "operator", "**"),
    ("tracker", "robot/r1/pose", "bridge-r1", "robot/r1/pose"),
    ("tracker", "robot/r3/pose", "bridge-r3", "robot/r3/pose"),
    ("tracker", "robot/r2/pose", "planner", "robot/*/pose"),
    ("bridge-r1", "robot/r1/cmd", "recorder", "**"),
    ("bridge-r1", "robot/r1/state", "operator", "robot/*/state"),
    ("bridge-r2", "robot/r2/cmd", "operator", "robot/*/cmd"),
    ("operator", "fleet/estop", "bridge-r1", "fleet/estop"),
    ("operator", "fleet/estop", "bridge-r3", "fleet/estop"),
    ("sim", "sim/truth", "tracker", "sim/truth"),
    ("sim", "sim/truth", "recorder", "**"),
    # every role of the lab may subscribe to everything
    ("planner", "robot/r2/target", "bridge-r1", "robot/r2/target"),
    ("tracker", "robot/r2/pose", "bridge-r1", "robot/*/pose"),
    ("bridge-r2", "robot/r2/cmd", "bridge-r1", "robot/r2/cmd"),
    ("planner", "planner/cells", "bridge-r3", "**"),
    ("bridge-r1", "robot/r1/state", "tracker", "robot/*/state"),
    ("planner", "robot/r1/target", "router", "robot/*/target"),
]

# (publisher role, key): must reach nobody. Observed by the recorder (subscribed to everything)
# and by every session whose subscription would otherwise match.
DENIED_PUTS = [
    ("bridge-r1", "robot/r2/cmd"),       # another robot's command
    ("bridge-r1", "robot/r2/state"),
    ("bridge-r1", "robot/r1/target"),    # only the planner sets targets ...
    ("bridge-r1", "robot/r2/target"),
    ("bridge-r1", "robot/r1/pose"),      # ... and only the tracker poses
    ("bridge-r1", "fleet/estop"),        # the e-stop is the operator's (a bridge stops only itself)
    ("tracker", "robot/r1/target"),
    ("recorder", "robot/r1/target"),
    ("operator", "robot/r1/target"),
    ("sim", "robot/r1/target"),
    ("planner", "robot/r1/pose"),
    ("bridge-r2", "robot/r1/pose"),
    ("operator", "robot/r1/pose"),
    ("sim", "robot/r2/pose"),
    ("planner", "robot/r1/cmd"),
    ("tracker", "robot/r1/cmd"),
    ("intruder", "robot/r1/target"),     # a valid certificate without a role
    ("intruder", "robot/r1/pose"),
    ("intruder", "robot/r1/cmd"),
    ("intruder", "fleet/estop"),
]

# (subscriber role, key expression it declares, publisher role, key published): the
# publication is allowed (the recorder gets it) but must not reach that subscriber.
DENIED_SUBSCRIPTIONS = [
    ("intruder", "**", "tracker", "robot/r1/pose"),
    ("intruder", "robot/r1/target", "planner", "robot/r1/target"),
    ("intruder", "robot/*/cmd", "bridge-r1", "robot/r1/cmd"),
    ("intruder", "fleet/estop", "operator", "fleet/estop"),
]


def test_router_loads_the_acl_from_the_lab_file(lab):
    """The router process is up on TLS only, with the lab file's router_config_file."""
    network = load_lab(lab.lab_path).network
    assert network.router_config_file == "router.json5"
    conf = zenoh_config(network, mode="router", base_dir=lab.root)
    assert conf.get_json("access_control/enabled") == "true"
    assert conf.get_json("access_control/default_permission") == '"deny"'
    assert conf.get_json("transport/link/tls/enable_mtls") == "true"
    # clients never load the router's ACL
    client = zenoh_config(network, mode="client", base_dir=lab.root)
    assert client.get_json("access_control/enabled") == "false"
    assert lab.router.poll() is None


def test_allowed_flows_arrive(lab):
    inboxes = []
    subs = []
    for pub_role, key, sub_role, sub_expr in ALLOWED:
        inbox = Inbox()
        subs.append(lab.session(sub_role).declare_subscriber(k(sub_expr), inbox))
        inboxes.append(inbox)
    time.sleep(SETTLE)
    tokens = []
    for pub_role, key, _sub_role, _ in ALLOWED:
        token = f"{pub_role}:{key}:{uuid.uuid4().hex[:8]}"
        lab.session(pub_role).put(k(key), token)
        tokens.append(token)
    wait_until(lambda: all(t in box.payloads() for t, box in zip(tokens, inboxes)), 5.0)
    missing = [f"{p} -> {key} -> {s} ({e})" for (p, key, s, e), t, box in zip(ALLOWED, tokens, inboxes)
               if t not in box.payloads()]
    for sub in subs:
        sub.undeclare()
    assert not missing, "allowed flows that did not arrive:\n" + "\n".join(missing)


def test_denied_puts_reach_nobody(lab):
    recorder, operator = Inbox(), Inbox()
    subs = [lab.session("recorder").declare_subscriber(k("**"), recorder),
            lab.session("operator").declare_subscriber(k("**"), operator)]
    # the session each key is meant for, subscribed as the real service would be
    victims = {}
    for role, expr in (("bridge-r1", "robot/r1/target"), ("bridge-r1", "robot/r1/pose"),
                       ("bridge-r1", "fleet/estop"), ("bridge-r2", "robot/r2/target"),
                       ("bridge-r2", "fleet/estop"), ("planner", "robot/*/pose")):
        box = Inbox()
        subs.append(lab.session(role).declare_subscriber(k(expr), box))
        victims[(role, expr)] = box
    time.sleep(SETTLE)
    denied_tokens = {}
    for role, key in DENIED_PUTS:
        token = f"DENIED {role}:{key}:{uuid.uuid4().hex[:8]}"
        lab.session(role).put(k(key), token)
        denied_tokens[token] = (role, key)
    # canaries: an allowed put from each publishing session (except the intruder, which has none),
    # sent after its denied ones, shows its link works and its earlier puts had time to arrive
    canaries = {"bridge-r1": "robot/r1/cmd", "bridge-r2": "robot/r2/cmd", "tracker": "robot/r1/pose",
                "planner": "robot/r1/target", "operator": "fleet/estop", "sim": "sim/truth",
                "recorder": None}
    canary_tokens = []
    for role, key in canaries.items():
        if key is not None:
            token = f"canary {role} {uuid.uuid4().hex[:8]}"
            lab.session(role).put(k(key), token)
            canary_tokens.append(token)
    assert wait_until(lambda: set(canary_tokens) <= recorder.payloads(), 5.0), \
        f"canaries missing at the recorder: {set(canary_tokens) - recorder.payloads()}"
    time.sleep(DENY_WAIT)
    leaked = []
    observers = [("recorder", "recorder", recorder), ("operator", "operator", operator),
                 *((r, f"{r} on {e}", b) for (r, e), b in victims.items())]
    for observer_role, name, box in observers:
        for key, payload in box.items:
            # a session's own put is delivered to its own subscribers locally, never via the router
            if payload in denied_tokens and denied_tokens[payload][0] != observer_role:
                leaked.append(f"{denied_tokens[payload]} reached {name} on {key}")
    for sub in subs:
        sub.undeclare()
    assert not leaked, "denied flows that arrived:\n" + "\n".join(leaked)
    # the victims did get the legitimate messages
    assert any(p.startswith("canary planner") for p in victims[("bridge-r1", "robot/r1/target")].payloads())
    assert any(p.startswith("canary operator") for p in victims[("bridge-r2", "fleet/estop")].payloads())


def test_denied_subscriptions_receive_nothing(lab):
    recorder = Inbox()
    subs = [lab.session("recorder").declare_subscriber(k("**"), recorder)]
    denied_boxes = []
    for sub_role, expr, _pub, _key in DENIED_SUBSCRIPTIONS:
        box = Inbox()
        subs.append(lab.session(sub_role).declare_subscriber(k(expr), box))
        denied_boxes.append(box)
    time.sleep(SETTLE)
    tokens = []
    for _sub_role, _expr, pub_role, key in DENIED_SUBSCRIPTIONS:
        token = f"{pub_role}:{key}:{uuid.uuid4().hex[:8]}"
        lab.session(pub_role).put(k(key), token)
        tokens.append(token)
    # every publication is legitimate: the recorder gets all of them ...
    assert wait_until(lambda: set(tokens) <= recorder.payloads(), 5.0), \
        f"allowed publications missing at the recorder: {set(tokens) - recorder.payloads()}"
    time.sleep(DENY_WAIT)
    # ... and none of the subscribers that may not read them
    leaked = [f"{s} subscribed to {e} got {p} -> {key}"
              for (s, e, p, key), t, box in zip(DENIED_SUBSCRIPTIONS, tokens, denied_boxes) if t in box.payloads()]
    for sub in subs:
        sub.undeclare()
    assert not leaked, "\n".join(leaked)


def test_status_queries_and_liveliness_through_the_acl(lab):
    """A service's status queryable answers the operator; its liveliness token reaches the
    planner; a bridge cannot declare another robot's token or answer another's status."""
    from common.wire.keys import alive_all, alive_key, status_all, status_key
    from common.wire.messages import ServiceStatus, now_ns

    def status(service: str, instance: str) -> ServiceStatus:
        return ServiceStatus(stamp=now_ns(), service=service, instance=instance, version="test", started=now_ns(),
                             lab=LAB)

    bridge = Bus(lab.session("bridge-r1"), LAB)
    planner = Bus(lab.session("planner"), LAB)
    operator = Bus(lab.session("operator"), LAB)
    seen: list[tuple[str, bool]] = []
    planner.subscribe_alive(alive_all(LAB, "bridge"), lambda key, alive: seen.append((key, alive)))
    bridge.declare_status(status_key(LAB, "bridge", "r1"), lambda: status("bridge", "r1"))
    bridge.declare_token(alive_key(LAB, "bridge", "r1"))
    # forgeries: the r1 machine claiming to be r2's bridge
    bridge.declare_status(status_key(LAB, "bridge", "r2"), lambda: status("bridge", "r2"))
    bridge.declare_token(alive_key(LAB, "bridge", "r2"))
    time.sleep(SETTLE)
    assert wait_until(lambda: (alive_key(LAB, "bridge", "r1"), True) in seen, 5.0), seen
    answers = operator.query_status(status_all(LAB, "bridge"), timeout=2.0)
    assert [(s.service, s.instance) for s in answers] == [("bridge", "r1")]
    assert (alive_key(LAB, "bridge", "r2"), True) not in seen
    # a bridge may not query others' status
    assert Bus(lab.session("bridge-r2"), LAB).query_status(status_all(LAB), timeout=1.0) == []


def _refused(conf: zenoh.Config) -> str:
    """Open a session that must fail; returns the error text."""
    with pytest.raises(BusError) as info:
        session = open_session(conf, retry_for=0.0)
        session.close()
    return str(info.value)


def test_session_without_a_certificate_is_refused(lab):
    conf = zenoh_config(NetworkSection(mode="client", connect=[lab.endpoint]))
    conf.insert_json5("transport/link/tls/root_ca_certificate", f'"{lab.certs / "ca.pem"}"')
    conf.insert_json5("transport/link/tls/enable_mtls", "false")
    _refused(conf)
    assert lab.router.poll() is None


def test_certificate_of_another_ca_is_refused(lab):
    # the client still trusts the lab CA (it can verify the router), but its own certificate,
    # with a role's CN, is signed by another CA
    conf = zenoh_config(NetworkSection(mode="client", connect=[lab.endpoint]))
    for key, value in (("root_ca_certificate", lab.certs / "ca.pem"),
                       ("connect_certificate", lab.other_certs / "planner.pem"),
                       ("connect_private_key", lab.other_certs / "planner.key")):
        conf.insert_json5(f"transport/link/tls/{key}", f'"{value}"')
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    _refused(conf)
    # and a client that trusts only the other CA does not accept the lab's router either
    _refused(zenoh_config(role_network(lab.endpoint, lab.other_certs, "bridge-r1")))
    assert lab.router.poll() is None


def test_plain_tcp_to_the_tls_port_is_refused(lab):
    _refused(zenoh_config(NetworkSection(mode="client", connect=[f"tcp/127.0.0.1:{lab.port}"])))
    assert lab.router.poll() is None


def test_refused_sessions_did_not_get_in(lab):
    """After the refused attempts the router still serves the lab (and nothing leaked from them)."""
    box = Inbox()
    sub = lab.session("bridge-r1").declare_subscriber(k("robot/r1/target"), box)
    time.sleep(SETTLE)
    lab.session("planner").put(k("robot/r1/target"), "after")
    assert wait_until(lambda: "after" in box.payloads(), 5.0)
    sub.undeclare()


def test_router_refuses_a_missing_acl_file(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(f'name = "{LAB}"\n[network]\nrouter_listen = ["tcp/127.0.0.1:{free_port()}"]\n'
                    'router_config_file = "no-such-acl.json5"\n')
    res = subprocess.run([sys.executable, "-m", "services.cli", "router", "--config", str(path)],
                         capture_output=True, text=True, timeout=60, env={**os.environ, "RUST_LOG": "error"})
    assert res.returncode == 2, res.stderr
    assert "router_config_file" in res.stderr and "no-such-acl.json5" in res.stderr


# ----------------------------------------------------------------------------- the whole lab
def tls_lab_file(lab_path: Path) -> Path:
    """The loopback lab's file made secure as deploy/lab.toml is: TLS endpoints, the clients'
    TLS policy, the router's generated ACL, and `certs/{role}.pem` (one file for every process)."""
    text = lab_path.read_text()
    assert "tcp/127.0.0.1:" in text and "\n[network]\n" in text
    text = text.replace("tcp/127.0.0.1:", "tls/127.0.0.1:")
    text = text.replace("\n[network]\n", f'\n[network]\nrouter_config_file = "router.json5"\n'
                                         f'config_file = "{CLIENT_CONFIG}"\n', 1)
    path = lab_path.with_name("lab-tls.toml")
    path.write_text(text + '\n[network.tls]\nroot_ca_certificate = "certs/ca.pem"\n'
                           'certificate = "certs/{role}.pem"\nprivate_key = "certs/{role}.key"\n')
    return path


@pytest.mark.slow
def test_the_loopback_lab_runs_under_mtls_and_the_acl(tmp_path):
    """Every service of the loopback lab, each with its own role certificate (`{role}` in one lab
    file), through a router with the ACL `covfleet acl` generated: the robots are driven, the
    planner sees every robot, every service answers the operator's status query and the
    recorder records them all."""
    from services.lab.up import Fleet, LoopbackLab

    lab = LoopbackLab(tmp_path, robots=3, lab_name="tlslab", figure=False)  # summary.json is what is checked
    path = tls_lab_file(lab.lab_path)
    generate(path, path.parent / "certs", path.parent / "router.json5")
    lab.fleet = Fleet(path, lab.out_dir)
    lab.lab = load_lab(path)  # the test's own monitor is the operator's console ({role} = operator)
    assert lab.lab.network.tls is not None and lab.lab.network.connect[0].startswith("tls/")
    wanted = {("router", "main"), ("recorder", "main"), ("sim", "main"), ("tracker", "main"),
              ("planner", "main"), ("bridge", "r1"), ("bridge", "r2"), ("bridge", "r3")}

    def seen_and_driven() -> bool:
        """What the checks below ask of the run, so the run ends as soon as it holds."""
        snap = lab.monitor.snapshot
        if snap is None or sorted(c.robot for c in snap.robots if not c.held) != ["r1", "r2", "r3"]:
            return False
        got = {(s.service, s.instance): s.counters for s in lab.monitor.bus.query_status("covfleet/tlslab/svc/*/*/status")}
        return set(got) >= wanted and got[("planner", "main")].get("poses", 0) > 0 \
            and got[("tracker", "main")].get("truth_received", 0) > 0 \
            and all(got[("bridge", r)].get(c, 0) > 0 for r in ("r1", "r2", "r3")
                    for c in ("target_received", "pose_received", "reason_drive"))

    with lab:
        # driven and seen by all, not converged (the demo's test checks that): watched (and
        # supervised) for up to 12 s as before, ended once every check below would pass
        t_run = time.monotonic()
        deadline = t_run + 12.0
        while not lab.converged and time.monotonic() < deadline:
            lab.run(min(0.5, deadline - time.monotonic()), settle=0.5)
            if seen_and_driven():
                break
        print(f"\nmTLS lab: watched {time.monotonic() - t_run:.1f} s (converged {lab.converged})")
        snap = lab.monitor.snapshot
        assert snap is not None, "no coverage snapshot reached the operator"
        assert sorted(c.robot for c in snap.robots if not c.held) == ["r1", "r2", "r3"], snap.robots
        statuses = {(s.service, s.instance): s for s in lab.monitor.bus.query_status("covfleet/tlslab/svc/*/*/status")}
        assert set(statuses) >= wanted
        for rid in ("r1", "r2", "r3"):
            bridge = statuses[("bridge", rid)].counters
            assert bridge.get("target_received", 0) > 0 and bridge.get("pose_received", 0) > 0, bridge
            assert bridge.get("reason_drive", 0) > 0, f"bridge {rid} never drove: {bridge}"
        assert statuses[("planner", "main")].counters.get("poses", 0) > 0
        assert statuses[("tracker", "main")].counters.get("truth_received", 0) > 0

        # the operator's console through the ACL: `covfleet status` sees every token, and
        # `covfleet estop` stops every robot; the same command from a bridge's machine is denied
        from common.wire.keys import all_robots_key
        from common.wire.messages import WheelCommand
        reasons: list[tuple[float, str, str]] = []
        lab.monitor.bus.subscribe(all_robots_key("tlslab", "cmd"), WheelCommand,
                                  lambda c, _k: reasons.append((time.monotonic(), c.robot, c.reason)))

        def cli(*args: str, role: str = "operator") -> subprocess.CompletedProcess:
            return subprocess.run([sys.executable, "-m", "services.cli", *args, "--config", str(path)],
                                  capture_output=True, text=True, timeout=60,
                                  env={**os.environ, "RUST_LOG": "error", "COVFLEET_ROLE": role})

        def estopped_since(t0: float) -> set[str]:
            return {r for t, r, why in list(reasons) if t >= t0 and why == "estop"}

        out = cli("status", "--json", "--timeout", "2")
        assert out.returncode == 0, out.stderr
        alive = {"/".join(key.split("/")[-2:]) for key in json.loads(out.stdout)["alive"]}
        assert alive >= {"router/main", "recorder/main", "sim/main", "tracker/main", "planner/main",
                         "bridge/r1", "bridge/r2", "bridge/r3"}, alive
        t_spoof = time.monotonic()
        spoof = cli("estop", "--reason", "spoofed", role="bridge-r2")
        print(f"\n`covfleet estop` with bridge-r2's certificate: exit {spoof.returncode}, {spoof.stdout.strip()!r}")
        time.sleep(1.5)
        assert estopped_since(t_spoof) == set(), "an e-stop from a bridge's certificate reached the bridges"
        t_stop = time.monotonic()
        out = cli("estop", "--reason", "operator test")
        assert out.returncode == 0, out.stderr
        assert wait_until(lambda: estopped_since(t_stop) == {"r1", "r2", "r3"}, 5.0), estopped_since(t_stop)
        assert cli("estop", "--release").returncode == 0
    assert lab.summary["messages_recorded"] > 100, lab.summary
    assert all(code == 0 for code in lab.exit_codes.values()), lab.exit_codes


# ----------------------------------------------------------------------------- make-certs.sh
def _x509(path: Path, *args: str) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", *args], capture_output=True, text=True,
                          check=True).stdout


def test_make_certs_one_certificate_per_role_cn_is_the_role(tmp_path):
    make_certs(tmp_path, "router", "bridge-r7")
    for role in ("router", "bridge-r7"):
        assert _x509(tmp_path / f"{role}.pem", "-subject", "-nameopt", "sep_comma_plus_space").strip().endswith(f"CN={role}")
        verify = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca.pem"), str(tmp_path / f"{role}.pem")],
                                capture_output=True, text=True)
        assert verify.returncode == 0, verify.stdout + verify.stderr
        assert (tmp_path / f"{role}.key").stat().st_mode & 0o777 == 0o640
    san = _x509(tmp_path / "router.pem", "-ext", "subjectAltName")
    assert "DNS:localhost" in san and "IP Address:127.0.0.1" in san
    # a later run adds a role with the same CA: the earlier certificates stay valid
    ca_before = (tmp_path / "ca.pem").read_bytes()
    make_certs(tmp_path, "bridge-r8")
    assert (tmp_path / "ca.pem").read_bytes() == ca_before
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca.pem"), str(tmp_path / "bridge-r7.pem"),
                             str(tmp_path / "bridge-r8.pem")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_make_certs_refuses_a_bad_role_name(tmp_path):
    res = subprocess.run(["sh", str(MAKE_CERTS), "-d", str(tmp_path), "bridge r1"], capture_output=True, text=True)
    assert res.returncode == 2 and "bridge r1" in res.stderr
    assert not (tmp_path / "ca.pem").exists()


@pytest.mark.parametrize("field", ["root_ca_certificate", "certificate", "private_key"])
def test_a_missing_certificate_file_is_refused_naming_the_field(tmp_path, field):
    make_certs(tmp_path / "certs", "router")
    tls = {"root_ca_certificate": "certs/ca.pem", "certificate": "certs/router.pem", "private_key": "certs/router.key"}
    tls[field] = "certs/missing.pem"
    path = tmp_path / "lab.toml"
    port = free_port()
    path.write_text(f'name = "{LAB}"\n[network]\nrouter_listen = ["tls/127.0.0.1:{port}"]\n'
                    f'connect = ["tls/127.0.0.1:{port}"]\n[network.tls]\n'
                    + "".join(f'{k} = "{v}"\n' for k, v in tls.items()))
    router = subprocess.run([sys.executable, "-m", "services.cli", "router", "--config", str(path)],
                            capture_output=True, text=True, timeout=60, env={**os.environ, "RUST_LOG": "error"})
    # the router as a process (its unit's exit status), the operator's command through the same main()
    for command, res in ((["router"], router),
                         (["status"], covfleet_in_process("status", "--timeout", "0.5", "--config", str(path)))):
        assert res.returncode == 2, (command, res.stderr)
        assert f"network.tls.{field}" in res.stderr and "certs/missing.pem" in res.stderr, res.stderr


def test_a_tls_endpoint_without_certificates_is_refused_with_the_reason(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(f'name = "{LAB}"\n[network]\nconnect = ["tls/127.0.0.1:{free_port()}"]\n')
    res = subprocess.run([sys.executable, "-m", "services.cli", "status", "--config", str(path)],
                         capture_output=True, text=True, timeout=60, env={**os.environ, "RUST_LOG": "error"})
    assert res.returncode == 2, res.stderr
    assert "[network.tls]" in res.stderr and "is TLS" in res.stderr, res.stderr


# ----------------------------------------------------------------------------- the generated ACL itself
def _grants(config: dict | None = None) -> list[tuple[str, str, str, str]]:
    """(certificate CN, flow, message, key expression) of every allow rule of a router config
    (default: the shipped deploy/zenoh/router.json5)."""
    import json as _json
    if config is None:
        acl = _json.loads(zenoh.Config.from_file(str(ROUTER_CONFIG)).get_json("access_control"))
    else:
        acl = config["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    cns = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    for s in acl["subjects"]:  # roles are certificate names only, never unauthenticated zids/interfaces
        assert not s.get("zids") and not s.get("interfaces") and not s.get("usernames"), s
    out = []
    for policy in acl["policies"]:
        for rule_id in policy["rules"]:
            rule = rules[rule_id]
            assert rule["permission"] == "allow", rule
            for subject in policy["subjects"]:
                for cn in cns[subject]:
                    for flow in rule["flows"]:
                        for message in rule["messages"]:
                            for ke in rule["key_exprs"]:
                                out.append((cn, flow, message, ke))
    return out


def _touches(ke: str, concrete: str) -> bool:
    return zenoh.KeyExpr(ke).intersects(zenoh.KeyExpr(concrete))


def test_the_shipped_router_config_is_the_one_generated_from_the_shipped_lab_file():
    res = cli("acl", "--config", str(REPO / "deploy" / "lab.toml"))
    assert res.returncode == 0, res.stderr
    assert ROUTER_CONFIG.read_text() == res.stdout, \
        "deploy/zenoh/router.json5 is stale: covfleet acl --config deploy/lab.toml --out deploy/zenoh/router.json5"


@pytest.mark.parametrize("robots", [["r1", "r2", "r3"], ["a", "b", "r1", "r10", "x_7"]])
def test_the_generated_acl_grants_each_key_only_to_its_role(robots):
    """Static check of the ACL for a lab file's robots: who may put targets, poses, the e-stop and
    each robot's cmd/state; every role of the lab may subscribe; no sim role unless asked."""
    from common.files.lab import parse_lab
    from services.lab.acl import router_config

    lab = parse_lab({"name": "lab", "robots": [{"id": r, "marker": 10 + k} for k, r in enumerate(robots)]})
    config = router_config(lab)
    assert config["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    grants = _grants(config)
    cns = {cn for cn, *_ in grants}
    assert cns == {"router", "planner", "tracker", "recorder", "operator", *(f"bridge-{r}" for r in robots)}
    assert "sim" in {cn for cn, *_ in _grants(router_config(lab, sim=True))}
    puts = [(cn, ke) for cn, flow, msg, ke in grants if flow == "ingress" and msg in ("put", "delete")]
    for cn, ke in puts:
        assert ke.startswith("covfleet/lab/"), ke
        if _touches(ke, "covfleet/lab/robot/*/target") or _touches(ke, "covfleet/lab/planner/cells"):
            assert cn == "planner", (cn, ke)
        if _touches(ke, "covfleet/lab/robot/*/pose"):
            assert cn == "tracker", (cn, ke)
        if _touches(ke, "covfleet/lab/fleet/estop"):
            assert cn == "operator", (cn, ke)
        for kind in ("cmd", "state"):
            for rid in robots + ["r99"]:
                if _touches(ke, f"covfleet/lab/robot/{rid}/{kind}"):
                    assert cn == f"bridge-{rid}", (cn, ke)
    for rid in robots:  # every robot of the lab file has a bridge role that may drive it
        assert (f"bridge-{rid}", f"covfleet/lab/robot/{rid}/cmd") in puts
        assert (f"bridge-{rid}", f"covfleet/lab/robot/{rid}/state") in puts
    for cn in cns:  # everyone may subscribe to and receive everything of the lab
        assert (cn, "ingress", "declare_subscriber", "covfleet/lab/**") in grants
        assert (cn, "egress", "put", "covfleet/lab/**") in grants
    queries = {cn for cn, flow, msg, ke in grants if flow == "ingress" and msg == "query"
               and ke != "covfleet/lab/svc/router/*/status"}  # everyone: the router's (doctor's clock check)
    assert queries == {"operator"}
