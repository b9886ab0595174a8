"""The loopback lab's world: emulated AmigoBots on pseudo-terminals plus their true poses.

Each robot of the lab file gets an AmigoBot emulator on a pty whose path is the robot's
`port` (all ports must share one folder; the emulator keeps a stable symlink there, as
/dev/serial/by-id does). The bridges open those ports exactly as they would open a USB
adapter. The true floor poses are published on covfleet/<lab>/sim/truth for the synthetic
camera, which is the only way the rest of the system learns where the robots are.

Faults for tests (a queryable on covfleet/<lab>/svc/sim/main/fault, parameters):
  robot=<id>;silent=<s>      the robot stops answering for s seconds
  robot=<id>;hide=<s>        its marker is hidden from the camera for s seconds
  robot=<id>;corrupt=<frac>  corrupt that fraction of serial bytes (0 to stop)
  robot=<id>;unplug=1|0      the port disappears / comes back
  robot=<id>;battery=<V>     its SIPs report this battery voltage from now on (0 to 25.5 V)
  robot=<id>;stall=<s>       an obstacle: its wheels stall whenever it drives, for s seconds
  robot=<id>;motors=0|1      the Motors button: motor power off / on
"""
from __future__ import annotations

import math
import os
import threading
import time

from common.wire.keys import contact_key, status_key, truth_key
from common.files.lab import LabConfig, LabConfigError
from common.wire.messages import Contact, TruePose, TruePoses, now_ns

TRUTH_PERIOD = 0.02  # s: 50 Hz, faster than any camera the synthetic tracker imitates


def initial_poses(lab: LabConfig) -> dict[str, tuple[float, float, float]]:
    """Start poses: lab.sim.initial_poses, the others bunched about Ω's centroid with no two
    bodies in contact and none across the wall (common.bodies.spread_start_poses)."""
    from common.bodies import pose_problems, spread_start_poses

    region = lab.region_polygon()
    out = {}
    for r in lab.robots:
        if r.id in lab.sim.initial_poses:
            out[r.id] = tuple(float(v) for v in lab.sim.initial_poses[r.id])
    for rid, (x, y, _) in out.items():
        if not region.contains((x, y)):
            raise LabConfigError(f"sim.initial_poses.{rid} = ({x}, {y}) is outside the region")
    bodies = {r.id: r.body.body() for r in lab.robots}
    problems = pose_problems(out, bodies, region)
    if problems:
        raise LabConfigError("sim.initial_poses: " + "; ".join(problems))
    rest = [r.id for r in lab.robots if r.id not in out]
    if rest:
        given = list(out)
        try:
            spread = spread_start_poses(region, [bodies[i] for i in given + rest], first=[out[i] for i in given])
        except ValueError as exc:
            raise LabConfigError(str(exc)) from None
        out.update(zip(rest, spread[len(given):]))
    return {r.id: out[r.id] for r in lab.robots}


def pty_layout(lab: LabConfig) -> tuple[str, dict[str, str]]:
    """(folder, robot id -> pty name) from the robots' ports; refuses ports in different folders."""
    folders = {os.path.dirname(os.path.abspath(str(lab.resolve(r.port)))) for r in lab.robots}
    if len(folders) != 1:
        raise LabConfigError(f"robots.port: the emulated robots' ports must share one folder, got {sorted(folders)}")
    names = {r.id: os.path.basename(r.port) for r in lab.robots}
    if len(set(names.values())) != len(names):
        raise LabConfigError("robots.port: two robots share a port")
    return folders.pop(), names


class World:
    """The fleet of emulators and the marker occlusions of the synthetic camera."""

    def __init__(self, lab: LabConfig) -> None:
        from services.robot_bridge.emulator import EmulatorFleet

        if not lab.robots:
            raise LabConfigError("robots: the simulator needs at least one [[robots]] entry")
        self.lab = lab
        folder, names = pty_layout(lab)
        self._made_folder = folder if not os.path.isdir(folder) else None  # removed again by stop()
        os.makedirs(folder, exist_ok=True)
        poses = initial_poses(lab)
        self.ids = [r.id for r in lab.robots]
        from services.sim.contact import ContactModel

        # every body on the floor, robots and wall, checked at each integration step
        self.contacts = ContactModel({names[r.id]: r.body.body() for r in lab.robots},
                                     {names[r.id]: r.id for r in lab.robots}, lab.region_polygon())
        self.fleet = EmulatorFleet([poses[i] for i in self.ids], labels=[names[i] for i in self.ids],
                                   directory=folder, subclass=lab.sim.subclass, wall=lab.region_polygon(),
                                   contact=self.contacts)
        self.by_id = dict(zip(self.ids, self.fleet.robots))
        self.hidden_until: dict[str, float] = {}

    def start(self) -> "World":
        self.fleet.start()
        return self

    def stop(self) -> None:
        self.fleet.stop()
        if self._made_folder is not None:
            try:
                os.rmdir(self._made_folder)  # only if empty: the symlinks went with the emulators
            except OSError:
                pass

    def truth(self) -> TruePoses:
        """True poses of every robot whose marker the camera can see now."""
        now = time.monotonic()
        poses = []
        for rid, robot in self.by_id.items():
            if self.hidden_until.get(rid, 0.0) > now:
                continue
            x, y, th = robot.true_pose()
            poses.append(TruePose(robot=rid, x=x, y=y, theta=th))
        return TruePoses(stamp=now_ns(), poses=poses)

    def apply_fault(self, params: dict[str, str]) -> str:
        """Apply one fault request (see the module docstring); returns what was done."""
        rid = params.get("robot", "")
        if rid not in self.by_id:
            raise ValueError(f"robot={rid!r}: no such robot (have {', '.join(self.ids)})")
        robot = self.by_id[rid]
        # every value checked before any is applied: a refused request changes nothing
        limits = {"silent": math.inf, "hide": math.inf, "corrupt": 1.0, "battery": 25.5,  # SIP byte: 0.1 V
                  "stall": math.inf}
        value = {name: _fault_number(params, name, 0.0, high) for name, high in limits.items() if name in params}
        unplug = params["unplug"] not in ("0", "false") if "unplug" in params else None
        motors = params["motors"] not in ("0", "false") if "motors" in params else None
        if not value and unplug is None and motors is None:
            raise ValueError("give one of silent=, hide=, corrupt=, unplug=, battery=, stall=, motors=")
        done = []
        if "silent" in value:
            robot.silent_for(value["silent"])
            done.append(f"silent {params['silent']} s")
        if "hide" in value:
            self.hidden_until[rid] = time.monotonic() + value["hide"]
            done.append(f"hidden {params['hide']} s")
        if "corrupt" in value:
            robot.corrupt_fraction = value["corrupt"]
            done.append(f"corrupt {params['corrupt']}")
        if "battery" in value:  # volts the robot's SIPs report from now on
            robot.battery_volts = value["battery"]
            done.append(f"battery {params['battery']} V")
        if "stall" in value:  # an obstacle against the robot: its wheels stall while it pushes
            robot.blocked_until = time.monotonic() + value["stall"]
            done.append(f"blocked {params['stall']} s")
        if motors is not None:
            robot.set_motors(motors)
            done.append("motors on" if motors else "motors off")
        if unplug is not None:
            (robot.disappear if unplug else robot.reappear)()
            done.append("unplugged" if unplug else "plugged in")
        return f"{rid}: " + ", ".join(done)


def _fault_number(params: dict[str, str], name: str, low: float, high: float) -> float:
    """The fault parameter `name` as a number in [low, high]; ValueError naming it otherwise."""
    try:
        value = float(params[name])
    except ValueError:
        raise ValueError(f"{name}={params[name]!r}: not a number") from None
    if not low <= value <= high:  # also refuses nan
        raise ValueError(f"{name}={params[name]!r}: must be between {low:g} and {high:g}")
    return value


def run(args) -> int:
    import zenoh

    from services.service import Service, load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    world = World(lab)
    world.start()
    try:
        with Service("sim", "main", lab, config={"robots": len(world.ids)}) as svc:
            for rid, robot in world.by_id.items():
                print(f"robot {rid}: {robot.pty_path} -> {robot.device_path}", flush=True)
            pub = svc.bus.publisher(truth_key(lab.name), TruePoses)
            fault_key = status_key(lab.name, "sim", "main").rsplit("/", 1)[0] + "/fault"
            lock = threading.Lock()

            def on_fault(query: zenoh.Query) -> None:
                params = dict(query.parameters)
                try:
                    with lock:
                        msg = world.apply_fault(params)
                    svc.counters["faults"] += 1
                    svc.log.warning("fault injected: %s", msg)
                    query.reply(fault_key, msg)
                except Exception as exc:
                    query.reply_err(str(exc))

            svc.bus.declare_queryable(fault_key, on_fault)

            contact_pub = svc.bus.publisher(contact_key(lab.name), Contact)
            svc.add_counters(lambda: {"contacts": world.contacts.count, "contacts_open": world.contacts.open_contacts,
                                      "contact_refused_steps": world.contacts.refused_steps})

            logged: set[tuple[str, str, int]] = set()

            def step(_k: int) -> None:
                pub.put(world.truth())
                svc.counters["truth_published"] += 1
                for c in world.contacts.drain(time.monotonic()):
                    contact_pub.put(c)
                    key = (c.a, c.b, c.started)
                    if key not in logged:  # once when it starts, once when it ends
                        logged.add(key)
                        svc.log.warning("contact: %s and %s touch at (%.3f, %.3f) m", c.a, c.b, c.x, c.y)
                    if c.ended:
                        logged.discard(key)
                        svc.log.warning("contact: %s and %s apart again after %.2f s, deepest %.4f m", c.a, c.b,
                                        c.duration, c.depth)

            svc.run_periodic(TRUTH_PERIOD, step)
    finally:
        world.stop()
    return 0
