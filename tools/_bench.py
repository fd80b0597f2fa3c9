"""Shared benchmark plumbing: machine line, load average, interleaved timing, process-tree RSS.

The rules it serves (docs/benchmarks.md): a measured thing and its baseline take turns in the same
process and run, so that a load change hits both; medians with min / max; CPU time beside wall time
(on a shared machine CPU seconds move far less than wall seconds); the load average is printed.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path


def machine() -> str:
    """'CPU model, N cores, RAM, python x, numpy y' for the head of a benchmark's output."""
    import numpy as np

    cpu = platform.machine()
    try:
        names = [
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (
        f"{cpu}, {os.cpu_count()} cores, {ram:.0f} GB RAM, python {platform.python_version()}, "
        f"numpy {np.__version__}"
    )


def load() -> str:
    """The 1 / 5 / 15-minute load averages, e.g. 'load 2.1 / 1.8 / 1.5'."""
    one, five, fifteen = os.getloadavg()
    return f"load {one:.1f} / {five:.1f} / {fifteen:.1f}"


@dataclass
class Samples:
    """Wall and CPU seconds of repeated runs of one thing."""

    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)


def spread(values: Sequence[float], scale: float = 1.0, fmt: str = ".2f") -> str:
    """'median (min - max)' of values times `scale`."""
    v = [x * scale for x in values]
    return f"{statistics.median(v):{fmt}} ({min(v):{fmt}} - {max(v):{fmt}})"


def interleave(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, Samples]:
    """Run every function once per round, `repeats` rounds, in turn; wall and process CPU time.

    Process CPU time counts every thread of this process (a background writer, BLAS threads).
    """
    out = {name: Samples() for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            out[name].wall.append(time.perf_counter() - t0)
            out[name].cpu.append(time.process_time() - c0)
    return out


def ratios(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """Per-round ratios a / b of two interleaved sample lists."""
    return [x / y for x, y in zip(a, b, strict=True)]


def _tree(pid: int) -> dict[int, tuple[int, float]]:
    """{pid: (resident bytes, CPU seconds so far)} of `pid` and all its descendants (Linux /proc)."""
    children: dict[int, list[int]] = {}
    stats: dict[int, tuple[int, float]] = {}
    page, tick = os.sysconf("SC_PAGE_SIZE"), os.sysconf("SC_CLK_TCK")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()
            children.setdefault(int(fields[1]), []).append(int(entry))
            stats[int(entry)] = (int(fields[21]) * page, (int(fields[11]) + int(fields[12])) / tick)
        except (OSError, ValueError, IndexError):
            continue
    out, todo = {}, [pid]
    while todo:
        p = todo.pop()
        if p in stats:
            out[p] = stats[p]
        todo.extend(children.get(p, []))
    return out


def peak_rss() -> str:
    """'peak RSS N MB (this process)' from getrusage (Linux: kB).

    Children are left out: a child's ru_maxrss keeps the RSS its forking parent had, across
    exec; `TreeSampler` / `run_tree` measure process trees.
    """
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return f"peak RSS {own:.0f} MB (this process)"


def footer() -> str:
    """The line every benchmark ends with: load at the end, CPU and wall time, peak RSS."""
    return f"{load()} at the end; this process {time.process_time():.1f} s CPU; {peak_rss()}"


class TreeSampler:
    """Samples a process tree every 20 ms from /proc: peak summed RSS and CPU seconds per process.

    Use as a context manager around work that starts processes (pool workers, DataLoader
    workers); `pid` defaults to this process, whose own figures are included. CPU time is the
    last value seen of each process, so a process's last < 20 ms of CPU may be missed; it counts
    from entry (`from_zero`: from each process's start, for a command started just before).
    """

    def __init__(self, pid: int | None = None, from_zero: bool = False) -> None:
        self.pid = os.getpid() if pid is None else pid
        self.from_zero = from_zero
        self.peak_rss_mb = 0.0
        self._cpu: dict[int, float] = {}
        self._start: dict[int, float] = {}
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._done.is_set():
            tree = _tree(self.pid)
            self.peak_rss_mb = max(self.peak_rss_mb, sum(rss for rss, _ in tree.values()) / 2**20)
            for p, (_, seconds) in tree.items():
                self._start.setdefault(p, 0.0 if self.from_zero else seconds)
                self._cpu[p] = max(self._cpu.get(p, 0.0), seconds)
            self._done.wait(0.02)

    @property
    def cpu_s(self) -> float:
        """CPU seconds the tree spent while sampled (each process from its first sample)."""
        return sum(self._cpu[p] - self._start[p] for p in self._cpu)

    def cpu_of(self, pid: int) -> float:
        """CPU seconds one process of the tree spent while sampled (0 if never seen)."""
        return self._cpu.get(pid, 0.0) - self._start.get(pid, 0.0)

    def __enter__(self) -> TreeSampler:
        if not self.from_zero:
            self._start = {p: cpu for p, (_, cpu) in _tree(self.pid).items()}
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()


@dataclass
class RunResult:
    wall_s: float
    cpu_s: float  # user + system of the whole process tree (sampled; see `run_tree`)
    peak_tree_rss_mb: float  # largest sum of RSS over the tree
    root_cpu_s: float = 0.0  # user + system of the command's own process (the tree's root)


def run_tree(cmd: Sequence[str], env: dict[str, str] | None = None) -> RunResult:
    """Run a command; wall time, CPU time and peak RSS of its whole process tree.

    The tree is sampled every 20 ms from /proc (`TreeSampler`): RSS summed over the live
    processes, CPU time as the last value seen of each process (pool workers of a forkserver are
    not waited for by the command, so getrusage would miss them).
    """
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    with TreeSampler(proc.pid, from_zero=True) as sampler:
        output, _ = proc.communicate()
        wall = time.perf_counter() - start
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{output.decode(errors='replace')}")
    return RunResult(wall, sampler.cpu_s, sampler.peak_rss_mb, sampler.cpu_of(proc.pid))
