"""Through a router: tracker and subscriber are both Zenoh clients of a router-mode Python session
(zenohd stays out of CI); the router is killed and restarted and the tracker carries on publishing."""
import time

from tracker.bench.zenoh import free_port, start_child, stop_child
from tracker.wire.client import PoseClient
from tracker.wire.zenoh_config import ROUTER_YAML, ZenohSettings


def test_router_restart_tracker_reconnects():
    port = free_port()
    router, _ = start_child("router", ["--port", str(port), "--seconds", "60"])
    ep = f"tcp/127.0.0.1:{port}"
    tracker, _ = start_child("pub", ["--mode", "client", "--connect", ep, "--tracker-id", "cam",
                                     "--objects", "mug", "--rate", "50", "--seconds", "60"])
    router2 = None
    try:
        # The subscriber uses config/router.yaml, with the endpoint overridden like `-e` would.
        with PoseClient(settings=ZenohSettings(config_file=str(ROUTER_YAML), connect=(ep,))) as client:
            first = client.next_pose(timeout=10)
            assert first is not None and first.object == "mug"
            router.kill()
            router.wait()
            time.sleep(1.0)
            assert tracker.poll() is None  # no crash while the router is gone
            router2, _ = start_child("router", ["--port", str(port), "--seconds", "60"])
            t_restart = time.time_ns()
            deadline = time.monotonic() + 15
            after = None
            while time.monotonic() < deadline:
                p = client.next_pose(timeout=1)
                if p is not None and p.sent_ns > t_restart:
                    after = p
                    break
            assert after is not None, "no pose after the router restarted"
            assert after.seq > first.seq + 25  # it kept publishing (and counting) through the outage
            assert client.wait_alive(5)
    finally:
        rc, summary, err = stop_child(tracker)
        for r in (router, router2):
            if r is not None:
                stop_child(r)
    assert rc == 0, err
    assert "Traceback" not in err
    assert summary["steps"] > 0 and summary["published"] == summary["steps"]
