"""Process helpers shared by the tests: a free localhost port, a two-rank DDP launch, the
children of a process."""

from __future__ import annotations

import faulthandler
import json
import os
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

TESTS = Path(__file__).resolve().parents[1]  # tests/, where `helpers` is a package


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_ranks(
    worker: Callable[..., Any], args: tuple[Any, ...], nprocs: int = 2, timeout_s: float = 300
) -> None:
    """Run `worker(rank, *args)` in `nprocs` processes and wait (at most `timeout_s`) for all.

    The ranks fork from a fresh interpreter, not from pytest: by this point in the suite the pytest
    process has run numba, open3d and torch thread pools, and a fork while one of their threads
    holds a lock leaves a child that waits forever (it happened once in CI). A fresh interpreter
    imports only the test module, so fork is safe and cheap. A rank that hangs prints every
    thread's stack (faulthandler) before it is stopped, and that stack is in the failure message.
    `args` must be JSON values (ports, paths as str).
    """
    launch = [
        sys.executable, "-c", "from helpers import procs; procs._launch_ranks()",
        worker.__module__, worker.__qualname__, str(nprocs), str(timeout_s - 20), json.dumps(args),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), *sys.path])}
    try:
        done = subprocess.run(
            launch, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired as e:
        raise AssertionError(f"DDP workers did not finish in {timeout_s} s:\n{e.stderr}") from e
    assert done.returncode == 0, (
        f"DDP workers failed (exit {done.returncode}):\n{done.stderr[-6000:]}"
    )


def _launch_ranks() -> None:
    """The fresh interpreter of `run_ranks`: fork the ranks and join them."""
    import importlib

    import torch.multiprocessing as mp

    module, qualname, nprocs, hang_s, args = sys.argv[1:]
    worker = getattr(importlib.import_module(module), qualname)
    mp.start_processes(
        _rank, args=(worker, float(hang_s), *json.loads(args)), nprocs=int(nprocs),
        start_method="fork",
    )  # fmt: skip


def _rank(rank: int, worker: Callable[..., Any], hang_s: float, *args: Any) -> None:
    faulthandler.dump_traceback_later(hang_s, exit=True)  # a hang ends with its stacks on stderr
    worker(rank, *args)
    faulthandler.cancel_dump_traceback_later()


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
