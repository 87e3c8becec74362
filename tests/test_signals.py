"""SIGINT / SIGTERM as a stop request honoured between steps (d2p_rl/signals.py)."""

import signal

import pytest

from d2p_rl.signals import STOP_SIGNALS, StopRequest, ignore_stop_signals


@pytest.mark.parametrize("signum", STOP_SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_a_signal_becomes_a_request_and_a_second_one_interrupts_at_once(signum):
    before = signal.getsignal(signum)
    with StopRequest() as stop:
        assert not stop.pending and stop.name == ""
        signal.raise_signal(signum)  # the process goes on: the loop decides when to stop
        assert stop.pending and stop.name == signal.Signals(signum).name
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signum)
    assert signal.getsignal(signum) is before  # the previous handler is back


def test_an_ignored_signal_stays_ignored():
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a job a shell started in the background
    try:
        with StopRequest() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) == stop._handle
            signal.raise_signal(signal.SIGINT)
            assert not stop.pending
    finally:
        signal.signal(signal.SIGINT, before)


def test_workers_ignore_the_stop_signals():
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    try:
        ignore_stop_signals(0)  # a DataLoader worker_init_fn's call
        assert all(signal.getsignal(s) is signal.SIG_IGN for s in STOP_SIGNALS)
    finally:
        for s, h in before.items():
            signal.signal(s, h)
