"""The parts a bench's in-process Bridge stands on (bench/bridge_path.py, bench/bridge_instructions.py):
a Zenoh config for a session alone in this process (no listen, connect or scouting: nothing
leaves it), an emulated AmigoBot at (-0.7, 0, 0) on its pty, and an AmigoLink to it with the lab
file's bridge settings. The project's modules come from whichever tree is first on sys.path (a
bench run against another checkout puts that one there), so this module sets no path itself."""
from __future__ import annotations


def isolated_config():
    """A zenoh.Config of a peer that listens and connects nowhere, scouting off."""
    import zenoh

    conf = zenoh.Config()
    for k, v in (("mode", '"peer"'), ("listen/endpoints", "[]"), ("connect/endpoints", "[]"),
                 ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        conf.insert_json5(k, v)
    return conf


def emulated_robot_and_link(lab, **link_args):
    """(EmulatedRobot started at (-0.7, 0, 0), AmigoLink to its pty, not yet connected);
    link_args: AmigoLink's further keywords (e.g. longer timeouts under valgrind)."""
    from services.robot_bridge.emulator import EmulatedRobot
    from services.robot_bridge.link import AmigoLink

    emu = EmulatedRobot("robot0", initial_pose=(-0.7, 0.0, 0.0)).start()
    link = AmigoLink(emu.pty_path, baud=9600, motion=lab.bridge.motion, v_max=lab.bridge.v_max,
                     omega_max=lab.bridge.omega_max, keepalive=lab.bridge.keepalive,
                     switch_baud=lab.bridge.switch_baud, **link_args)
    return emu, link
