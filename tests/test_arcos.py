"""ARCOS codec: the spec's byte strings as vectors, a fuzzed stream parser, SIP/CONFIG decoding,
15-bit odometry wrap-around for both AmigoBot conversion factors."""
from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from services.robot_bridge import arcos
from services.robot_bridge.arcos import (AMIGO, AMIGO_SH, Cmd, Odometry, PacketParser, RobotConfig,
                                         SyncIdentity, SipRaw)

H = bytes.fromhex

# (packet built by our encoder, the spec's byte string)
VECTORS = [
    ("SYNC0/PULSE", lambda: arcos.command(Cmd.PULSE), "FA FB 03 00 00 00"),
    ("SYNC1/OPEN bare", lambda: arcos.command(Cmd.OPEN), "FA FB 03 01 00 01"),
    ("SYNC2/CLOSE bare", lambda: arcos.command(Cmd.CLOSE), "FA FB 03 02 00 02"),
    ("OPEN as ARIA", lambda: arcos.command(Cmd.OPEN, 1), "FA FB 06 01 3B 01 00 02 3B"),
    ("ENABLE 1", lambda: arcos.command(Cmd.ENABLE, 1), "FA FB 06 04 3B 01 00 05 3B"),
    ("ENABLE 0", lambda: arcos.command(Cmd.ENABLE, 0), "FA FB 06 04 3B 00 00 04 3B"),
    ("VEL +200", lambda: arcos.command(Cmd.VEL, 200), "FA FB 06 0B 3B C8 00 D3 3B"),
    ("VEL -100", lambda: arcos.command(Cmd.VEL, -100), "FA FB 06 0B 1B 64 00 6F 1B"),
    ("RVEL +30", lambda: arcos.command(Cmd.RVEL, 30), "FA FB 06 15 3B 1E 00 33 3B"),
    ("RVEL -30", lambda: arcos.command(Cmd.RVEL, -30), "FA FB 06 15 1B 1E 00 33 1B"),
    ("SONAR 0", lambda: arcos.command(Cmd.SONAR, 0), "FA FB 06 1C 3B 00 00 1C 3B"),
    ("CONFIG 1", lambda: arcos.command(Cmd.CONFIG, 1), "FA FB 06 12 3B 01 00 13 3B"),
    ("HOSTBAUD 2", lambda: arcos.command(Cmd.HOSTBAUD, 2), "FA FB 06 32 3B 02 00 34 3B"),
    ("SETO", lambda: arcos.command(Cmd.SETO), "FA FB 03 07 00 07"),
    ("STOP", lambda: arcos.command(Cmd.STOP), "FA FB 03 1D 00 1D"),
    ("E_STOP", lambda: arcos.command(Cmd.E_STOP), "FA FB 03 37 00 37"),
    ("VEL2 L+200 R-100", lambda: arcos.command(Cmd.VEL2, arcos.vel2_arg(200, -100)), "FA FB 06 20 3B FB 0A 1B 45"),
    ("VEL2 L-200 R+100", lambda: arcos.command(Cmd.VEL2, arcos.vel2_arg(-200, 100)), "FA FB 06 20 1B FB 09 1B 24"),
]


@pytest.mark.parametrize("name,build,expected", VECTORS, ids=[v[0] for v in VECTORS])
def test_encoder_matches_spec_bytes(name, build, expected):
    assert build() == H(expected)


@pytest.mark.parametrize("name,build,expected", VECTORS, ids=[v[0] for v in VECTORS])
def test_parser_accepts_spec_bytes(name, build, expected):
    parser = PacketParser()
    wire = H(expected)
    assert parser.feed(wire) == [wire[3:-2]]
    assert parser.bad_checksums == 0 and parser.pending == 0


def test_checksum_odd_byte_is_xored_into_low_byte():
    assert arcos.checksum(bytes([0x37])) == 0x0037
    assert arcos.checksum(bytes([0x0B, 0x3B, 0xC8, 0x00])) == 0x0B3B + 0xC800
    assert arcos.checksum(bytes([0xFF, 0xFF, 0xFF, 0xFF])) == 0xFFFE        # 16-bit wrap of the sum
    assert arcos.checksum(bytes([0x01, 0x02, 0x0F])) == 0x0102 ^ 0x0F


def test_vel2_arguments_decode_back_to_wheel_speeds():
    assert arcos.decode_vel2(arcos.vel2_arg(200, -100)) == (200, -100)
    assert arcos.decode_vel2(arcos.vel2_arg(-200, 100)) == (-200, 100)
    assert arcos.decode_vel2(arcos.vel2_arg(9999, -9999)) == (127 * 20, -127 * 20)   # clamped to int8


@given(st.integers(-127, 127), st.integers(-127, 127))
def test_vel2_round_trips_through_the_wire(left_units, right_units):
    packet = arcos.command(Cmd.VEL2, arcos.vel2_arg(left_units * 20, right_units * 20))
    payload = PacketParser().feed(packet)[0]
    assert arcos.decode_vel2(arcos.decode_int_arg(payload[1:])) == (left_units * 20, right_units * 20)


def test_decode_int_arg_sign_magnitude():
    assert arcos.decode_int_arg(H("3B C8 00")) == 200
    assert arcos.decode_int_arg(H("1B 64 00")) == -100
    assert arcos.decode_int_arg(b"") is None
    assert arcos.decode_int_arg(H("2B 01")) is None


def test_bad_arguments_name_the_field():
    with pytest.raises(arcos.ArcosError, match="int argument: 70000"):
        arcos.command(Cmd.VEL, 70000)
    with pytest.raises(arcos.ArcosError, match="command number: 300"):
        arcos.command(300)
    with pytest.raises(arcos.ArcosError, match="subclass: 'p3dx'"):
        arcos.params_for_subclass("p3dx")


# ------------------------------------------------------------------ parser robustness

payloads = st.binary(min_size=1, max_size=60)
no_header_garbage = st.binary(max_size=40).map(lambda b: bytes(x for x in b if x != 0xFA))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600), st.lists(st.integers(1, 50), max_size=20))
def test_parser_never_raises_on_random_bytes(data, cuts):
    parser = PacketParser()
    pos = 0
    for cut in cuts:
        parser.feed(data[pos:pos + cut])
        pos += cut
    parser.feed(data[pos:])
    parser.flush()
    assert parser.pending == 0


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(no_header_garbage, payloads), max_size=8), no_header_garbage,
       st.lists(st.integers(1, 30), max_size=30))
def test_parser_finds_every_packet_buried_in_garbage(chunks, tail, cuts):
    stream = b"".join(g + arcos.frame(p) for g, p in chunks) + tail
    parser = PacketParser()
    found: list[bytes] = []
    pos = 0
    for cut in cuts:                      # arbitrary read boundaries
        found += parser.feed(stream[pos:pos + cut])
        pos += cut
    found += parser.feed(stream[pos:])
    found += parser.flush()
    assert found == [p for _, p in chunks]
    assert parser.bad_checksums == 0


@settings(max_examples=200, deadline=None)
@given(st.lists(payloads, min_size=1, max_size=6), st.binary(max_size=80), st.data())
def test_packets_behind_false_headers_and_truncations_are_found(packets, junk, data):
    """Garbage may contain FA FB with a long COUNT that swallows later packets, and packets may
    be cut short; every complete packet that follows must still come out (as a subsequence)."""
    parts = []
    for p in packets:
        wire = arcos.frame(p)
        kind = data.draw(st.sampled_from(["plain", "false-header", "truncated-before"]))
        if kind == "false-header":
            parts.append(b"\xfa\xfb" + bytes([data.draw(st.integers(3, 255))]))
        elif kind == "truncated-before":
            other = arcos.frame(data.draw(payloads))
            fragment = other[:data.draw(st.integers(1, len(other) - 1))]
            # the next packet's first bytes may complete the cut one exactly (FA FB 03 FA 00 | FA:
            # the checksum of payload FA ends in FA); then the stream really holds `other` there
            assume(not (fragment + wire).startswith(other))
            parts.append(fragment)
        parts.append(wire)
    stream = junk + b"".join(parts)
    parser = PacketParser()
    found = parser.feed(stream) + parser.flush()
    it = iter(found)
    assert all(any(f == p for f in it) for p in packets), (packets, found)


def test_a_cut_packet_completed_by_the_next_packets_bytes_is_that_packet():
    # why the property above assumes this case away: FA FB 03 FA 00 + FA FB 03 00 00 00 holds
    # the valid packet FA FB 03 FA 00 FA; no parser can tell it from a cut one
    stream = arcos.frame(b"\xfa")[:5] + arcos.frame(b"\x00")
    parser = PacketParser()
    assert parser.feed(stream) + parser.flush() == [b"\xfa"] and parser.bad_checksums == 0


def test_truncated_packet_completes_when_the_rest_arrives():
    wire = arcos.command(Cmd.VEL, 200)
    parser = PacketParser()
    assert parser.feed(wire[:4]) == []
    assert parser.pending == 4
    assert parser.feed(wire[4:]) == [wire[3:-2]]


def test_bad_checksum_is_counted_and_the_next_packet_still_found():
    bad = bytearray(arcos.command(Cmd.VEL, 200))
    bad[5] ^= 0x40
    good = arcos.command(Cmd.RVEL, -30)
    parser = PacketParser()
    assert parser.feed(bytes(bad) + good) == [good[3:-2]]
    assert parser.bad_checksums == 1


def test_stale_partial_packet_is_abandoned_after_a_quiet_gap():
    """A false header with a huge COUNT must not hold a real packet hostage forever. Without the
    early resync (the emulator's receiver) the quiet gap is what frees it; the link's parser
    frees it at once (test_every_packet_behind_a_long_false_header_comes_out_of_its_own_read)."""
    good = arcos.command(Cmd.PULSE)
    parser = PacketParser(stale_after=0.1, resync_inside=False)
    assert parser.feed(b"\xfa\xfb\xff" + good, now=10.0) == []
    assert parser.feed(b"", now=10.05) == []            # not stale yet
    assert parser.feed(b"", now=10.2) == [good[3:-2]]   # quiet for > 0.1 s: rescan behind it


def _emulator_like_sip(k: int) -> bytes:
    """The 33-byte SIP the emulator sends (COUNT 0x1E), odometry x = k mm."""
    return arcos.encode_sip(SipRaw(moving=True, x=k, y=0, th=0, left_vel=200, right_vel=200, battery=126,
                                   stall_bumpers=0, control=0, flags=1, compass=0, grip_state=0, anport=1,
                                   analog=0, digin=0, digout=0, battery_x10=126, charge_state=0))


@pytest.mark.parametrize("bad_count", [0x1F, 0x80, 0xFF])
def test_a_sip_with_a_corrupted_count_does_not_hold_back_the_sips_behind_it(bad_count):
    """The test_link flake: one SIP's COUNT byte hit by noise (0x1E -> up to 0xFF) in a stream at
    100 ms with no quiet gap. Every valid SIP behind it must come out of the read that brought
    it, not after the false candidate's 258 bytes (eight SIPs, 0.8 s: past the link's 1 s SIP
    timeout with a lost SIP or two before it)."""
    sips = [_emulator_like_sip(k) for k in range(12)]
    assert {len(w) for w in sips} == {33} and sips[0][2] == 0x1E
    hit = bytearray(sips[3])
    hit[2] = bad_count
    stream = sips[:3] + [bytes(hit)] + sips[4:]
    parser = PacketParser(stale_after=0.1)
    for k, wire in enumerate(stream):
        now = 100.0 + 0.099 * k                           # a regular stream: never stale
        out = parser.feed(wire[:1], now) + parser.feed(wire[1:], now + 1e-4)   # as pyserial reads a SIP
        assert out == ([] if k == 3 else [wire[3:-2]]), (k, out)
    assert parser.resyncs == (1 if bad_count > 0x21 else 0)   # 0x1F..0x21 complete inside the next SIP
    assert parser.bad_checksums == (1 if bad_count <= 0x21 else 0)
    assert parser.garbage_bytes == 33 and parser.pending == 0


def test_a_false_header_before_a_packet_split_in_two_reads_waits_for_the_rest():
    """Resync only on a *complete* valid packet: a real packet still arriving is not a reason
    to give up the candidate in front of it, and comes out once it is whole."""
    good = _emulator_like_sip(7)
    parser = PacketParser()
    assert parser.feed(b"\xfa\xfb\xff" + good[:20]) == [] and parser.resyncs == 0
    assert parser.feed(good[20:]) == [good[3:-2]] and parser.resyncs == 1


def test_a_genuine_long_packet_arriving_in_pieces_is_not_resynced_away():
    config = arcos.encode_config(RobotConfig(robot_class="Pioneer", subclass="amigo-sh", name="x" * 40,
                                             watchdog_ms=2000, firmware="f"))
    assert len(config) > 100
    parser = PacketParser()
    out = []
    for i in range(0, len(config), 7):
        out += parser.feed(config[i:i + 7])
    assert out == [config[3:-2]] and parser.resyncs == 0 and parser.bad_checksums == 0


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(payloads, st.booleans()), min_size=1, max_size=8), st.data())
def test_every_packet_behind_a_long_false_header_comes_out_of_its_own_read(packets, data):
    """One read per packet, some preceded by noise FA FB COUNT whose candidate cannot complete
    inside that packet: each packet is returned by the read that delivered it."""
    parser = PacketParser()
    for payload, noisy in packets:
        wire = arcos.frame(payload)
        noise = b"\xfa\xfb" + bytes([data.draw(st.integers(len(wire) + 1, 255))]) if noisy else b""
        assert parser.feed(noise + wire) == [payload], (noise, wire)
    assert parser.resyncs == sum(noisy for _, noisy in packets) and parser.pending == 0


# ------------------------------------------------------------------ SYNC2, CONFIGpac

def test_sync2_reply_round_trip_and_lowercases_subclass():
    packet = arcos.encode_sync2(SyncIdentity("Alice", "Pioneer", "AMIGO-SH"))
    payload = PacketParser().feed(packet)[0]
    assert payload == b"\x02Alice\x00Pioneer\x00AMIGO-SH\x00"
    assert arcos.decode_sync2(payload) == SyncIdentity("Alice", "Pioneer", "amigo-sh")
    assert arcos.decode_sync2(b"\x02Bob\x00") == SyncIdentity("Bob", "", "")


def test_config_round_trip_and_short_packets():
    cfg = RobotConfig(robot_class="Pioneer", subclass="amigo-sh", serial="X1", rotveltop=300, transveltop=750,
                      name="r", sip_cycle_ms=100, watchdog_ms=2000, autobaud=2, driftfactor=-12, firmware="1.2")
    payload = PacketParser().feed(arcos.encode_config(cfg))[0]
    back = arcos.decode_config(payload)
    assert back.transveltop == 750 and back.rotveltop == 300 and back.watchdog_ms == 2000
    assert back.autobaud == 2 and back.driftfactor == -12 and back.firmware == "1.2" and back.name == "r"
    short = arcos.decode_config(payload[:12])            # old firmware / cut packet: no exception
    assert short.robot_class == "Pioneer" and short.watchdog_ms is None


# ------------------------------------------------------------------ SIP

def _hand_built_sip(x, y, th, lvel, rvel, battery=121, stall=0x0100, flags=0x0003, sonar=((2, 1500),),
                    tail=True):
    """A SIP assembled byte by byte from the spec's offset table (independent of encode_sip)."""
    body = bytearray([0x33])
    body += struct.pack("<H", x) + struct.pack("<H", y) + struct.pack("<h", th)
    body += struct.pack("<h", lvel) + struct.pack("<h", rvel)
    body += bytes([battery]) + struct.pack("<H", stall) + struct.pack("<h", 0) + struct.pack("<H", flags)
    body += bytes([0, len(sonar)])
    for n, r in sonar:
        body += bytes([n]) + struct.pack("<H", r)
    if tail:
        body += bytes([0, 1, 0, 0, 0]) + struct.pack("<H", 126) + bytes([0])
    c = arcos.checksum(bytes(body))
    return b"\xfa\xfb" + bytes([len(body) + 2]) + bytes(body) + bytes([c >> 8, c & 0xFF])


def test_sip_decodes_fields_at_the_spec_offsets():
    wire = _hand_built_sip(x=1000, y=0x7FFF, th=1024, lvel=-100, rvel=300)
    assert wire[4:6] == struct.pack("<H", 1000) and wire[14] == 121     # offsets from the 0xFA byte
    sip = arcos.decode_sip(PacketParser().feed(wire)[0])
    assert (sip.x, sip.y, sip.th, sip.left_vel, sip.right_vel) == (1000, 0x7FFF, 1024, -100, 300)
    assert sip.moving and sip.sonar == ((2, 1500),) and sip.battery_x10 == 126 and sip.charge_state == 0
    status = Odometry(AMIGO_SH).update(sip, received_at=5.0)
    assert status.x == pytest.approx(1.0) and status.y == pytest.approx(-0.001)   # 0x7FFF is -1 unit
    assert status.theta == pytest.approx(math.pi / 2, abs=1e-9)
    assert status.left == pytest.approx(-0.1) and status.right == pytest.approx(0.3)
    assert status.v == pytest.approx(0.1)
    assert status.omega == pytest.approx((300 - -100) / 2 * 0.011)                # rad/s from the wheels
    assert status.battery == pytest.approx(12.6) and status.right_stalled and not status.left_stalled
    assert status.motors_enabled and status.sonar_on and status.sonar == {2: 1.5}
    assert status.received_at == 5.0
    assert status.pose == (status.x, status.y, status.theta) and status.stalled


def test_sip_without_optional_tail_uses_the_battery_byte():
    sip = arcos.decode_sip(PacketParser().feed(_hand_built_sip(0, 0, 0, 0, 0, tail=False))[0])
    assert sip.battery_x10 is None
    assert Odometry(AMIGO).update(sip).battery == pytest.approx(12.1)


def test_sip_encode_decode_round_trip():
    raw = SipRaw(moving=False, x=123, y=32000, th=4095, left_vel=-7, right_vel=9, battery=125,
                 stall_bumpers=0x0001, control=0, flags=1, compass=0, sonar=((0, 10), (7, 5000)),
                 grip_state=0, anport=1, analog=0, digin=0, digout=0, battery_x10=125, charge_state=0)
    assert arcos.decode_sip(PacketParser().feed(arcos.encode_sip(raw))[0]) == raw


def test_short_sip_is_an_error_not_a_crash():
    with pytest.raises(arcos.ArcosError, match="SIP: 5 payload bytes"):
        arcos.decode_sip(b"\x32\x00\x00\x00\x00")


def _sip(x, y, th=0):
    return SipRaw(moving=True, x=x & 0x7FFF, y=y & 0x7FFF, th=th, left_vel=0, right_vel=0, battery=120,
                  stall_bumpers=0, control=0, flags=1, compass=0)


@pytest.mark.parametrize("params", [AMIGO, AMIGO_SH], ids=["amigo", "amigo-sh"])
def test_position_wraps_around_the_15_bit_counter(params):
    odo = Odometry(params)
    s0 = odo.update(_sip(32700, 100))
    odo.update(_sip(32760, 40))
    s = odo.update(_sip(20, 32740))                  # x rolled over upwards, y downwards past 0
    k = params.dist_conv / 1000.0
    assert s.x - s0.x == pytest.approx((60 + 28) * k)
    assert s.y - s0.y == pytest.approx((-60 - 68) * k)
    s = odo.update(_sip(32740, 32740))               # and back down across the wrap
    assert s.x - s0.x == pytest.approx((60 + 28 - 48) * k)


def test_first_counter_reads_as_signed_15_bit():
    """Just behind the odometric origin must read as -1 mm, not +32.767 m."""
    assert Odometry(AMIGO_SH).update(_sip(-1, 5)).x == pytest.approx(-0.001)
    assert Odometry(AMIGO).update(_sip(300, -300)).y == pytest.approx(-300 * AMIGO.dist_conv / 1000.0)


@pytest.mark.parametrize("params", [AMIGO, AMIGO_SH], ids=["amigo", "amigo-sh"])
def test_long_drive_accumulates_across_many_wraps(params):
    """Drive 3 counter periods forward in 300-unit steps: the pose keeps growing."""
    odo = Odometry(params)
    units = 0
    for _ in range(3 * 32768 // 300):
        s = odo.update(_sip(units, 0))
        units += 300
    assert s.x == pytest.approx((units - 300) * params.dist_conv / 1000.0)


def test_heading_wraps_through_4096_units():
    odo = Odometry(AMIGO_SH)
    odo.update(_sip(0, 0, th=4000))
    s = odo.update(_sip(0, 0, th=10))      # 4096 units = 1 turn; 4000 → 10 is +106 units
    assert s.theta == pytest.approx(arcos.wrap_angle((4000 + 106) * AMIGO_SH.angle_conv))
    assert -math.pi < s.theta <= math.pi


def test_wrap_angle_range():
    assert arcos.wrap_angle(math.pi) == pytest.approx(math.pi)
    assert arcos.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert arcos.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
