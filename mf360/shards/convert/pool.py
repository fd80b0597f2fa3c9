"""The worker pool of a conversion: tasks' results, a dead worker reported, a clean stop."""

from __future__ import annotations

import collections
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from mf360.datasets.base import FrameRef
from mf360.shards.convert.config import ConvertError
from mf360.shards.convert.frame import FrameConverter, _init_worker

Task = TypeVar("Task")


class WorkerDied(ConvertError):
    """A worker process ended abruptly (killed, e.g. by the out-of-memory killer, or crashed)."""


class WorkerPool:
    """`workers` processes, each holding the converter; use as a context manager (a clean stop).

    A worker that dies loses its task; `ProcessPoolExecutor` notices (unlike `multiprocessing.Pool`,
    which replaces the worker and waits for the lost result forever) and fails every pending future
    with BrokenProcessPool, which `result` turns into `WorkerDied` naming the frames.

    Workers get a stop event (`frame._work_shard` abandons its shard once it is set, which the
    stop does first) and a shared count of the frames their shard tasks finished (`frames_done`).
    """

    def __init__(self, workers: int, converter: FrameConverter) -> None:
        ctx = mp.get_context("spawn" if os.name == "nt" else "forkserver")
        self._stop, self._done = ctx.Event(), ctx.Value("q", 0)
        # The converter is built once in the parent and sent to the workers: its camera matcher
        # costs seconds.
        self.executor = ProcessPoolExecutor(
            workers,
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(converter, self._stop, self._done),
        )
        # The executor forgets its processes once broken; keep them to report how one ended.
        self._seen: dict[int, Any] = {}

    @property
    def frames_done(self) -> int:
        """Frames finished so far by the workers' shard tasks (converted or skipped)."""
        return int(self._done.value)

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        _stop_executor(self.executor, self._stop)

    def submit(self, work: Callable[[Task], Any], task: Task, ref: FrameRef | None) -> Future:
        """`work(task)` in a worker; `work` is a module-level function (pickled by reference).

        Raises:
            WorkerDied: the pool is broken (`ref`: a frame of the task, for the message).
        """
        try:
            future = self.executor.submit(work, task)
        except BrokenProcessPool:
            raise self._died(ref) from None
        self._seen.update(getattr(self.executor, "_processes", None) or {})
        return future

    def result(
        self, future: Future, ref: FrameRef | None, poll: Callable[[], None] | None = None
    ) -> Any:
        """`future.result()`, calling `poll` about every 0.2 s while waiting.

        Raises:
            WorkerDied: a worker died (`ref`: a frame of the task waited for, for the message).
        """
        try:
            return _result_or_death(future, self._seen, poll)
        except BrokenProcessPool:
            raise self._died(ref) from None

    def ordered(
        self,
        work: Callable[[Task], Any],
        tasks: list[Task],
        window: int,
        first_ref: Callable[[Task], FrameRef],
        poll: Callable[[], None] | None = None,
    ) -> Iterator[Any]:
        """`work(task)` for every task, in order, with at most `window` in flight (bounded memory).

        `first_ref`: a frame of a task, for the report of a dead worker; `poll` is also called
        after each result.
        """
        pending: collections.deque[tuple[FrameRef, Future]] = collections.deque()
        it = iter(tasks)
        for task in it:
            pending.append((first_ref(task), self.submit(work, task, first_ref(task))))
            if len(pending) >= window:
                break
        while pending:
            ref, future = pending.popleft()
            result = self.result(future, ref, poll)
            task = next(it, None)
            if task is not None:
                pending.append((first_ref(task), self.submit(work, task, first_ref(task))))
            if poll:
                poll()
            yield result

    def _died(self, ref: FrameRef | None) -> WorkerDied:
        # Forkserver workers report their exit status through the fork server: give it a few
        # seconds on a loaded machine (only on this failure path).
        deadline = time.monotonic() + 5.0
        for process in self._seen.values():
            process.join(timeout=max(0.1, deadline - time.monotonic()))
        # 255: the fork server could not tell the status (multiprocessing.popen_forkserver).
        codes = sorted({p.exitcode for p in self._seen.values()} - {None, 0, 255})
        # The executor SIGTERMs the surviving workers itself; report the one that died first.
        codes = [c for c in codes if c != -15] or codes
        how = ", ".join(f"killed by signal {-c}" if c < 0 else f"exit status {c}" for c in codes)
        where = f" while converting frames around {ref.scan_path}" if ref is not None else ""
        return WorkerDied(
            f"a worker process died{f' ({how})' if how else ''}{where}; out of memory? The finished "
            "shards are kept: run the same command again to resume (fewer --workers need less memory)"
        )


def _result_or_death(
    future: Future, processes: dict[int, Any], poll: Callable[[], None] | None = None
) -> Any:
    """`future.result()`, or BrokenProcessPool as soon as a worker is seen dead.

    The executor notices a dead worker by itself, except when the worker died halfway through
    sending a result: its reader thread then waits for the rest of the message forever.
    """
    while True:
        try:
            return future.result(timeout=0.2 if poll else 1.0)
        except TimeoutError:
            if poll:
                poll()
            if any(p.exitcode not in (None, 0) for p in processes.values()):
                raise BrokenProcessPool("a worker process died") from None


def _stop_executor(executor: ProcessPoolExecutor, stop: Any = None, grace_s: float = 10.0) -> None:
    """Stop the workers: frames not started are cancelled, the ones in hand finish (a second or so).

    `stop` (a `multiprocessing.Event` the workers were given) is set first, so that a worker
    converting a whole shard abandons it after its current frame.

    Terminating a worker at once could kill it halfway through sending a result; the executor's
    reader thread would then wait for the rest of that message forever (the parent holds the
    pipe's write end too) and hang the interpreter's exit. So workers get `grace_s` to finish
    their frame and exit; only one that does not is terminated, and the pipe's write end in this
    process is closed so that the reader thread sees end-of-file.
    """
    if stop is not None:
        stop.set()
    processes = list((getattr(executor, "_processes", None) or {}).values())
    result_queue = getattr(executor, "_result_queue", None)
    executor.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(timeout=max(0.0, deadline - time.monotonic()))
    stuck = [p for p in processes if p.is_alive()]
    for process in stuck:
        process.terminate()
    for process in stuck:
        process.join(timeout=5)
    if stuck and result_queue is not None:
        result_queue._writer.close()
