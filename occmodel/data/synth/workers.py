"""A few worker processes, each on a pipe of its own, for the synthetic generator's keyframe jobs.

Why not ``multiprocessing.Pool``: its helper threads and shared queues are what can deadlock in
``Pool.terminate`` (cpython#73945, #96995), and its worker handler replaces a killed worker with a new
one, so a pool cannot be stopped for certain by killing its workers. Here there is no thread and no
shared lock: the parent hands each worker one job at a time over that worker's own pipe (the next as
soon as a result is back, so work stays in job order), and stopping is SIGKILL + wait on processes
the parent alone owns. A worker that dies is reported as an error, not waited for forever.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from multiprocessing.connection import wait as wait_any
from typing import Any, Callable, Iterable, Iterator


class WorkerDied(RuntimeError):
    pass


def _serve(conn, fn: Callable, initializer: Callable | None) -> None:
    # Ctrl-C reaches the whole process group; the parent decides what stops (and kills us), so a
    # worker neither dies with a traceback of its own nor hands a KeyboardInterrupt back.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer()
    while True:
        try:
            job = conn.recv()
        except EOFError:  # the parent is gone
            return
        if job is None:
            return
        try:
            out = ("ok", fn(job))
        except BaseException as e:  # noqa: BLE001 - handed to the parent, which raises it
            out = ("error", e)
        try:
            conn.send(out)
        except Exception as e:  # an unpicklable exception or result: say what it was
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))


class Workers:
    """``n`` processes running ``fn`` on jobs; ``imap_unordered`` yields results as they finish."""

    def __init__(self, n: int, fn: Callable, initializer: Callable | None = None) -> None:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")
        self.procs, self.conns = [], []
        for i in range(n):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child, fn, initializer), name=f"occviz-synth-{i}", daemon=True)
            p.start()
            child.close()
            self.procs.append(p)
            self.conns.append(parent)

    def imap_unordered(self, jobs: Iterable) -> Iterator[Any]:
        todo = iter(jobs)
        busy = {}  # connection -> its process

        def hand(conn, proc) -> None:
            job = next(todo, None)
            if job is not None:
                conn.send(job)
                busy[conn] = proc

        for conn, proc in zip(self.conns, self.procs):
            hand(conn, proc)
        while busy:
            for conn in wait_any(list(busy)):
                proc = busy.pop(conn)
                try:
                    status, value = conn.recv()
                except (EOFError, OSError):  # not reaped here: close()/kill() alone wait on processes
                    raise WorkerDied(f"synthesis worker {proc.name} ended before its job was done") from None
                if status == "error":
                    raise value
                hand(conn, proc)
                yield value

    def alive(self) -> bool:
        return any(p.is_alive() for p in self.procs)

    def close(self, wait: float = 10.0) -> None:
        """Once no job is out: ask the workers to stop; any still running after ``wait`` seconds is
        killed. Every worker has been reaped when this returns."""
        for conn in self.conns:
            try:
                conn.send(None)
            except OSError:  # that worker is gone already
                pass
        for p in self.procs:
            p.join(wait)
            if p.exitcode is None:
                p.kill()
                p.join()
        for conn in self.conns:
            conn.close()

    def kill(self) -> None:
        """Stop now, from any thread: kill every worker (mid-job or not) and reap it. A thread
        inside imap_unordered then gets WorkerDied."""
        for p in self.procs:
            if p.exitcode is None:
                p.kill()
        for p in self.procs:
            p.join()
