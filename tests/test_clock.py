"""common/trust/clock.py: stamp checks, the offset estimator, origins, the e-stop latch, gates."""
import pytest

from common.trust.clock import (FUTURE, INT64_MAX, OUT_OF_RANGE, ByteBudget, EStopGate, EStopLatch, KeyedRateGate, OffsetEstimator, RateGate,
                          StampChannel, age_s, check_stamp, origin_ns, surely_not_an_engage)

S = 1_000_000_000
T0 = 1_700_000_000 * S


def test_check_stamp():
    assert check_stamp(T0, T0, 1.0) is None
    assert check_stamp(T0 + S, T0, 1.0) is None
    assert check_stamp(T0 + S + 1, T0, 1.0) == FUTURE
    assert check_stamp(INT64_MAX + 1, T0, 1.0) == OUT_OF_RANGE
    assert check_stamp(99999999999999999999, T0, 1.0) == OUT_OF_RANGE
    assert check_stamp(0, T0, 1.0) is None  # old is not refused here: the age rules stop it


@pytest.mark.parametrize("offset", [-2 * S, 0, 2 * S])
def test_offset_is_the_lower_envelope_and_its_spread_is_small_when_steady(offset):
    est = OffsetEstimator(window=5.0, buckets=10)
    for k in range(100):  # 10 s of 10 Hz, delays 10..14 ms
        r = T0 + k * S // 10
        est.add(r, r - offset - (10 + (7 * k) % 5) * 1_000_000)
    e = est.estimate(T0 + 10 * S)
    assert e.offset == offset + 10_000_000
    assert e.spread is not None and e.spread <= 2_000_000
    assert 40 <= e.samples <= 60 and e.bounded(0.1, 1)


def test_offset_spread_shows_a_clock_step_and_the_window_forgets_it():
    est = OffsetEstimator(window=5.0, buckets=10)
    for k in range(30):
        est.add(T0 + k * S // 10, T0 + k * S // 10)
    for k in range(30, 40):
        est.add(T0 + k * S // 10, T0 + k * S // 10 + S)  # sender jumps 1 s ahead
    e = est.estimate(T0 + 4 * S)
    assert e.offset == -S and e.spread == S and not e.bounded(0.1, 1)
    for k in range(40, 100):
        est.add(T0 + k * S // 10, T0 + k * S // 10 + S)
    e = est.estimate(T0 + 10 * S)
    assert e.offset == -S and e.spread == 0 and e.bounded(0.1, 1)
    assert est.estimate(T0 + 100 * S).offset is None  # nothing in the window


def test_offset_estimate_asked_again_is_what_a_fresh_estimator_computes():
    # the estimate is remembered per sub-window until the next sample (a bridge asks ~7 times
    # per pose): every answer must be the one computed from the samples there and then
    import random
    rng = random.Random(4)
    est = OffsetEstimator(window=1.0, buckets=5)
    samples: list[tuple[int, int]] = []
    t = T0
    for _ in range(600):
        t += rng.choice((0, 1_000, 20_000_000, 150_000_000, 700_000_000))
        if rng.random() < 0.4:
            if rng.random() < 0.01:
                t -= 3 * S  # the receiver's clock goes back: the window starts again
            stamp = t - rng.randrange(0, 5_000_000)
            est.add(t, stamp)
            samples.append((t, stamp))
        fresh = OffsetEstimator(window=1.0, buckets=5)
        for rec, stamp in samples:
            fresh.add(rec, stamp)
        assert est.estimate(t) == est.estimate(t) == fresh.estimate(t)


def test_origin_never_after_receipt_and_age_grows_from_arrival():
    assert origin_ns(T0 + 10 * S, T0, -S) == T0      # future stamp: aged from its arrival
    assert origin_ns(T0 - S, T0, S // 2) == T0 - S // 2
    assert origin_ns(T0 + 5 * S, T0, None) == T0
    assert age_s(T0 + S, T0) == 1.0 and age_s(T0, T0 + S) == 0.0
    ch = StampChannel(future_tolerance=3.0)
    assert ch.accept(T0 + 2 * S, T0) is None           # a +2 s sender, 0 delay
    assert ch.origin(T0 + 2 * S, T0, T0) == T0
    assert ch.accept(T0 + 10 * S, T0) == FUTURE


def test_estop_latch():
    latch = EStopLatch()
    assert latch.on_release(T0) == "release_not_engaged"
    latch.on_engage(T0)
    assert latch.on_release(T0) == "release_not_newer"
    latch.on_engage(T0 + 5)  # engaged again: the first engage's time stays
    assert latch.engaged_at == T0
    assert latch.on_release(T0 + 1) is None and not latch.engaged


def test_rate_gate_and_byte_budget():
    gate = RateGate(0.1, burst=2)
    assert [gate.admit(0.0), gate.admit(0.0), gate.admit(0.0)] == [True, True, False]
    assert gate.admit(0.1) and not gate.admit(0.1)
    b = ByteBudget(960 * 0.8, 72)
    written = 0
    for k in range(10_000):  # 10 000 commands of 18 bytes asked for in 10 s
        now = k * 1e-3
        if b.allows(now, 18):
            b.spend(now, 18)
            written += 18
    assert written <= 960 * 0.8 * 10 + 72


def test_keyed_rate_gate_keeps_a_flood_on_one_key_from_starving_the_others():
    gate = KeyedRateGate(0.1, burst=2, keys=["r1", "r2"])
    flood = [gate.admit("r1", 0.0) for _ in range(1000)]
    assert sum(flood) == 2  # r1's burst, then nothing more at t = 0
    assert gate.admit("r2", 0.0) and gate.admit("r2", 0.0)  # r2 has its own budget
    assert gate.admit("r1", 0.1)


def test_keyed_rate_gate_lets_unknown_keys_share_one_budget_and_never_take_a_robots_place():
    gate = KeyedRateGate(0.1, burst=2, keys=["r1", "r2"])
    # a flood over many keys of no known robot, before any real robot was heard from
    rogue = [gate.admit(f"r{9 + i}", 0.0) for i in range(1000)]
    assert sum(rogue) == 2  # one shared burst: let through (the receiver counts unknown robots), bounded
    assert gate.admit("r1", 0.0) and gate.admit("r2", 0.0)  # the lab's robots keep their own budgets
    assert gate.admit("r77", 0.1) and not gate.admit("r78", 0.1)  # the shared gate refills at one robot's rate


def _estop_json(engaged, **extra) -> bytes:
    import json
    return json.dumps({"stamp": 1_765_000_000_000_000_000, "engaged": engaged, "reason": "", "source": "x",
                       **extra}).encode()


ENGAGES = [
    _estop_json(True), _estop_json(True).replace(b" ", b""), _estop_json(1), _estop_json("yes"), _estop_json("on"),
    _estop_json(True, reason="engaged: false"),                          # the word in a string
    _estop_json(False).replace(b'"engaged"', b'"engag\\u0065d"'),  # an escape in the key: not to be judged from bytes
    b'{"engaged": false, "engag\\u0065d": true, "stamp": 1765000000000000000}',  # a duplicate key after unescaping
    b'{"stamp": 1765000000000000000, "engaged": true, "engaged": false}',  # two "engaged" keys
]
NOT_ENGAGES = [
    _estop_json(False), _estop_json(False).replace(b" ", b""), _estop_json(False)[:-7],  # releases, truncated
    b"\xff\xfe garbage", b"[1, 2, 3]", b"", _estop_json(False).replace(b'"engaged": false, ', b""),  # no engaged key
]


def test_an_engage_is_never_taken_for_surely_not_an_engage():
    from common.wire.messages import EStop, decode, encode, encoding_of
    for payload in ENGAGES:
        assert not surely_not_an_engage(payload), payload
    for payload in NOT_ENGAGES:
        assert surely_not_an_engage(payload), payload
        try:
            assert not decode(encoding_of(EStop), payload).engaged
        except ValueError:
            pass  # not an EStop at all
    for engaged in (True, False):
        msg = EStop(stamp=1_765_000_000_000_000_000, engaged=engaged, reason="engaged" if engaged else "", source="cli")
        assert surely_not_an_engage(encode(msg)) is (not engaged and msg.reason == "")


def test_estop_gate_cuts_a_release_flood_and_never_an_engage():
    gate = EStopGate(period=0.01, burst=64)
    release = _estop_json(False)
    admitted = [gate.admit(release, 0.0) for _ in range(10_000)]
    assert sum(admitted) == 64  # the burst, then the flood is cut before decoding
    assert all(gate.admit(p, 0.0) for p in ENGAGES)  # whatever may be an engage goes through
    assert gate.admit(release, 0.02)  # releases come back at their rate
