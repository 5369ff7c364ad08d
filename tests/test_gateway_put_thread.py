"""``gateway.cli.PutThread``: the daemon's zenoh puts from a thread of their own.

What the receive loop relies on: every message submitted is put once, in the order
submitted, by declared publishers of the right key; a put that fails stops the daemon (the
next submit raises) rather than letting it decode on with nothing published; a stalled
zenoh makes the loop wait at a bounded queue instead of growing memory; closing puts what
is queued first.
"""

from __future__ import annotations

import argparse
import queue
import threading
import time

import pytest

from common import config
from gateway.cli import PutFailed, PutThread, _loop, publish_batch
from gateway.core import Gateway


class Pub:
    def __init__(self, key: str, log: list[tuple[str, bytes, str]],
                 gate: threading.Event | None = None, fail_on: bytes | None = None):
        self.key, self.log, self.gate, self.fail_on = key, log, gate, fail_on

    def put(self, raw: bytes) -> None:
        if self.gate is not None:
            self.gate.wait()
        if raw == self.fail_on:
            raise OSError("session closed")
        self.log.append((self.key, raw, threading.current_thread().name))


def make(log: list, **kw) -> tuple[PutThread, list[str]]:
    declared: list[str] = []
    opts = {k: kw.pop(k) for k in ("maxsize", "stall_s") if k in kw}

    def get(key: str) -> Pub:
        declared.append(key)
        return Pub(key, log, **kw)
    return PutThread(get, **opts), declared


def test_every_message_is_put_once_in_order_off_the_callers_thread() -> None:
    log: list[tuple[str, bytes, str]] = []
    pt, declared = make(log)
    sent = [(f"k/{i % 11}", str(i).encode()) for i in range(5000)]
    for i in range(0, len(sent), 37):
        pt.submit(sent[i:i + 37])
    assert pt.close() is None
    assert [(k, r) for k, r, _ in log] == sent
    assert {n for *_, n in log} == {"gateway zenoh put"}
    assert sorted(declared) == sorted({k for k, _ in sent})  # one publisher per key


def test_the_receive_batch_order_survives_grouping_and_the_thread() -> None:
    # publish_batch groups decodes; the thread must still put frame order
    log: list[tuple[str, bytes, str]] = []
    pt, _ = make(log)
    frames = list(range(300))
    publish_batch(frames, lambda m: [(f"p/{m % 11}", b"%d" % m), (f"h/{m % 11}", b"h")]
                  if m % 50 == 0 else [(f"p/{m % 11}", b"%d" % m)], pt.submit)
    pt.close()
    want = [x for m in frames for x in ([(f"p/{m % 11}", b"%d" % m), (f"h/{m % 11}", b"h")]
                                        if m % 50 == 0 else [(f"p/{m % 11}", b"%d" % m)])]
    assert [(k, r) for k, r, _ in log] == want


def test_a_failed_put_stops_the_daemon_at_the_next_submit() -> None:
    log: list[tuple[str, bytes, str]] = []
    pt, _ = make(log, fail_on=b"3")
    pt.submit([("k", b"1"), ("k", b"2"), ("k", b"3"), ("k", b"4")])
    deadline = time.monotonic() + 5.0
    while pt.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(PutFailed, match="a zenoh put failed: OSError"):
        pt.submit([("k", b"5")])
    assert "session closed" in (pt.close() or "")
    assert [r for _, r, _ in log] == [b"1", b"2"]  # nothing after the failure


def test_a_stalled_put_makes_submit_wait_at_a_bounded_queue() -> None:
    log: list[tuple[str, bytes, str]] = []
    gate = threading.Event()
    pt, _ = make(log, gate=gate, maxsize=4)
    done = threading.Event()

    def feed() -> None:
        for i in range(10):
            pt.submit([("k", b"%d" % i)])
        done.set()
    th = threading.Thread(target=feed)
    th.start()
    # the thread holds one group in a put and the queue four more: the sixth waits
    assert not done.wait(0.5)
    gate.set()
    assert done.wait(5.0)
    th.join()
    pt.close()
    assert [r for _, r, _ in log] == [b"%d" % i for i in range(10)]


def test_close_puts_what_is_queued_first() -> None:
    log: list[tuple[str, bytes, str]] = []
    gate = threading.Event()
    pt, _ = make(log, gate=gate)
    for i in range(20):
        pt.submit([("k", b"%d" % i)])
    threading.Timer(0.2, gate.set).start()
    assert pt.close(timeout=5.0) is None
    assert len(log) == 20
    assert not pt.running


def test_a_put_that_never_returns_stops_the_daemon_within_the_stall_limit() -> None:
    # a put blocked for good (a BLOCK publisher behind a dead router): the receive loop
    # would go on feeding the watchdog while nothing is published
    log: list[tuple[str, bytes, str]] = []
    gate = threading.Event()
    pt, _ = make(log, gate=gate, stall_s=0.3)
    pt.submit([("k", b"1")])
    t0 = time.monotonic()
    with pytest.raises(PutFailed, match="has not returned for"):
        while time.monotonic() - t0 < 5.0:
            pt.submit([("k", b"more")])
            time.sleep(0.05)
    assert 0.3 <= time.monotonic() - t0 < 1.0
    problem = pt.close(timeout=0.2)
    assert problem is not None and "did not finish" in problem and pt.running
    gate.set()


def test_the_receive_loop_ends_on_a_failed_submit() -> None:
    # _loop must let the put thread's failure out (the daemon then exits non-zero), not
    # swallow it and decode on
    class IO:
        kernel_drops = 0

        def recv(self, timeout: float) -> list:
            time.sleep(min(timeout, 0.001))
            return []

    class Stop:
        def is_set(self) -> bool:
            return False

    calls = []

    def submit(msgs: list) -> None:
        calls.append(msgs)
        raise PutFailed("a zenoh put failed: OSError('gone')")

    cfg = config.load()
    t0 = time.monotonic()
    with pytest.raises(PutFailed):
        _loop(argparse.Namespace(duration=5.0, status_every=0), Gateway(cfg, t0=t0),
              IO(), None, queue.SimpleQueue(), Stop(), t0, submit=submit)  # type: ignore[arg-type]
    assert calls and time.monotonic() - t0 < 2.0  # at the first publication (health)
