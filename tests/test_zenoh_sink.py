"""ZenohSink with a tracker in another process: pose message round trip, the status queryable for a late
joiner, liveliness put/delete on clean stop and on a kill, reliable events, never raising/blocking."""
import json
import signal
import time

import numpy as np
import pytest
import zenoh

from scipy.spatial.transform import Rotation

from devices.rotation import mat_to_quat_wxyz, mat_to_quat_xyzw
from tracker.bench.zenoh import _Child, free_port, start_child, stop_child, synthetic_estimate
from tracker.core.geometry import quat_xyzw_to_mat, random_rotation
from tracker.sinks import Sink
from tracker.sinks.zenoh import ZenohSink, ZenohSinkConfig
from tracker.core.types import PoseEstimate, TrackState
from tracker.wire.messages import LEGACY_POSE_SCHEMA, POSE_SCHEMA, SchemaError, decode_pose, encode_pose
from tracker.wire.zenoh_config import ZenohSettings, close_session, open_session


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture
def port():
    return free_port()


def test_pose_schema_round_trip_from_another_process(port):
    session = open_session(ZenohSettings.loopback(port))
    got = []
    sub = session.declare_subscriber("any6d/cam/*/pose", lambda s: got.append(
        (str(s.key_expr), str(s.encoding), s.express, s.congestion_control, s.payload.to_bytes())))
    proc, _ = start_child("pub", ["--port", str(port), "--tracker-id", "cam", "--objects", "mug,box",
                                  "--rate", "100", "--seconds", "20"])
    try:
        assert _wait(lambda: len(got) >= 20)
    finally:
        rc, summary, err = stop_child(proc)
    assert rc == 0, err
    sub.undeclare()
    close_session(session)
    keys = {g[0] for g in got}
    assert keys == {"any6d/cam/mug/pose", "any6d/cam/box/pose"}
    key, enc, express, cc, payload = got[-1]
    assert enc == f"application/json;{POSE_SCHEMA}"
    assert express and cc == zenoh.CongestionControl.DROP
    msg = decode_pose(payload, key)
    doc = json.loads(payload)
    assert set(doc) >= {"schema", "stamp_ns", "frame_id", "position", "orientation", "size", "confidence",
                        "state", "latency_ms", "frame_index"}
    i = ["mug", "box"].index(msg.object)
    ref = synthetic_estimate(i, msg.object, msg.frame_index)
    assert np.allclose(msg.T_cam_obj, ref.T_cam_obj, atol=1e-12)
    assert msg.size == ref.size_m and msg.confidence == 0.9 and msg.state == "TRACKING"
    assert msg.latency_ms == ref.latency_ms and msg.frame_id == ref.frame_id and msg.tracker == "cam"
    assert msg.seq == msg.frame_index + 1  # one pose per frame, seq counts from 1 per object
    seqs = [decode_pose(g[4]).seq for g in got if g[0] == key]
    assert seqs == sorted(seqs)


def test_status_queryable_for_a_late_joiner_and_liveliness_on_clean_stop(port):
    proc, _ = start_child("pub", ["--port", str(port), "--tracker-id", "cam", "--objects", "mug",
                                  "--rate", "30", "--seconds", "20"])
    session = None
    try:
        time.sleep(0.5)
        session = open_session(ZenohSettings.loopback(port))  # joins after the tracker started
        events = []
        live = session.liveliness().declare_subscriber("any6d/*/alive", lambda s: events.append(
            (str(s.key_expr), s.kind)), history=True)
        assert _wait(lambda: ("any6d/cam/alive", zenoh.SampleKind.PUT) in events)
        replies = [r.ok for r in session.get("any6d/*/status", timeout=3) if r.ok]
        assert [str(r.key_expr) for r in replies] == ["any6d/cam/status"]
        st = json.loads(replies[0].payload.to_bytes())
        for k in ("state", "fps", "drops", "latency_ms", "device", "model", "uptime_s"):
            assert k in st, k
        assert st["state"] == "TRACKING" and st["device"] == "synthetic" and st["schema"] == "any6d.status/1"
        assert _wait(lambda: json.loads(next(iter(
            [r.ok for r in session.get("any6d/cam/status", timeout=3) if r.ok])).payload.to_bytes())
            ["objects"].get("mug", {}).get("seq", 0) > 0)
    finally:
        rc, summary, err = stop_child(proc)
    assert rc == 0, err
    assert _wait(lambda: ("any6d/cam/alive", zenoh.SampleKind.DELETE) in events, 5)
    assert [r for r in session.get("any6d/*/status", timeout=1) if r.ok] == []
    live.undeclare()
    close_session(session)


def test_liveliness_vanishes_when_the_tracker_is_killed(port):
    session = open_session(ZenohSettings.loopback(port))
    events = []
    live = session.liveliness().declare_subscriber("any6d/**", lambda s: events.append(s.kind), history=True)
    proc, _ = start_child("pub", ["--port", str(port), "--tracker-id", "cam", "--rate", "30", "--seconds", "20"])
    try:
        assert _wait(lambda: zenoh.SampleKind.PUT in events)
        proc.send_signal(signal.SIGKILL)
        assert _wait(lambda: zenoh.SampleKind.DELETE in events, 8)
    finally:
        stop_child(proc)
        live.undeclare()
        close_session(session)


def test_events_are_reliable_and_ordered(port):
    session = open_session(ZenohSettings.loopback(port))
    got = []
    sub = session.declare_subscriber("any6d/t/events", lambda s: got.append(
        (s.congestion_control, json.loads(s.payload.to_bytes()))))
    sink = ZenohSink(ZenohSinkConfig(tracker_id="t", status_period_s=0), session=session)
    states = [TrackState.INIT, TrackState.TRACKING, TrackState.TRACKING, TrackState.LOST, TrackState.TRACKING]
    for n, s in enumerate(states):
        sink.write(PoseEstimate("mug", np.eye(4), 0.5, s, n, n))
    sink.update_status({"state": "TRACKING"})
    sink.close()
    assert _wait(lambda: got and got[-1][1]["event"] == "stop", 5)
    sub.undeclare()
    close_session(session)
    assert all(cc == zenoh.CongestionControl.BLOCK for cc, _ in got)
    kinds = [(d["event"], d.get("previous"), d.get("state")) for _, d in got]
    assert kinds[0][0] == "start" and kinds[-1][0] == "stop"
    assert [k[1:] for k in kinds if k[0] == "state"] == [(None, "INIT"), ("INIT", "TRACKING"),
                                                         ("TRACKING", "LOST"), ("LOST", "TRACKING")]


def test_write_never_raises_and_stays_fast_when_the_session_is_gone(port):
    session = open_session(ZenohSettings.loopback(port))
    sink = ZenohSink(ZenohSinkConfig(tracker_id="t", objects=("mug",)), session=session)
    assert isinstance(sink, Sink)
    sink.write(synthetic_estimate(0, "mug", 0))
    assert sink.publish_errors == 0 and sink.published == 1
    close_session(session)  # e.g. the pipeline's shared session torn down first
    t0 = time.perf_counter()
    for n in range(1, 200):
        sink.write(synthetic_estimate(0, "mug", n))
    assert time.perf_counter() - t0 < 2.0
    assert sink.publish_errors >= 199  # the poses, plus the worker's state-change event
    sink.update_status({"state": "LOST"})
    t0 = time.perf_counter()
    sink.close()
    sink.close()  # idempotent
    assert time.perf_counter() - t0 < 2.0
    sink.write(synthetic_estimate(0, "mug", 999))  # after close: ignored, no error


def test_publishing_with_a_frozen_subscriber_does_not_stall(port):
    # A subscriber process that stops reading (SIGSTOP) must cost the publisher nothing noticeable;
    # the bench measures the figure, this guards against a regression to blocking.
    sink = ZenohSink(ZenohSinkConfig(tracker_id="bench", objects=("obj0",)), settings=ZenohSettings.loopback(port))
    child = _Child(["sub", "--port", str(port)])
    try:
        assert _wait(lambda: sink.has_subscribers("obj0"))
        child.proc.send_signal(signal.SIGSTOP)
        worst = 0.0
        for n in range(2000):
            t0 = time.perf_counter()
            sink.write(synthetic_estimate(0, "obj0", n))
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 0.1  # generous: a loaded 2-core CI box preempts; blocking would be seconds
        t0 = time.perf_counter()
        sink.close()
        assert time.perf_counter() - t0 < 3.0
    finally:
        child.proc.send_signal(signal.SIGCONT)
        child.kill()
        sink.close()


def test_decode_pose_rejects_bad_payloads():
    est = synthetic_estimate(1, "mug", 3)
    good = json.loads(encode_pose(est, 4, "cam"))
    assert decode_pose(json.dumps(good)).seq == 4
    assert good["schema"] == POSE_SCHEMA != LEGACY_POSE_SCHEMA
    assert decode_pose(json.dumps({**good, "schema": LEGACY_POSE_SCHEMA})).seq == 4  # an older tracker
    with pytest.raises(SchemaError, match="schema"):
        decode_pose(json.dumps({**good, "schema": "any6d.pose_log/1"}))  # a pose-log line is not a message
    with pytest.raises(SchemaError, match="not JSON"):
        decode_pose(b"\xff")
    with pytest.raises(SchemaError, match="schema"):
        decode_pose(json.dumps({**good, "schema": "other/1"}))
    with pytest.raises(SchemaError, match="position"):
        decode_pose(json.dumps({k: v for k, v in good.items() if k != "position"}))
    with pytest.raises(SchemaError, match="orientation"):
        decode_pose(json.dumps({**good, "orientation": [0, 0, 1]}))


def test_the_one_quaternion_conversion_is_unit_w_positive_and_matches_scipy():
    rng = np.random.default_rng(0)
    mats = [random_rotation(rng) for _ in range(500)] + [np.diag(d) for d in
                                                         ([1, -1, -1.], [-1, 1, -1.], [-1, -1, 1.], [1, 1, 1.])]
    for R in mats:
        q = np.array(mat_to_quat_xyzw(R.tolist()))
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(quat_xyzw_to_mat(q), R, atol=1e-12)
        ref = Rotation.from_matrix(R).as_quat()
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12
        assert mat_to_quat_wxyz(R) == [q[3], *q[:3]]


def test_sink_rejects_wildcard_prefix():
    with pytest.raises(ValueError):
        ZenohSinkConfig(tracker_id="t", prefix="any6d/*").effective_prefix
