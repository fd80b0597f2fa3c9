"""Process helpers shared by the tests: a free localhost port and a two-rank DDP launch."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_ranks(worker: Callable[..., Any], args: tuple[Any, ...], nprocs: int = 2) -> None:
    """Run `worker(rank, *args)` in `nprocs` processes and wait (at most 300 s) for all of them.

    fork: the children inherit the imported modules (spawn would re-import torch in each, tens of
    seconds on 2 cores); the workers set one torch thread before any work, as DataLoader workers do.
    """
    import torch.multiprocessing as mp

    context = mp.start_processes(worker, args=args, nprocs=nprocs, join=False, start_method="fork")
    deadline = time.monotonic() + 300
    try:
        while not context.join(timeout=1):
            assert time.monotonic() < deadline, "DDP workers did not finish"
    finally:
        for proc in context.processes:
            if proc.is_alive():
                proc.kill()
