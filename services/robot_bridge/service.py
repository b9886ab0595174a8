"""The bridge: one process per robot, between the bus and the robot's serial port.

Target + pose -> the chapter's feedback law -> ARCOS velocity commands, through AmigoLink,
which drives a real AmigoBot and the loopback lab's emulator alike. Every command it sends is
published on robot/<id>/cmd with its reason; the robot's SIP state on robot/<id>/state.

Commands are computed the moment a pose arrives (lowest latency from the camera) and at
least every bridge.period by a safety tick, so a pose or target that stops arriving turns into
zero velocity within the timeouts even when nothing else happens. An e-stop is acted on at
once: E_STOP to the robot, then zero until it is released.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import replace

from pydantic import ValidationError

from common.files.lab import LabConfig, stop_margin
from common.trust.clock import ByteBudget, EStopGate, KeyedRateGate, RateGate, link_bytes_per_s
from common.wire.keys import all_robots_key, cmd_key, estop_key, pose_key, state_key, target_key, teleop_key
from common.wire.messages import EStop, RobotPose, RobotState, Target, TeleopCommand, WheelCommand, now_ns
from services.robot_bridge.arcos import RobotConfig
from services.robot_bridge.guard import BridgeGuard
from services.robot_bridge.health import RobotGuard
from services.robot_bridge.robot import RobotLink
from services.robot_bridge.safety import BridgeController, DriveDecision
from services.stage_times import StageTimes

CONNECT_RETRY = 1.0  # s between connection attempts while the robot does not answer
DEFAULT_DECEL_MM_S2 = 500       # AmigoBot FLASH TRANSDECEL when no CONFIGpac says otherwise
DEFAULT_ROT_DECEL_DEG_S2 = 300  # AmigoBot FLASH ROTDECEL
# bytes on the wire of one velocity command (ARCOS: 3 header + id + argtype + 2 + 2 checksum):
# VEL + RVEL, or one VEL2; and of E_STOP (no argument)
CMD_BYTES = {"vel_rvel": 18, "vel2": 9}
ESTOP_BYTES = 6
NEIGHBOUR_CHANNEL = 4096  # neighbour pose samples Zenoh holds between two takes (run())
SIP_SPEED_FRESH = 0.5  # s: a SIP older than this says nothing about the robot's speed now (no prediction)
# s the shutdown record waits for a command being written (Bridge.shutdown): two serial writes
# at pyserial's write_timeout (1 s, link.py), act's behind the keep-alive's
SHUTDOWN_WAIT = 2.0


class Bridge:
    """The bridge's state machine; run() wires it to Zenoh and the serial link."""

    def __init__(self, lab: LabConfig, robot_id: str, link: RobotLink, publish_cmd, publish_state, log) -> None:
        self.lab = lab
        self.robot = lab.robot(robot_id)
        self.controller = BridgeController(self.robot.id, lab.region_polygon(), self.robot.uncertainty, lab.bridge,
                                           frame_period=1.0 / lab.tracker.fps, stop_margin=stop_margin(lab))
        # the serial link's budget: what 8N1 at the robot's baud carries, a share of it for commands
        self.cmd_bytes = CMD_BYTES[lab.bridge.motion]
        self.budget = ByteBudget(lab.bridge.serial_share * link_bytes_per_s(self.robot.baud), 4 * self.cmd_bytes)
        self.last_sent_moving = False
        self.link = link
        self.publish_cmd = publish_cmd
        self.publish_state = publish_state
        self.log = log
        self.lock = threading.Lock()
        self.last_act = 0.0
        self.estopped = False
        self.link_status = "connecting"
        # set by shutdown, before the link's clean close, whose "down" is not a loss; from then
        # on nothing is commanded or recorded (the shutdown record is the last)
        self.closing = False
        self.status_lock = threading.Lock()  # link_status and its connect record change together
        self.record_lock = threading.Lock()  # a cmd record's seq and its put (_publish)
        self.record_seq = 0
        # link losses and reconnects are the link's own counters (link_* in the status)
        self.counters = {"commands": 0, "commands_not_sent": 0, "commands_throttled": 0, "poses": 0, "targets": 0,
                         "estops": 0}
        self.reasons: dict[str, int] = {}
        self.times = StageTimes()  # pose -> command latency parts, on the status (bench/latency.py)
        self._logged_rejections: set[str] = set()
        self.health = RobotGuard(self.robot.id, lab.bridge)  # battery, stall, motors, teleop
        # bodies: every driving command kept off the other robots and the wall
        self.guard = BridgeGuard(lab, robot_id) if lab.bridge.collision_guard else None
        # the neighbours' poses for the guard, queued in Zenoh and taken here (drained delivery,
        # run()): by the guard when a command reads them (BridgeGuard.take_poses), after each
        # command (BridgeGuard.settle) and at each tick; None: they come by callback
        self.take_neighbours: Callable[[], int] | None = None

    def _log_new_rejections(self) -> None:
        # a well-formed message the safety rules refuse is counted by the controller; say so once per kind
        for kind, n in self.controller.rejected.items():
            if n and kind not in self._logged_rejections:
                self._logged_rejections.add(kind)
                self.log.warning("refused %s (logged once; the status counts rejected_%s)", kind.replace("_", " "), kind)

    def set_braking(self, config: RobotConfig | None) -> None:
        """Decelerations for the feedback law (m/s², rad/s²): the lab file's, else the robot's
        CONFIGpac (mm/s², deg/s²; 0 or no CONFIGpac: unknown), else the AmigoBot FLASH defaults."""
        ctl = self.controller
        if self.lab.bridge.decel is None:
            ctl.decel = ((config and config.transdecel) or DEFAULT_DECEL_MM_S2) / 1000.0
        if self.lab.bridge.rot_decel is None:
            ctl.rot_decel = math.radians((config and config.rotdecel) or DEFAULT_ROT_DECEL_DEG_S2)
        self.log.info("feedback law braking at %.2f m/s², %.0f deg/s²", ctl.decel, math.degrees(ctl.rot_decel))
        if self.guard is not None:
            self.guard.set_decel(ctl.decel)

    # -- inputs ------------------------------------------------------------------
    def on_pose(self, pose: RobotPose, key: str) -> None:
        received, cpu = time.perf_counter(), time.thread_time()
        receive_ns = now_ns()
        # the neighbours' poses queued meanwhile: taken by the guard if this command reads one,
        # else after the command (BridgeGuard.settle, last), so a parked robot's bytes do not wait
        # for a frame's other poses to be decoded
        with self.lock:
            kept = self.controller.on_pose(pose, receive_ns, time.monotonic())
        if kept:
            self._act()  # the command first; the bookkeeping below is off the path to the robot
            self.times.add("received_to_written", time.perf_counter() - received)
            self.times.add("received_to_written_cpu", time.thread_time() - cpu)  # the rest: waiting for a core
            # capture -> here, by this clock (the sender's offset estimated, common/trust/clock.py)
            origin = self.controller.poses.origin(self.robot.id, receive_ns)
            self.times.add("capture_to_received", max(0.0, (receive_ns - origin) / 1e9))
            self.counters["poses"] += 1
        else:
            self._log_new_rejections()
        if self.guard is not None:
            self.guard.settle()

    def on_target(self, target: Target, key: str) -> None:
        with self.lock:
            if self.controller.on_target(target, now_ns()):
                self.counters["targets"] += 1
            else:
                self._log_new_rejections()

    def on_estop(self, estop: EStop, key: str) -> None:
        with self.lock:
            changed = self.controller.on_estop(estop, now_ns())
        if changed:  # only a change is acted on: a flood of e-stops never floods the serial port
            self.act()
        else:
            self._log_new_rejections()

    def on_neighbour_command(self, cmd: WheelCommand, key: str) -> None:
        """A neighbour's cmd record (on Zenoh's receiving thread): timed at its receipt by the
        guard's hold clocks, then the neighbours' poses queued by now, the pose that record was
        computed from among them: taken on this thread, warm and awake, instead of by the next
        tick's (asleep until then) or the next own pose's, and nearer their arrival."""
        self.guard.on_command(cmd, key)
        if self.take_neighbours is not None:
            self.take_neighbours()

    def on_teleop(self, cmd: TeleopCommand, key: str) -> None:
        self.health.on_teleop(cmd, time.monotonic(), now_ns())

    def on_link(self, up: bool, reason: str) -> None:
        """The link's reader thread says the link went down or came back. Its record goes out
        under self.lock, then record_lock, as act's are ordered (act takes record_lock before it
        lets self.lock go): a command the robot got before the loss, whose record act is still
        putting, must not be recorded after this link_lost. No deadlock: the reader thread holds
        none of the link's locks when it calls this (AmigoLink._set_up), and act, which holds
        self.lock while it writes, waits only for the link's write lock and then record_lock,
        whose holder waits for nothing but its put; the order is always status_lock, then
        self.lock, then record_lock (act takes status_lock, in _note_reconnect, before
        self.lock, never inside it)."""
        if self.closing:
            self.link_status = "closed"
            return
        if not up:
            with self.status_lock:
                self.link_status = "lost"
            self.log.warning("link to %s lost: %s", self.robot.port, reason)
            with self.lock:
                self._publish(DriveDecision(0.0, 0.0, "link_lost"), 0.0, 0.0)
        else:
            self._note_reconnect()

    def _note_reconnect(self) -> None:
        """Publish the `connect` record (AmigoLink has sent zero velocity first) once per
        reconnect, before any command computed on the new link: a pose can reach act() between
        the link coming up and its on_link callback, and the record must not trail that command."""
        with self.status_lock:
            if self.link_status == "up":
                return
            self.link_status = "up"
            with self.lock:      # in the order of act's records too (on_link's docstring)
                if not self.closing:
                    self._publish(DriveDecision(0.0, 0.0, "connect"), 0.0, 0.0)

    # -- output ------------------------------------------------------------------
    def act(self) -> None:
        """Decide and send one command now; then the neighbours' poses its guard did not take."""
        try:
            self._act()
        finally:
            if self.guard is not None:
                self.guard.settle()

    def _act(self) -> None:
        if self.link.link_up and self.link_status == "lost":
            self._note_reconnect()
        st = self.link.state
        fresh = st is not None and self.link.link_up and time.monotonic() - st.received_at < SIP_SPEED_FRESH
        with self.lock:
            if self.closing:
                return   # shut down: its record was the last (shutdown)
            now, velocity = now_ns(), ((st.v, st.omega) if fresh else None)
            # health and teleop first, so a teleop command goes through the collision guard too
            decision = self.health.apply(self.controller.decide(now, velocity), self.controller,
                                         st if fresh else None, now, time.monotonic(), velocity)
            if self.guard is not None:
                decision = self.guard.apply(decision, self.controller, now, velocity)
            if decision.reason == "region":
                self._log_new_rejections()
            engaged = decision.reason == "estop"
            mono = time.monotonic()
            moving = decision.v != 0.0 or decision.omega != 0.0
            if engaged and not self.estopped:
                self.counters["estops"] += 1
                self.link.estop()
                self.budget.spend(mono, ESTOP_BYTES)
            elif not self.budget.allows(mono, self.cmd_bytes) and (moving or not self.last_sent_moving):
                # the link carries no more: this command waits for the next pose or tick (a stop
                # that follows motion always goes, borrowing from the budget)
                self.counters["commands_throttled"] += 1
                return
            self.estopped = engaged
            sent = self.link.set_velocity(decision.v, decision.omega)
            written = now_ns()   # the record's stamp: when the bytes were written, not when its put had its turn
            self.budget.spend(mono, self.cmd_bytes)
            self.last_sent_moving = moving and sent.sent
            self.last_act = mono
            if not sent.sent:
                # nothing reached the robot (link down): report that, never a motion that was not sent
                self.counters["commands_not_sent"] += 1
                decision = DriveDecision(0.0, 0.0, "link_lost", decision.pose_stamp, decision.target_seq)
                sent = replace(sent, v=0.0, omega=0.0, left=0.0, right=0.0)
            else:
                self.counters["commands"] += 1
            self.reasons[decision.reason] = self.reasons.get(decision.reason, 0) + 1
            # the pose callback's act and the tick's act race, and a record put after the lock
            # was released could follow a later command's (a "drive" record after the "estop"
            # the robot got last): the record's own lock is taken before this one is let go, so
            # the records go out in the order the robot got the commands, while the next
            # command (an e-stop's, a tick's) or a target need not wait for this record's put
            self.record_lock.acquire()
        try:
            self._put_record(written, decision, sent.left, sent.right, sent.v, sent.omega)
        finally:
            self.record_lock.release()

    def _publish(self, d: DriveDecision, left: float, right: float, *, v: float | None = None,
                 omega: float | None = None, wait: float = -1) -> bool:
        """Put one cmd record; False when a put in progress held it longer than `wait` s (-1: no bound)."""
        # seq and put together (innermost lock, taken nowhere else but where act hands it over
        # from self.lock): the records' seq in the order they are put, so the other bridges see
        # a lost record as a gap (HeldClocks)
        if not self.record_lock.acquire(timeout=wait):
            return False
        try:
            self._put_record(now_ns(), d, left, right, d.v if v is None else v, d.omega if omega is None else omega)
        finally:
            self.record_lock.release()
        return True

    def _put_record(self, stamp: int, d: DriveDecision, left: float, right: float, v: float, omega: float) -> None:
        """The next cmd record, stamped `stamp` (ns, this clock), put; the caller holds record_lock."""
        self.record_seq += 1
        self.publish_cmd(WheelCommand(stamp=stamp, robot=self.robot.id, v=v, omega=omega, left=left, right=right,
                                      reason=d.reason, pose_stamp=d.pose_stamp, target_seq=d.target_seq,
                                      seq=self.record_seq))

    def shutdown(self, wait: float = SHUTDOWN_WAIT) -> bool:
        """The bridge's last record, `shutdown`, before the link's clean close. Under self.lock
        and record_lock, as every other record is ordered, so it follows the record of the
        command the robot got last (act holds record_lock from before it lets self.lock go
        until its record is put); no
        command is sent or recorded after it (closing). A command whose write (the serial port,
        or its record's put) does not end within `wait` s cannot hold the shutdown: the record
        then goes out without the lock (before that command's record, which may still follow),
        or not at all when the put itself is what is stuck; either is logged. True: in order."""
        deadline = time.monotonic() + wait
        locked = self.lock.acquire(timeout=wait)
        try:
            self.closing = True
            put = self._publish(DriveDecision(0.0, 0.0, "shutdown"), 0.0, 0.0,
                                wait=max(0.0, deadline - time.monotonic()))
        finally:
            if locked:
                self.lock.release()
        if not put:
            self.log.warning("shutdown record not put: a cmd record's put has not ended in %.1f s", wait)
        elif not locked:
            self.log.warning("shutdown record put out of order: a command being written held the bridge "
                             "for more than %.1f s (its record may follow)", wait)
        return locked and put

    def tick(self) -> None:
        """Safety tick: act if nothing was sent for a period; publish the robot's state."""
        if self.take_neighbours is not None:
            self.take_neighbours()  # no own pose for a while: the neighbours' still must not wait
        if time.monotonic() - self.last_act >= self.lab.bridge.period * 0.9:
            self.act()
        health = self.health.health_fields()
        try:
            state = self.state_message(health)   # one model, not built and then copied with these
        except ValidationError:
            # a value the model refuses (the thresholds are kept within its range, health.py) is
            # published as it always was, unvalidated: receivers count it as a schema error
            state = self.state_message().model_copy(update=health)
        self.publish_state(state)

    def clock_counters(self) -> dict[str, int]:
        """The pose and target senders' clock offsets as seen here (µs; common/trust/clock.py)."""
        now = now_ns()
        out = {}
        for name, est in (("pose", self.controller.pose_offset(now)),
                          ("target", self.controller.target_channel.estimate(now))):
            if est.offset is not None:
                out[f"clock_offset_{name}_us"] = est.offset // 1000
                out[f"clock_spread_{name}_us"] = (est.spread or 0) // 1000
        return out

    def state_message(self, health: dict | None = None) -> RobotState:
        """The robot's state now; `health`: RobotState's health fields (RobotGuard.health_fields)."""
        st = self.link.state
        c = self.link.counters
        link = "up" if self.link.link_up else ("connecting" if self.link_status == "connecting" else "lost")
        with self.lock:  # on_estop changes them on Zenoh's thread
            verdicts = list(self.controller.verdicts.values())
        common = dict(stamp=now_ns(), robot=self.robot.id, link=link, sip_count=c.sips, bad_packets=c.bad_checksums,
                      reconnects=c.reconnects, commands_sent=self.counters["commands"],
                      estops=verdicts, **(health or {}))
        if st is None:
            return RobotState(**common)
        sonar = [max(0.0, st.sonar[k]) for k in sorted(st.sonar)][:32]
        return RobotState(x=st.x, y=st.y, theta=st.theta, left_speed=st.left, right_speed=st.right,
                          battery=max(0.0, st.battery), left_stalled=st.left_stalled,
                          right_stalled=st.right_stalled, motors_enabled=st.motors_enabled, sonar=sonar,
                          **common)


def run(args) -> int:
    from common.errors import UsageError
    from services.robot_bridge.link import AmigoLink, LinkError
    from services.service import Service, load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    robot = lab.robot(args.robot)
    lab.region_polygon()
    port = str(lab.resolve(robot.port))
    if not os.path.exists(port):
        raise UsageError(f"robots[{robot.id}].port = {robot.port!r}: no such serial port (is the robot's USB "
                         f"adapter plugged in? `ls /dev/serial/by-id/` lists them)")
    with Service("bridge", robot.id, lab, config={"port": port, "motion": lab.bridge.motion,
                                                  "v_max": lab.bridge.v_max, "omega_max": lab.bridge.omega_max}) as svc:
        cmd_pub = svc.bus.publisher(cmd_key(lab.name, robot.id), WheelCommand)
        state_pub = svc.bus.publisher(state_key(lab.name, robot.id), RobotState)
        holder: dict[str, Bridge] = {}
        link = AmigoLink(port, baud=robot.baud, motion=lab.bridge.motion, v_max=lab.bridge.v_max,
                         omega_max=lab.bridge.omega_max, keepalive=lab.bridge.keepalive,
                         switch_baud=lab.bridge.switch_baud,
                         on_link=lambda up, why: holder["b"].on_link(up, why) if "b" in holder else None,
                         log=lambda msg: svc.log.info("%s", msg))
        bridge = Bridge(lab, robot.id, link, cmd_pub.put, state_pub.put, svc.log)
        holder["b"] = bridge
        svc.add_counters(bridge.times.counters)
        svc.add_counters(lambda: {**bridge.counters, **{f"reason_{k}": v for k, v in bridge.reasons.items()},
                                  **{f"link_{k}": v for k, v in vars(link.counters).items()},
                                  **{f"rejected_{k}": v for k, v in bridge.controller.rejected.items()},
                                  **bridge.clock_counters()})
        svc.add_counters(bridge.health.counters)
        if bridge.guard is not None:
            svc.add_counters(bridge.guard.status_counters)
        # connect before listening, so the first command goes to a robot that already got zero
        while not svc.stop.is_set():
            try:
                ident = link.connect()  # on_link has set link_status and the link logged who answered
                bridge.set_braking(ident.config)
                th = bridge.health.health.configure(ident.config)
                svc.log.info("battery thresholds: warn %.1f V, stop %.1f V (%s)", th.warn, th.stop, th.source)
                break
            except LinkError as exc:
                svc.counters["connect_failures"] += 1
                if svc.counters["connect_failures"] in (1, 10) or svc.counters["connect_failures"] % 60 == 0:
                    svc.log.warning("%s (retrying every %.0f s)", exc, CONNECT_RETRY)
                state_pub.put(bridge.state_message())
                svc.stop.wait(CONNECT_RETRY)
        try:
            # a flood on the pose or target key is cut before decoding (counted `<name>_dropped_rate`)
            # so the e-stop never waits behind it: poses at 10x the camera's rate, targets at 10x the
            # planner's, each with a burst of 64 (what is cut could only have been dropped later).
            # An e-stop that may be an engage is never cut; releases and garbage are, beyond 100/s
            # (EStopGate, judged from the bytes): a flood of them must not delay the engage
            gates = {"pose": RateGate(0.1 / lab.tracker.fps, burst=64),
                     "target": RateGate(0.1 * lab.planner.period, burst=64), "estop": EStopGate(),
                     "teleop": RateGate(0.02, burst=16)}  # a key repeat is 30 Hz at most
            for name, key, model, cb in (("pose", pose_key(lab.name, robot.id), RobotPose, bridge.on_pose),
                                         ("target", target_key(lab.name, robot.id), Target, bridge.on_target),
                                         ("estop", estop_key(lab.name), EStop, bridge.on_estop),
                                         ("teleop", teleop_key(lab.name, robot.id), TeleopCommand, bridge.on_teleop)):
                # the e-stop on its own session: never queued behind a pose or target flood
                bus = svc.safety_bus() if name == "estop" else svc.bus
                # the own pose and the target on Zenoh's receiving thread (direct): no Python
                # thread of its own to wake and wait for a core per pose (15 Hz) and target (10 Hz).
                # A flood costs that thread the gate's few µs per sample (tests/test_time_trust.py);
                # what could make it wait here is only a full serial buffer (pyserial's
                # write_timeout) or the lock a command holds. While it waits no session of this
                # process reads (common/bus.py CLIENT_RUNTIME), the e-stop's neither, but the
                # e-stop waits for that same lock and port to engage (tests/test_bus.py).
                # (A callback's Python thread is no shelter: its channel of 256 makes Zenoh's
                # thread wait as well once it is full)
                sub = bus.subscribe(key, model, cb, gate=gates[name], direct=name in ("pose", "target"))
                svc.add_counters(lambda s=sub, n=name: {f"{n}_{k}": v for k, v in s.counters().items()})
            if bridge.guard is not None:
                # the other robots' poses, for the collision guard, gated per robot as our own
                # pose: a flood on any robot's pose key is cut before decoding in every bridge
                neighbour_gate = KeyedRateGate(0.1 / lab.tracker.fps, burst=64,
                                               keys=[pose_key(lab.name, r.id) for r in lab.robots])
                # Drained (common/bus.py SampleChannel), not a callback: a frame's neighbour poses
                # and our own copy of it woke a Python thread of their own that raced on_pose for
                # the GIL. The channel holds NEIGHBOUR_CHANNEL samples, taken at every own pose
                # and tick: a 10 000/s flood on any pose key for 0.4 s with no own pose at all
                sub = svc.bus.subscribe(all_robots_key(lab.name, "pose"), RobotPose, bridge.guard.on_pose,
                                        gate=neighbour_gate, channel=NEIGHBOUR_CHANNEL,
                                        skip_keys=[pose_key(lab.name, robot.id)])  # ours: on_pose has it
                bridge.take_neighbours = bridge.guard.take_poses = sub.drain
                svc.add_counters(lambda: {f"neighbour_pose_{k}": v for k, v in sub.counters().items()})
                # the other bridges' commands: which neighbours are held (a parked robot makes way
                # for one pinned against it, BridgeGuard.apply), gated per robot as the poses
                cmd_gate = KeyedRateGate(0.1 / lab.tracker.fps, burst=64, keys=[cmd_key(lab.name, r.id) for r in lab.robots])
                # remote_only: our own records, put on this session, would otherwise reach this
                # subscriber right after every command, only to be skipped. Direct (on Zenoh's
                # receiving thread): the hold clocks time each record at its receipt, as they
                # must, without a Python thread woken for each of the two per frame (each woke
                # and waited for a core in the window where the frame's other bridges compute)
                cmd_sub = svc.bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, bridge.on_neighbour_command,
                                            gate=cmd_gate, skip_keys=[cmd_key(lab.name, robot.id)], remote_only=True,
                                            direct=True)
                svc.add_counters(lambda: {f"neighbour_cmd_{k}": v for k, v in cmd_sub.counters().items()})
            svc.run_periodic(lab.bridge.period, lambda _k: bridge.tick())
        finally:
            bridge.shutdown()
            link.close()
    return 0
