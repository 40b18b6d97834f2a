"""SIGTERM (and SIGHUP) end the program the way Ctrl-C does: by unwinding.

Python's default for SIGTERM is to die on the spot, so ``finally`` blocks never run: a temporary
``.partial`` file stays behind and a spawned server keeps listening. ``install()`` turns the signal
into ``Terminated`` (a SystemExit with the shell's code 128 + signal) raised in the main thread, so
the same cleanup as for an exception runs. A second signal while unwinding gets the default action,
so a cleanup that hangs can still be stopped.
"""

from __future__ import annotations

import signal
import threading


class Terminated(SystemExit):
    """The process was asked to stop by a signal."""


_SIGNALS = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None)


def _handler(signum, _frame):
    for s in _SIGNALS:  # a second signal while cleaning up: the default action (die now)
        signal.signal(s, signal.SIG_DFL)
    raise Terminated(128 + signum)


def install() -> bool:
    """Install the handlers (main thread only; elsewhere Python cannot set them). True if installed."""
    if threading.current_thread() is not threading.main_thread():
        return False
    for s in _SIGNALS:
        if signal.getsignal(s) is signal.SIG_IGN:  # nohup: the user asked to ignore it
            continue
        signal.signal(s, _handler)
    return True
