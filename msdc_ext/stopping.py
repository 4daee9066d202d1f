"""Stopping a long run without losing it: SIGINT (Ctrl-C) and SIGTERM (what a scheduler sends a job
before it kills it) are recorded instead of acted on at once, so that the training loop finishes the
step in flight, writes its checkpoint and then raises TrainingStopped, which the command line turns
into one line and the shell's exit code for the signal (130, 143)."""
import contextlib
import signal
import threading

__all__ = ["STOP_SIGNALS", "TrainingStopped", "StopRequest", "stop_requests", "ignore_stop_signals"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TrainingStopped(Exception):
    """A run stopped by a signal at a safe point, its state saved; the message says how to go on."""

    def __init__(self, signum, step, message):
        super().__init__(message)
        self.signum, self.step = signum, step

    @property
    def exit_code(self):
        return 128 + self.signum  # what a shell reports for a process ended by the signal


class _Interrupted(BaseException):
    """Raised by the handler inside StopRequest.unless_stopped only; never escapes it."""


class StopRequest:
    """The first stop signal received while active, as `signum` (None until one comes). Later
    signals change nothing: a checkpoint being written is finished, not cut short."""

    def __init__(self):
        self.signum = None
        self._interruptible = False

    def _record(self, signum, frame):
        first = self.signum is None
        if first:
            self.signum = signum
        if first and self._interruptible:
            raise _Interrupted

    def unless_stopped(self, work, *args, **kwargs):
        """work(*args, **kwargs), ended at once by a stop signal: for work with nothing to save (an
        evaluation). Returns its result, or None when a stop signal came before or during it."""
        if self.signum is not None:
            return None
        self._interruptible = True
        try:
            return work(*args, **kwargs)
        except _Interrupted:
            return None
        finally:
            self._interruptible = False


_active = None


@contextlib.contextmanager
def stop_requests():
    """A StopRequest that SIGINT and SIGTERM fill for the block, instead of raising KeyboardInterrupt or
    ending the process; nested blocks share the outermost one's. Outside the main thread, where Python
    cannot install signal handlers, the signals keep their usual effect and the request stays empty."""
    global _active
    if _active is not None:
        yield _active
        return
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {signum: signal.signal(signum, request._record) for signum in STOP_SIGNALS}
    _active = request
    try:
        yield request
    finally:
        _active = None
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def ignore_stop_signals(worker_id=None):
    """SIGINT and SIGTERM ignored from now on: in DataLoader workers (a worker_init_fn), which a terminal
    or a scheduler signals too, so that none dies under the main process while it saves, and in a
    process that has saved and is ending."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
