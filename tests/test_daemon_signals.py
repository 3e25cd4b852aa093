"""Signals to the daemon process: a second SIGINT/SIGTERM always ends it, whatever its main
thread was doing when the signal came (the reported run: two SIGTERMs within a millisecond,
the way `timeout` sends them, and the daemon hung in its shutdown for minutes)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.errors import EXIT_HELD, EXIT_OK
from test_daemon_fakes import free_port

HERE = Path(__file__).resolve().parent


def _start(*extra: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, str(HERE / "daemon_on_fakes.py"), f"tcp/127.0.0.1:{free_port()}", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 60
    for line in proc.stdout:
        if line.strip() == "ready":
            return proc
        assert time.monotonic() < deadline and proc.poll() is None, line
    raise AssertionError(f"the daemon did not come up (exit {proc.wait()})")


def _until(proc: subprocess.Popen, text: str) -> None:
    for line in proc.stdout:
        if text in line:
            return
    raise AssertionError(f"no '{text}' before exit {proc.wait()}")


def _finish(proc: subprocess.Popen, timeout_s: float) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"the daemon was still running {timeout_s:g} s after the signals")


def test_the_second_signal_ends_the_daemon_even_while_its_shutdown_holds_a_lock_for_ever():
    """The main thread is inside the bridge's hold, its lock taken, when the second SIGTERM
    comes, and that command never returns (a wedged driver). A handler that held the bridge
    itself would wait for the lock for ever; the process ends, held, within
    SECOND_SIGNAL_EXIT_S of the second signal."""
    from app.daemon.core import SECOND_SIGNAL_EXIT_S

    proc = _start("--slow-hold", "1000")
    try:
        proc.send_signal(signal.SIGTERM)
        _until(proc, "hold: started")
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert _finish(proc, SECOND_SIGNAL_EXIT_S + 10.0) == EXIT_HELD
        assert time.monotonic() - t0 < SECOND_SIGNAL_EXIT_S + 5.0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_two_signals_a_millisecond_apart_end_it():
    """As `timeout` sends them: to the process, then to its group."""
    proc = _start()
    os.kill(proc.pid, signal.SIGTERM)
    os.kill(proc.pid, signal.SIGTERM)
    assert _finish(proc, 15.0) in (EXIT_OK, EXIT_HELD)  # idle: held or not, the robot was at rest


def test_stop_signals_note_each_signal_and_give_the_old_handlers_back():
    """The long-running commands' handler (sim-bridge, recorder, router, can-log) only notes the
    signal; the main loop wakes for it; the replaced handlers come back on leaving."""
    from app.signals import StopSignals

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with StopSignals() as stop:
        assert not stop and stop.first is None
        assert signal.getsignal(signal.SIGTERM) == stop._note
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        t0 = time.monotonic()
        stop.sleep_until_signalled(0.01)
        assert time.monotonic() - t0 < 5.0
        assert stop and stop.got == [signal.SIGTERM, signal.SIGINT] and stop.first == signal.SIGTERM
    assert {s: signal.getsignal(s) for s in before} == before
    woken = StopSignals()
    woken.sleep_until_signalled(0.01, until=lambda: True)  # a condition of the caller ends the wait too
    assert not woken
