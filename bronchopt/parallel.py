"""Process pools that are safe next to Embree and quiet on Ctrl-C.

A child forked from a process that has already used Embree can deadlock (Embree's worker threads do not
survive `fork`), so pools start their workers with "forkserver" where the platform has it and "spawn"
otherwise. A script that uses such a pool needs the usual `if __name__ == "__main__":` guard.

Ctrl-C sends SIGINT to the whole process group, workers included: `quiet_pool` workers ignore it, so only
the parent sees the `KeyboardInterrupt`; leaving the `with` block by any exception terminates them
(SIGTERM, which ends them without a traceback). One line from the command line, no worker tracebacks.
A worker whose initializer fails hands the error to the parent through its first task.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
from multiprocessing.context import BaseContext
from multiprocessing.pool import Pool
from typing import Callable, Iterator


def pool_context(preload: list[str] | None = None) -> BaseContext:
    """The multiprocessing context for worker pools; `preload` names modules the forkserver imports once,
    so each worker starts without importing them again."""
    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    if preload and ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(preload)
    return ctx


_INIT_ERROR: Exception | None = None


def _quiet_init(initializer: Callable | None, args: tuple) -> None:
    global _INIT_ERROR
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if initializer is not None:
        # An initializer that raises would make the pool start replacement workers for ever; the error is
        # kept and raised by the first task instead (`raise_init_error`), so it reaches the parent.
        try:
            initializer(*args)
        except Exception as e:
            _INIT_ERROR = e


def raise_init_error() -> None:
    """In a `quiet_pool` worker: raise the exception its initializer raised, if any. Task functions call
    this first."""
    if _INIT_ERROR is not None:
        raise _INIT_ERROR


@contextlib.contextmanager
def quiet_pool(ctx: BaseContext, processes: int, initializer: Callable | None = None,
               initargs: tuple = ()) -> Iterator[Pool]:
    """`ctx.Pool(processes, initializer, initargs)` whose workers ignore SIGINT; terminated on exit."""
    pool = ctx.Pool(processes, initializer=_quiet_init, initargs=(initializer, initargs))
    try:
        yield pool
    finally:
        pool.terminate()
        pool.join()
