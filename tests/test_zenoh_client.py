"""The Python client API against a tracker in another process."""
import time

import pytest

from tracker.bench.zenoh import free_port, start_child, stop_child
from tracker.wire.client import PoseClient, PoseMessage
from tracker.wire.zenoh_config import ZenohSettings


def test_the_documented_import_still_works():
    from tracker.client import PoseClient as documented  # the README's example
    assert documented is PoseClient


@pytest.fixture
def tracker():
    port = free_port()
    proc, info = start_child("pub", ["--port", str(port), "--tracker-id", "cam", "--objects", "mug,box",
                                     "--rate", "50", "--seconds", "30"])
    yield port, info
    rc, _, err = stop_child(proc)
    assert rc == 0, err


def test_three_lines(tracker):
    port, _ = tracker
    with PoseClient(settings=ZenohSettings.loopback(port)) as client:
        poses = list(client.poses(timeout=10, count=10))
    assert len(poses) == 10 and all(isinstance(p, PoseMessage) for p in poses)
    assert {p.object for p in poses} == {"mug", "box"}
    p = poses[-1]
    assert len(p.position) == 3 and len(p.orientation) == 4 and p.T_cam_obj.shape == (4, 4)
    assert 0 <= p.transport_ms < 1000


def test_latest_alive_status_and_filter(tracker):
    port, info = tracker
    with PoseClient("any6d/cam", settings=ZenohSettings.loopback(port), objects=("box",)) as client:
        assert client.wait_alive(10)
        assert client.alive() == {"any6d/cam"}
        assert client.next_pose(timeout=10).object == "box"
        time.sleep(0.2)
        assert client.latest("mug") is None  # filtered out
        assert client.latest("box").tracker == "cam"
        assert set(client.latest()) == {("any6d/cam", "box")}
        st = client.status()
        assert st["any6d/cam"]["state"] == "TRACKING" and st["any6d/cam"]["zid"] == info["zid"]


def test_poses_timeout_with_no_tracker():
    t0 = time.monotonic()
    with PoseClient(settings=ZenohSettings.loopback(free_port())) as client:
        assert list(client.poses(timeout=0.5)) == []
        assert client.status(timeout=0.5) == {} and client.alive() == set()
    assert time.monotonic() - t0 < 5
