"""The sinks' background writer: bounded queue, which item a full queue drops, the idle callback, close."""
import threading
import time

from tracker.sinks.writer import BackgroundWriter


def _blocked(keep, maxsize=2):
    """A writer whose handler waits on `gate`, so the queue fills; returns (writer, gate, handled)."""
    gate, started, handled = threading.Event(), threading.Event(), []

    def handle(item):
        started.set()
        gate.wait(5)
        handled.append(item)
    w = BackgroundWriter(handle, "test-writer", maxsize, keep=keep)
    w.put("first")
    assert started.wait(5)  # the worker holds "first": the queue is empty again
    return w, gate, handled


def test_keep_oldest_drops_what_does_not_fit_and_close_drains_in_order():
    w, gate, handled = _blocked("oldest")
    assert [w.put(i) for i in range(4)] == [True, True, False, False]
    assert w.dropped == 2
    gate.set()
    assert w.close(timeout=5)
    assert handled == ["first", 0, 1]


def test_keep_newest_drops_the_oldest_waiting_item():
    w, gate, handled = _blocked("newest")
    assert all(w.put(i) for i in range(4))
    assert w.dropped == 2
    assert w.close(timeout=0.05) is False  # still busy with "first"; the stop took the oldest place
    gate.set()
    assert w.close(timeout=5)
    assert handled == ["first", 3] and w.dropped == 3


def test_idle_callback_runs_when_nothing_arrives_and_a_true_handler_result_resets_it():
    idle = []
    w = BackgroundWriter(lambda item: item == "status", "test-writer", 4, keep="newest", idle_s=0.1,
                         on_idle=lambda: idle.append(time.monotonic()))
    time.sleep(0.55)
    assert 2 <= len(idle) <= 5
    n = len(idle)
    for _ in range(30):  # a status every 10 ms keeps the 100 ms idle clock from running out
        w.put("status")
        time.sleep(0.01)
    assert len(idle) <= n + 1
    assert w.close(timeout=5)
