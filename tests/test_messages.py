"""Wire messages and the key layout: round trips, refusals with clear errors, the registry."""
from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire import keys
from common.wire.messages import (ANGLE_LIMIT, COORD_LIMIT, STAMP_MAX, STAMP_MIN, MAX_PAYLOAD_BYTES, MESSAGE_TYPES, AliveChange, CoverageSnapshot, DecodeError,
                             EStop, PolygonRings, RobotCell, RobotPose, RobotState, ServiceStatus, Target,
                             TruePose, TruePoses, WheelCommand, decode, encode, encoding_of, json_schema,
                             model_for_encoding, model_name_of, now_ns)

T0 = 1_765_000_000_000_000_000


def samples() -> list:
    square = PolygonRings(exterior=[(0, 0), (1, 0), (1, 1), (0, 1)])
    holed = PolygonRings(exterior=[(0, 0), (3, 0), (3, 3), (0, 3)], holes=[[(1, 1), (2, 1), (2, 2)]])
    return [
        RobotPose(stamp=T0, seq=7, robot="r1", x=0.5, y=-1.25, theta=math.pi / 3, uncertainty=0.032,
                  marker=4, quality=0.8, predicted=True),
        Target(stamp=T0, seq=3, robot="r2", x=1.0, y=2.0, valid_until=T0 + 1_000_000_000),
        WheelCommand(stamp=T0, robot="r1", v=0.1, omega=-0.2, left=0.08, right=0.12, reason="drive",
                     pose_stamp=T0 - 5, target_seq=3),
        WheelCommand(stamp=T0, robot="r1", v=0, omega=0, left=0, right=0, reason="stale_pose"),
        RobotState(stamp=T0, robot="r3", x=0.1, y=0.2, theta=0.3, left_speed=0.01, right_speed=0.02,
                   battery=12.6, left_stalled=True, motors_enabled=True, sonar=[0.5, 1.0, 5.0], link="up",
                   sip_count=10, bad_packets=1, reconnects=0, commands_sent=9),
        CoverageSnapshot(stamp=T0, seq=1, scheme="awgv", H=0.5, Hr=0.4, Ha=0.3, step_duration=0.004,
                         robots=[RobotCell(robot="r1", cell=[square, holed], x=0.5, y=0.5, guaranteed_radius=0.268),
                                 RobotCell(robot="r2", cell=[], x=2, y=2, guaranteed_radius=0.1, held=True)]),
        EStop(stamp=T0, engaged=True, reason="operator", source="console"),
        TruePoses(stamp=T0, poses=[TruePose(robot="r1", x=1, y=2, theta=3)]),
        ServiceStatus(stamp=T0, service="planner", instance="main", version="0.1.0", started=T0 - 10,
                      counters={"steps": 5}, config={"scheme": "awgv", "period": 0.1, "robots": ["r1", "r2"]}),
        AliveChange(stamp=T0, key="covfleet/sim/alive/bridge/r1", service="bridge", instance="r1", alive=False),
    ]


@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_every_model_round_trips_through_its_encoding(message):
    encoding = encoding_of(message)
    assert encoding == f"application/json;{type(message).__name__}"
    payload = encode(message)
    assert decode(encoding, payload) == message
    assert decode(encoding, payload, type(message)) == message
    # `stamp` leads the JSON so the recorder can read publish_time without parsing
    assert payload.startswith(b'{"stamp":')
    # encode() calls the model's serializer directly: the very bytes of its model_dump_json()
    assert payload == message.model_dump_json().encode()


def test_registry_names_encodings_and_schemas():
    assert set(MESSAGE_TYPES) >= {"RobotPose", "Target", "WheelCommand", "RobotState", "CoverageSnapshot",
                                  "EStop", "TruePoses", "ServiceStatus", "AliveChange"}
    for name, model in MESSAGE_TYPES.items():
        assert model_for_encoding(encoding_of(model)) is model
        assert model_name_of(encoding_of(model)) == name
        schema = json_schema(model)
        assert schema["type"] == "object" and schema["title"] == name
        json.dumps(schema)  # serialisable as the MCAP schema
        assert list(model.model_fields)[0] == "stamp"
    assert model_for_encoding("application/json;Nope") is None
    assert model_for_encoding("text/plain") is None


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_refused_naming_the_field(bad):
    payload = encode(samples()[0]).replace(b'"x":0.5', b'"x":' + bad.encode())
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), payload)
    assert err.value.kind == "schema"
    assert "x = " in str(err.value) and "finite" in str(err.value)


def test_non_finite_numbers_are_refused_when_constructing():
    with pytest.raises(ValueError, match="finite"):
        Target(stamp=T0, seq=0, robot="r1", x=float("nan"), y=0, valid_until=T0)
    with pytest.raises(ValueError, match="finite"):
        ServiceStatus(stamp=T0, service="a", instance="b", version="v", started=T0, config={"k": [1, float("inf")]})


def test_non_finite_numbers_inside_free_form_status_config_are_refused():
    status = samples()[8]
    payload = encode(status).replace(b'"period":0.1', b'"period":NaN')
    with pytest.raises(DecodeError, match="config.period"):
        decode(encoding_of(ServiceStatus), payload)


def test_extra_keys_are_refused_naming_the_key():
    payload = encode(samples()[1])[:-1] + b',"speed":3}'
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(Target), payload)
    assert err.value.kind == "schema" and "speed" in str(err.value) and "Extra inputs" in str(err.value)


def test_missing_and_out_of_range_fields_are_named():
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), b'{"stamp":1,"seq":-1}')
    text = str(err.value)
    assert "seq = -1" in text and "robot: Field required" in text


def test_oversized_payload_is_refused_before_parsing():
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), b" " * (MAX_PAYLOAD_BYTES + 1))
    assert err.value.kind == "too_large" and str(MAX_PAYLOAD_BYTES) in str(err.value)
    with pytest.raises(DecodeError, match="too_large"):
        decode(encoding_of(RobotPose), encode(samples()[0]), max_bytes=50)


def test_bounded_lists_and_strings():
    poses = [TruePose(robot=f"r{i}", x=0, y=0, theta=0) for i in range(257)]
    with pytest.raises(ValueError, match="at most 256"):
        TruePoses(stamp=T0, poses=poses)
    with pytest.raises(ValueError):
        EStop(stamp=T0, engaged=True, reason="x" * 1000)
    with pytest.raises(ValueError):
        RobotPose(stamp=T0, seq=0, robot="r 1", x=0, y=0, theta=0, uncertainty=0, marker=0)


def test_not_json_and_unknown_types():
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), b"{not json")
    assert err.value.kind == "not_json"
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), b"\xff\xfe\x00")
    assert err.value.kind == "not_json"
    with pytest.raises(DecodeError) as err:
        decode("application/json;Teleport", b"{}")
    assert err.value.kind == "unknown_type" and "Teleport" in str(err.value)
    # a Target on a key that expects a RobotPose
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(Target), encode(samples()[1]), RobotPose)
    assert err.value.kind == "unknown_type" and "RobotPose" in str(err.value)


def test_plain_json_is_read_as_the_expected_model():
    pose = samples()[0]
    assert decode("application/json", encode(pose), RobotPose) == pose
    with pytest.raises(DecodeError, match="unknown_type"):
        decode("application/json", encode(pose))


coord = st.floats(-COORD_LIMIT, COORD_LIMIT)
angle = st.floats(-ANGLE_LIMIT, ANGLE_LIMIT)


@settings(max_examples=200, deadline=None)
@given(x=coord, y=coord, theta=angle, r=st.floats(0, 10), seq=st.integers(0, 2**63 - 1),
       stamp=st.integers(STAMP_MIN, STAMP_MAX))
def test_any_in_range_pose_round_trips_exactly(x, y, theta, r, seq, stamp):
    pose = RobotPose(stamp=stamp, seq=seq, robot="r1", x=x, y=y, theta=theta, uncertainty=r, marker=1)
    assert decode(encoding_of(pose), encode(pose)) == pose


def _numeric_leaves(schema: dict, node: dict, path: str):
    """(path, schema node) of every integer/number in a JSON schema, following $refs."""
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[-1]
        yield from _numeric_leaves(schema, schema["$defs"][name], path)
        return
    kinds = node.get("type")
    if kinds in ("integer", "number"):
        yield path, node
    for key in ("anyOf", "oneOf", "allOf", "prefixItems"):
        for k, sub in enumerate(node.get(key, [])):
            yield from _numeric_leaves(schema, sub, f"{path}[{k}]")
    if isinstance(node.get("items"), dict):
        yield from _numeric_leaves(schema, node["items"], path + "[]")
    if isinstance(node.get("additionalProperties"), dict):
        yield from _numeric_leaves(schema, node["additionalProperties"], path + "{}")
    for name, sub in node.get("properties", {}).items():
        yield from _numeric_leaves(schema, sub, f"{path}.{name}")


@pytest.mark.parametrize("model", list(MESSAGE_TYPES.values()), ids=lambda m: m.__name__)
def test_every_number_of_every_model_has_a_range_in_its_schema(model):
    schema = json_schema(model)
    leaves = list(_numeric_leaves(schema, schema, model.__name__))
    assert leaves, model.__name__
    for path, node in leaves:
        lo = node.get("minimum", node.get("exclusiveMinimum"))
        hi = node.get("maximum", node.get("exclusiveMaximum"))
        assert lo is not None and hi is not None, f"{path} has no stated range: {node}"
        if node["type"] == "integer":  # fits int64, so every receiver can pack it
            assert -(2**63) <= lo and hi <= 2**63 - 1, path
        if path.endswith(".stamp") or path.endswith(".valid_until") or path.endswith(".started"):
            assert (lo, hi) == (STAMP_MIN, STAMP_MAX), path


def test_stamp_window_is_years_2000_to_2200_in_int64():
    import datetime
    utc = datetime.timezone.utc
    assert datetime.datetime.fromtimestamp(STAMP_MIN / 1e9, utc).year == 2000
    assert datetime.datetime.fromtimestamp(STAMP_MAX / 1e9, utc).year == 2200
    assert STAMP_MAX < 2**63 - 1


@pytest.mark.parametrize("stamp", [10**20, 99999999999999999999, 2**63, -1, 0, 1, 10**15, STAMP_MAX + 1])
def test_a_stamp_outside_the_window_is_refused_naming_the_field(stamp):
    payload = b'{"stamp":%d,"seq":1,"robot":"r1","x":1.0,"y":1.0,"valid_until":%d}' % (stamp, T0)
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(Target), payload)
    assert err.value.kind == "schema" and f"stamp = {stamp}" in str(err.value)
    with pytest.raises(ValueError, match="stamp"):
        Target(stamp=stamp, seq=0, robot="r1", x=0, y=0, valid_until=T0)
    assert decode(encoding_of(Target), payload.replace(b"%d" % stamp, b"%d" % STAMP_MAX, 1)).stamp == STAMP_MAX


@pytest.mark.parametrize("field, value", [("x", 1e300), ("y", -1e5), ("theta", 7.0), ("uncertainty", 1e308),
                                          ("marker", 10**20), ("marker", 1000), ("seq", 2**63)])
def test_pose_fields_out_of_physical_range_are_refused(field, value):
    payload = json.loads(encode(samples()[0]))
    payload[field] = value
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), json.dumps(payload).encode())
    assert f"{field} = " in str(err.value)


@pytest.mark.parametrize("sent", [T0 - 1, T0 - 10**9, STAMP_MIN])
def test_a_pose_sent_before_its_capture_stamp_is_refused_naming_both(sent):
    """`sent` (published) and `stamp` (captured) come from the tracker's one clock: a pose
    published before its frame was taken is refused, naming both fields and both values."""
    payload = json.loads(encode(samples()[0]))
    payload["sent"] = sent
    with pytest.raises(DecodeError) as err:
        decode(encoding_of(RobotPose), json.dumps(payload).encode())
    text = str(err.value)
    assert err.value.kind == "schema"
    assert f"sent = {sent}" in text and f"stamp = {T0}" in text and "earlier" in text, text
    with pytest.raises(ValueError, match=f"sent = {sent} is earlier than stamp = {T0}"):
        RobotPose(**{**samples()[0].model_dump(), "sent": sent})


@pytest.mark.parametrize("sent", [None, T0, T0 + 1, T0 + 140_000_000])
def test_a_pose_sent_at_or_after_its_capture_is_taken(sent):
    pose = RobotPose(**{**samples()[0].model_dump(), "sent": sent})
    assert decode(encoding_of(RobotPose), encode(pose)) == pose
    assert "not earlier than stamp" in json_schema(RobotPose)["properties"]["sent"]["description"]


@pytest.mark.parametrize("field, value", [("v", 1000.0), ("omega", -1e6), ("left", 11.0)])
def test_command_speeds_out_of_range_are_refused(field, value):
    payload = json.loads(encode(samples()[2]))
    payload[field] = value
    with pytest.raises(DecodeError, match=f"{field} = "):
        decode(encoding_of(WheelCommand), json.dumps(payload).encode())


def test_status_counters_and_free_form_ints_fit_int64():
    ServiceStatus(stamp=T0, service="a", instance="b", version="v", started=T0, counters={"offset": -5 * 10**9})
    with pytest.raises(ValueError, match="counters"):
        ServiceStatus(stamp=T0, service="a", instance="b", version="v", started=T0, counters={"n": 2**63})
    with pytest.raises(ValueError, match="int64"):
        ServiceStatus(stamp=T0, service="a", instance="b", version="v", started=T0, config={"n": [10**20]})


def test_now_ns_is_wall_clock_nanoseconds():
    import time
    assert abs(now_ns() - time.time_ns()) < 1_000_000_000


# -- keys ---------------------------------------------------------------------

def test_keys_follow_the_layout():
    assert keys.pose_key("sim", "r1") == "covfleet/sim/robot/r1/pose"
    assert keys.target_key("lab-2", "r_1") == "covfleet/lab-2/robot/r_1/target"
    assert keys.cmd_key("sim", "r1") == "covfleet/sim/robot/r1/cmd"
    assert keys.state_key("sim", "r1") == "covfleet/sim/robot/r1/state"
    assert keys.all_robots_key("sim", "pose") == "covfleet/sim/robot/*/pose"
    assert keys.cells_key("sim") == "covfleet/sim/planner/cells"
    assert keys.truth_key("sim") == "covfleet/sim/sim/truth"
    assert keys.estop_key("sim") == "covfleet/sim/fleet/estop"
    assert keys.alive_key("sim", "bridge", "r1") == "covfleet/sim/alive/bridge/r1"
    assert keys.alive_all("sim") == "covfleet/sim/alive/**"
    assert keys.alive_all("sim", "bridge") == "covfleet/sim/alive/bridge/*"
    assert keys.status_key("sim", "planner", "main") == "covfleet/sim/svc/planner/main/status"
    assert keys.status_all("sim") == "covfleet/sim/svc/*/*/status"
    assert keys.lab_all("sim") == "covfleet/sim/**"


@pytest.mark.parametrize("key, expected", [
    ("covfleet/sim/robot/r1/pose", keys.KeyInfo("sim", "pose", robot="r1")),
    ("covfleet/a/robot/x-2/cmd", keys.KeyInfo("a", "cmd", robot="x-2")),
    ("covfleet/sim/planner/cells", keys.KeyInfo("sim", "cells")),
    ("covfleet/sim/sim/truth", keys.KeyInfo("sim", "truth")),
    ("covfleet/sim/fleet/estop", keys.KeyInfo("sim", "estop")),
    ("covfleet/sim/alive/bridge/r1", keys.KeyInfo("sim", "alive", service="bridge", instance="r1")),
    ("covfleet/sim/svc/recorder/main/status", keys.KeyInfo("sim", "status", service="recorder", instance="main")),
])
def test_keys_parse_back(key, expected):
    info = keys.parse_key(key)
    assert info == expected
    assert info.model is keys.MODEL_FOR_KIND[expected.kind]


@pytest.mark.parametrize("key", ["covfleet/sim/robot/r1/speed", "other/sim/robot/r1/pose", "covfleet/sim",
                                 "covfleet/sim/robot/*/pose", "covfleet/s m/fleet/estop", "covfleet/sim/robot/r1/pose/x"])
def test_keys_outside_the_layout_are_refused(key):
    with pytest.raises(keys.KeyFormatError, match="key"):
        keys.parse_key(key)


@pytest.mark.parametrize("bad", ["", "r/1", "*", "**", "r 1", "x" * 65, "é"])
def test_ids_are_validated_with_the_field_named(bad):
    with pytest.raises(keys.KeyFormatError, match="robot id"):
        keys.pose_key("sim", bad)
    with pytest.raises(keys.KeyFormatError, match="lab name"):
        keys.estop_key(bad)
    with pytest.raises(keys.KeyFormatError, match="robot key kind"):
        keys.robot_key("sim", "r1", "teleport")
