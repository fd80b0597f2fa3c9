"""Process helpers shared by the tests: a free localhost port, a two-rank DDP launch, the
children of a process."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from pathlib import Path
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


def child_pids(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out
