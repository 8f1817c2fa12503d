"""Process pools that are safe next to Embree.

A child forked from a process that has already used Embree can deadlock (Embree's worker threads do not
survive `fork`), so pools start their workers with "forkserver" where the platform has it and "spawn"
otherwise. A script that uses such a pool needs the usual `if __name__ == "__main__":` guard.
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.context import BaseContext


def pool_context(preload: list[str] | None = None) -> BaseContext:
    """The multiprocessing context for worker pools; `preload` names modules the forkserver imports once,
    so each worker starts without importing them again."""
    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    if preload and ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(preload)
    return ctx
