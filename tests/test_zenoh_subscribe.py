"""`any6d subscribe`, bounded, against a tracker in another process."""
import json
import os
import subprocess
import sys
from pathlib import Path

from tracker.bench.zenoh import free_port, start_child, stop_child

ROOT = Path(__file__).resolve().parent.parent


def _subscribe(*args, timeout=60):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "tracker.cli", "subscribe", *args], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT)


def _subscribe_to_a_tracker(rate: int, *args):
    """`any6d subscribe ARGS` while tracker "cam" publishes mug and box at `rate` Hz in another process;
    returns the subscribe result and the tracker's exit code and stderr."""
    port = free_port()
    proc, _ = start_child("pub", ["--port", str(port), "--tracker-id", "cam", "--objects", "mug,box",
                                  "--rate", str(rate), "--seconds", "40"])
    try:
        r = _subscribe("--zenoh-port", str(port), *args)
    finally:
        rc, _, err = stop_child(proc)
    assert r.returncode == 0, r.stderr
    return r, rc, err


def test_json_lines_with_count_bound():
    r, rc, err = _subscribe_to_a_tracker(50, "--json", "--count", "20", "--seconds", "20")
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    types = [x["type"] for x in lines]
    assert types.count("pose") == 20
    assert "alive" in types and "status" in types
    alive = next(x for x in lines if x["type"] == "alive")
    assert alive == {"type": "alive", "prefix": "any6d/cam", "alive": True}
    status = next(x for x in lines if x["type"] == "status")
    assert status["state"] == "TRACKING" and status["key"] == "any6d/cam/status"
    pose = [x for x in lines if x["type"] == "pose"][-1]
    assert pose["object"] in ("mug", "box") and len(pose["orientation"]) == 4
    assert pose["rate_hz"] > 0 and pose["transport_ms"] >= 0
    assert rc == 0, err


def test_table_shows_one_line_per_object_and_the_tracker():
    r, _, _ = _subscribe_to_a_tracker(30, "--table", "--seconds", "2.5", "--interval", "1")
    final = r.stdout.strip().split("=" * 40)[-2]  # the last refresh
    assert "any6d/cam: ALIVE" in final and "state=TRACKING" in final
    rows = [ln for ln in final.splitlines() if ln.startswith("any6d/cam/")]
    assert sorted(ln.split()[0] for ln in rows) == ["any6d/cam/box", "any6d/cam/mug"]
    assert all(float(ln.split()[3]) > 5 for ln in rows)  # rate_hz column


def test_bounded_without_a_tracker_and_bad_config(tmp_path):
    r = _subscribe("--zenoh-port", str(free_port()), "--json", "--count", "1", "--seconds", "1")
    assert r.returncode == 1 and "got 0 of 1" in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("mode: banana\n")
    r = _subscribe("-c", str(bad), "--seconds", "1")
    assert r.returncode == 2 and "'mode'" in r.stderr and "Traceback" not in r.stderr
