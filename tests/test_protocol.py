"""Tier 1: the wire contract and the clock math, pure."""

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from protocol.clock import (
    ClockEstimator,
    nearest_frame_ns,
    offset_and_delay,
    phase_shift_ns,
    plan_capture_at_ns,
    single_exchange_estimate,
)
from protocol.codec import pack
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.keys import Keys
from protocol.messages import Frame, GeometryMsg, Shoot, Status, decode, encode, message_types
from sim.clock import SkewedClock
from sim.network import NetworkModel

pytestmark = pytest.mark.unit


def make_frame(**kw):
    base = dict(shot="s1", cam="cam00", jpeg=b"\xff\xd8jpeg", image_size_wh=[800, 600], focal_px_guess=700.0,
                capture_at_ns=10, frame_host_ns=11, residual_ns=1, host_from_local_ns=-5, offset_uncertainty_ns=2)
    base.update(kw)
    return Frame(**base)


def test_roundtrip_every_field():
    f = make_frame(extra={"sim": {"index": 3}})
    g = decode(encode(f), Frame)
    assert g == f


def test_arrays_roundtrip_with_dtype_and_shape():
    pts = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    m = GeometryMsg("s1", "geo", {"a": 1}, pts, np.zeros((5, 3), np.uint8), np.ones(5, np.int8))
    back = decode(encode(m), GeometryMsg)
    assert back.points.dtype == np.float32 and np.array_equal(back.points, pts)
    assert back.labels.tolist() == [1] * 5


def test_geometry_shape_mismatch_rejected():
    m = GeometryMsg("s1", "geo", {}, np.zeros((5, 3), np.float32), np.zeros((4, 3), np.uint8), np.ones(5, np.int8))
    with pytest.raises(ProtocolError, match="do not match 5 points"):
        decode(encode(m))


def test_other_schema_version_rejected_with_reason():
    body = {"v": 99, "type": "status", "shot": "s", "node": "n", "stage": "x"}
    with pytest.raises(ProtocolError, match="schema version 99"):
        decode(pack(body))


def test_wrong_type_for_key_rejected():
    with pytest.raises(ProtocolError, match="expected a frame message, got status"):
        decode(encode(Status("s1", "n", "capture")), Frame)


def test_missing_and_mistyped_fields_named():
    body = {"v": 1, "type": "status", "shot": "s1", "node": "n"}
    with pytest.raises(ProtocolError, match="lacks the field 'stage'"):
        decode(pack(body))
    body["stage"] = 5
    with pytest.raises(ProtocolError, match="status.stage must be a string"):
        decode(pack(body))


@pytest.mark.parametrize("bad", ["", "a/b", "..", "a b", "x" * 65, "é", "../etc", None, 5])
def test_ids_rejected(bad):
    with pytest.raises(ProtocolError):
        check_id(bad)


def test_frame_with_traversal_cam_rejected():
    body = encode(make_frame()).replace(b"cam00", b"../x0")
    with pytest.raises(ProtocolError, match="invalid frame.cam"):
        decode(body, Frame)


def test_size_limit():
    big = make_frame(jpeg=b"x" * (Frame.MAX_BYTES + 10))
    with pytest.raises(ProtocolError, match="exceeds its limit"):
        encode(big)
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode(b"\x00" * (Status.MAX_BYTES + 1), Status)


def test_shoot_deadline_before_capture_rejected():
    with pytest.raises(ProtocolError, match="deadline_ns is before"):
        decode(encode(Shoot("s1", 100, 50, ["cam00"])))


def test_keys_under_rig_prefix():
    k = Keys("lab")
    assert k.frame("s1", "cam00") == "ff/lab/shot/s1/frame/cam00"
    assert k.alive("camera", "cam00") == "ff/lab/alive/camera/cam00"
    assert k.parse("ff/lab/shot/s1/ack/cam00") == ["shot", "s1", "ack", "cam00"]
    with pytest.raises(ProtocolError):
        k.frame("s1", "../cam")


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(st.binary(max_size=512))
def test_fuzz_random_bytes_only_protocol_error(data):
    for cls in list(message_types().values()) + [None]:
        try:
            decode(data, cls)
        except ProtocolError:
            pass


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True) | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=30,
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "type", "shot", "cam", "jpeg", "image_size_wh", "seq", "t0_ns", "points",
                                        "__nd__", "dtype", "shape", "bytes", "geometry", "expected"]),
                       json_like, max_size=12),
       st.sampled_from(sorted(message_types())))
@example(body={"__nd__": True, "dtype": []}, type_name="clock_reply")  # found by this fuzzer: unhashable dtype
@example(body={"__nd__": True, "dtype": "uint8", "shape": [{}], "bytes": b""}, type_name="frame")
def test_fuzz_structures_only_protocol_error(body, type_name):
    body = dict(body)
    if body.get("v") is None:
        body["v"] = 1
    body.setdefault("type", type_name)
    try:
        payload = pack(body)
    except (TypeError, OverflowError, ValueError):
        return
    try:
        decode(payload)
    except ProtocolError:
        pass


# --- clock math -------------------------------------------------------------------------

def simulate_exchange(clock: SkewedClock, true_ns: int, up_ns: int, down_ns: int, host_proc_ns: int = 50_000):
    t0 = clock.from_true_ns(true_ns)
    t1 = true_ns + up_ns
    t2 = t1 + host_proc_ns
    t3 = clock.from_true_ns(t2 + down_ns)
    return t0, t1, t2, t3


def test_convention_host_from_local_sign():
    """A camera clock 2 s ahead of the host: host = local + host_from_local, so the offset is -2 s."""
    clock = SkewedClock(offset_ns=2_000_000_000, drift_ppm=0.0, epoch_ns=0)
    t0, t1, t2, t3 = simulate_exchange(clock, 10**12, 1_000_000, 1_000_000)
    offset, delay = offset_and_delay(t0, t1, t2, t3)
    assert offset == pytest.approx(-2_000_000_000, abs=1)
    assert delay == pytest.approx(1_000_000, abs=1)
    local = clock.from_true_ns(5 * 10**12)
    assert local + offset == pytest.approx(5 * 10**12, abs=1)


def test_convention_asymmetry_biases_by_half_the_difference():
    clock = SkewedClock(offset_ns=0, epoch_ns=0)
    t = simulate_exchange(clock, 10**12, 3_000_000, 1_000_000)
    offset, _ = offset_and_delay(*t)
    assert offset == pytest.approx((3_000_000 - 1_000_000) / 2, abs=1)


@settings(max_examples=40, deadline=None)
@given(st.floats(-5.0, 5.0), st.floats(-60.0, 60.0), st.sampled_from(["lan", "wifi", "congested"]), st.integers(0, 10**6))
def test_estimator_recovers_offset_and_drift(offset_s, drift_ppm, profile, seed):
    clock = SkewedClock(offset_ns=int(offset_s * 1e9), drift_ppm=drift_ppm, epoch_ns=0)
    net = NetworkModel(profile, seed=seed)
    est = ClockEstimator()
    true_ns = 10**12
    # Noisier links need a longer span for the slope: spacing as the camera's resync bursts give.
    spacing_ns = {"lan": 120_000_000, "wifi": 500_000_000, "congested": 1_000_000_000}[profile]
    for _ in range(96):
        up, down = net.delay_ns(), net.delay_ns()
        true_ns += spacing_ns
        if up is None or down is None:
            continue
        est.add_exchange(*simulate_exchange(clock, true_ns, up, down))
    e = est.estimate(clock.from_true_ns(true_ns))
    true_offset = true_ns - clock.from_true_ns(true_ns)
    bound = {"lan": 0.3e6, "wifi": 3e6, "congested": 12e6}[profile]
    assert abs(e.host_from_local_ns - true_offset) < bound
    # d(host - local)/d(local) = -drift / (1 + drift): the sign convention of the estimate
    # within what the estimator itself states (5 sigma; asymmetric delays are not Gaussian)
    assert e.drift_uncertainty_ppm > 0
    assert abs(e.host_from_local_drift_ppm + drift_ppm) < 5 * e.drift_uncertainty_ppm + 0.5
    assert e.uncertainty_ns > 0


def test_filtered_beats_single_exchange_on_wifi():
    rng_errors_single, rng_errors_filtered = [], []
    for seed in range(30):
        clock = SkewedClock(offset_ns=1_234_567_890, drift_ppm=20.0, epoch_ns=0)
        net = NetworkModel("wifi", seed=seed)
        est = ClockEstimator()
        true_ns, last = 10**12, None
        for _ in range(48):
            up, down = net.delay_ns(), net.delay_ns()
            true_ns += 50_000_000
            if up is None or down is None:
                continue
            last = simulate_exchange(clock, true_ns, up, down)
            est.add_exchange(*last)
        truth = true_ns - clock.from_true_ns(true_ns)
        rng_errors_single.append(abs(single_exchange_estimate(*last).host_from_local_ns - truth))
        rng_errors_filtered.append(abs(est.estimate(clock.from_true_ns(true_ns)).host_from_local_ns - truth))
    assert np.mean(rng_errors_filtered) * 3 < np.mean(rng_errors_single)


def test_clock_step_detected_and_window_restarts():
    clock = SkewedClock(offset_ns=0, epoch_ns=0)
    est = ClockEstimator()
    true_ns = 10**12
    for _ in range(20):
        true_ns += 10**8
        assert not est.add_exchange(*simulate_exchange(clock, true_ns, 500_000, 500_000))
    clock.step(3_000_000_000)
    true_ns += 10**8
    assert est.add_exchange(*simulate_exchange(clock, true_ns, 500_000, 500_000))
    assert est.estimate().host_from_local_ns == pytest.approx(-3_000_000_000, abs=1e3)


def test_convention_local_clock_shift_keeps_the_host_time():
    """A local clock step seen without the network (shift_local_clock): the samples move with it, so
    the estimate maps the new local time to the same host time, and the step is counted."""
    clock = SkewedClock(offset_ns=500_000_000, drift_ppm=30.0, epoch_ns=0)
    est = ClockEstimator()
    true_ns = 10**12
    for _ in range(40):
        true_ns += 10**8
        est.add_exchange(*simulate_exchange(clock, true_ns, 400_000, 400_000))
    local_before = clock.from_true_ns(true_ns)
    host_before = est.estimate(local_before).to_host_ns(local_before)
    clock.step(-2_000_000_000)
    est.shift_local_clock(-2_000_000_000)
    local_after = clock.from_true_ns(true_ns)
    assert est.steps == 1
    assert est.estimate(local_after).to_host_ns(local_after) == pytest.approx(host_before, abs=1_000)
    # the next exchange agrees with the moved window: no second step
    assert not est.add_exchange(*simulate_exchange(clock, true_ns + 10**8, 400_000, 400_000))


def test_convention_local_from_host_inverts_host_from_local():
    """local_from_host_ns(host) is the local instant with local + host_from_local_ns(local) = host,
    drift included, for an instant seconds after the newest sample."""
    clock = SkewedClock(offset_ns=-1_500_000_000, drift_ppm=-40.0, epoch_ns=0)
    est = ClockEstimator()
    true_ns = 10**12
    for _ in range(130):  # 13 s: beyond CLOCK_MIN_DRIFT_SPAN_NS, so the drift is fitted
        true_ns += 10**8
        est.add_exchange(*simulate_exchange(clock, true_ns, 300_000, 300_000))
    host_target_ns = true_ns + 3 * 10**9
    local_ns, e = est.local_from_host_ns(host_target_ns)
    assert e.to_host_ns(local_ns) == pytest.approx(host_target_ns, abs=1)
    assert local_ns == pytest.approx(clock.from_true_ns(host_target_ns), abs=50_000)


def test_trigger_plan_covers_worst_camera():
    at = plan_capture_at_ns(1000, [5e6, 20e6], [1e6, 2e6], allowance_ns=100_000_000, sigmas=3)
    assert at == 1000 + 20e6 + 6e6 + 100_000_000
    assert plan_capture_at_ns(0, [], [], allowance_ns=7) == 7


def test_phase_shift_lands_a_frame_on_target():
    period, frame, target = 33_333_333, 1_000_000_123, 1_234_567_890
    shift = phase_shift_ns(period, frame, target)
    assert abs(shift) <= period / 2
    assert (target - (frame + shift)) % period == 0
    assert nearest_frame_ns(np.array([0, 10, 20]), 14) == (1, 10)
