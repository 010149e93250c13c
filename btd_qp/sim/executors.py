"""Where Monte Carlo runs execute: serially, on a local process pool, or on a Dask cluster.

Every executor offers the same :meth:`Executor.map`: apply a picklable top-level function to
each item and return the results **in the order of the items**, whatever order they finish
in, calling an optional ``progress`` callback once per finished item. Runs are pure functions
of their item (the seed travels inside it), so the results do not depend on the executor.

``dask.distributed`` is imported only when a :class:`DaskExecutor` is built, so the rest of
the package works without it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

from ..exceptions import BTDError, ConfigurationError

__all__ = [
    "EXECUTOR_KINDS",
    "DaskExecutor",
    "Executor",
    "ProcessExecutor",
    "SerialExecutor",
    "TaskFailure",
    "WorkerLostError",
    "die_with_parent",
    "make_executor",
]

T = TypeVar("T")
R = TypeVar("R")

#: Names accepted by :func:`make_executor` and ``--executor``.
EXECUTOR_KINDS = ("process", "dask", "serial")


class WorkerLostError(BTDError, RuntimeError):
    """The process running a task died (killed, out of memory, a crash in C code)."""


@dataclass(frozen=True)
class TaskFailure:
    """A task that gave no result, as yielded by :meth:`Executor.imap_unordered`.

    Attributes
    ----------
    reason : str
        One line: the exception (``"ValueError: ..."``) or how the worker died.
    lost_worker : bool
        The worker process died (on the retry too, when there was one).
    error : BaseException or None
        The task's own exception, when it raised one.
    """

    reason: str
    lost_worker: bool = False
    error: BaseException | None = None

    def exception(self) -> BaseException:
        """The exception :meth:`Executor.map` raises for this failure."""
        return self.error if self.error is not None else WorkerLostError(self.reason)


def _failure(exc: BaseException) -> TaskFailure:
    return TaskFailure(f"{type(exc).__name__}: {exc}", False, exc)


class Executor(ABC):
    """Runs a function over items and returns the results in item order.

    Use as a context manager (or call :meth:`close`) to release workers.
    """

    #: Short name (``"serial"``, ``"process"``, ``"dask"``).
    kind: str = ""
    #: Tasks run a second time because their worker process died (so far).
    retried: int = 0

    @property
    @abstractmethod
    def workers(self) -> int:
        """Number of tasks that can run at once."""

    @abstractmethod
    def imap_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[int, R | TaskFailure]]:
        """Yield ``(position, fn(item))`` as tasks finish (completion order).

        ``items`` is consumed lazily: only a few tasks per worker are submitted ahead, so
        a huge (or endless) iterable costs no memory before it runs. A task that raises
        yields a :class:`TaskFailure` instead of its result, and the others go on. A task
        whose worker process died is run once more on a fresh worker; if that dies too it
        yields a :class:`TaskFailure` with ``lost_worker=True``.

        On ``KeyboardInterrupt`` (or when the caller closes the generator) the tasks not
        yet finished are cancelled and the workers running them are stopped before the
        exception propagates.

        Parameters
        ----------
        fn : callable
            A picklable (module-level) function of one argument.
        items : iterable
            Its arguments (picklable).
        """

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        progress: Callable[[], None] | None = None,
    ) -> list[R]:
        """Return ``[fn(item) for item in items]``, computed by this executor.

        Parameters
        ----------
        fn, items
            As in :meth:`imap_unordered` (``items`` a sequence).
        progress : callable, optional
            Called with no argument each time one item finishes.

        Raises
        ------
        Exception
            The first exception a task raised (the other tasks are cancelled).
        WorkerLostError
            A task's worker process died twice.
        """
        items = list(items)
        out: list[Any] = [None] * len(items)
        with contextlib.closing(self.imap_unordered(fn, items)) as results:
            for i, value in results:
                if isinstance(value, TaskFailure):
                    raise value.exception()
                out[i] = value
                if progress is not None:
                    progress()
        return out

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op unless overridden
        """Release the executor's resources (idempotent)."""

    def describe(self) -> str:
        """Human-readable description, e.g. ``"process pool (2 workers)"``."""
        return f"{self.kind} ({self.workers} worker{'s' if self.workers != 1 else ''})"

    def __enter__(self) -> Executor:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class SerialExecutor(Executor):
    """Runs everything in the calling process, one item after another."""

    kind = "serial"

    @property
    def workers(self) -> int:
        return 1

    def imap_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[int, R | TaskFailure]]:
        for i, item in enumerate(items):
            try:
                value: R | TaskFailure = fn(item)
            except Exception as exc:
                value = _failure(exc)
            yield i, value


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask the kernel to kill this process when its parent dies (Linux; elsewhere a no-op).

    ``parent_pid``: the parent's pid, known before the child started; if the parent is
    already gone when the request takes effect, this process exits at once.

    Called first thing in worker processes and in the forked children of
    :func:`btd_qp.compare.sweep.run_isolated`, so that nothing outlives a killed or
    crashed parent.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - exotic libc
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)  # the parent died before the request took effect


def _ignore_sigint(parent_pid: int | None = None) -> None:
    """Pool worker initialiser: Ctrl-C reaches the whole process group; only the parent
    handles it (and stops the workers), so no worker prints a traceback. The worker also
    dies with the parent (:func:`die_with_parent`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid)


def _processes(pool: ProcessPoolExecutor) -> dict[int, Any]:
    """The pool's worker processes (a private attribute; empty if it ever goes away)."""
    return dict(getattr(pool, "_processes", None) or {})


def _describe_death(procs: dict[int, Any]) -> str:
    """How the workers of a broken pool ended (the one that died, not the ones the pool
    terminated afterwards, when that can be told)."""
    codes = []
    for proc in procs.values():
        with contextlib.suppress(Exception):
            proc.join(timeout=1.0)
        code = proc.exitcode
        if code is not None and code != 0:
            codes.append(code)
    killed = [c for c in codes if c != -signal.SIGTERM] or codes
    how = ", ".join(sorted({f"signal {-c}" if c < 0 else f"exit code {c}" for c in killed}))
    return f"the worker process died ({how})" if how else "the worker process died"


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what is queued, kill the worker processes and reap them (no orphans)."""
    procs = list(_processes(pool).values())
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.kill()
    with contextlib.suppress(Exception):
        pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.join(timeout=5.0)


class ProcessExecutor(Executor):
    """A local pool of worker processes (:class:`concurrent.futures.ProcessPoolExecutor`).

    Workers ignore Ctrl-C (SIGINT): the calling process handles it and stops them. A pool
    whose worker died is replaced by a fresh one; the tasks it lost are run again, one at a
    time, on a separate one-worker pool, so a task that kills its worker fails alone.

    Parameters
    ----------
    workers : int, optional
        Number of processes; default ``os.cpu_count()``.
    start_method : str
        ``multiprocessing`` start method. ``"spawn"`` (default) is safe everywhere, including
        from programs that run threads (a Dask client, a GUI); ``"fork"`` starts faster on
        Linux.
    """

    kind = "process"
    #: Tasks submitted ahead per worker (bounds memory for huge batches).
    AHEAD = 2

    def __init__(self, workers: int | None = None, start_method: str = "spawn") -> None:
        n = (os.cpu_count() or 1) if workers is None else workers
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigurationError(f"workers must be a positive integer, got {workers!r}")
        if start_method not in multiprocessing.get_all_start_methods():
            raise ConfigurationError(
                f"start method {start_method!r} is not available here; choose one of "
                f"{multiprocessing.get_all_start_methods()}"
            )
        self._workers = n
        self._context = multiprocessing.get_context(start_method)
        self._pool: ProcessPoolExecutor | None = None

    @property
    def workers(self) -> int:
        return self._workers

    def describe(self) -> str:
        return f"local process pool ({self._workers} worker{'s' if self._workers != 1 else ''})"

    def _new_pool(self, workers: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=workers,
            mp_context=self._context,
            initializer=_ignore_sigint,
            initargs=(os.getpid(),),
        )

    def _retry(
        self, fn: Callable[[T], R], item: T, first: str, retry_pool: list[ProcessPoolExecutor]
    ) -> R | TaskFailure:
        """Run a task whose worker died once more, alone on a one-worker pool."""
        self.retried += 1
        if not retry_pool:
            retry_pool.append(self._new_pool(1))
        pool = retry_pool[0]
        fut = pool.submit(fn, item)
        procs = _processes(pool)
        try:
            return fut.result()
        except BrokenProcessPool:
            why = _describe_death(procs)
            _stop_pool(pool)
            retry_pool.clear()
            return TaskFailure(f"{first}; on the retry, {why}", lost_worker=True)
        except Exception as exc:
            return _failure(exc)

    def imap_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[int, R | TaskFailure]]:
        source = enumerate(items)
        pending: dict[Future[Any], tuple[int, T]] = {}
        lost: list[tuple[int, T, str]] = []
        retry_pool: list[ProcessPoolExecutor] = []
        exhausted = False
        procs: dict[int, Any] = {}
        try:
            if self._pool is None:
                self._pool = self._new_pool(self._workers)
            while True:
                while not exhausted and len(pending) < self.AHEAD * self._workers:
                    try:
                        i, item = next(source)
                    except StopIteration:
                        exhausted = True
                        break
                    pending[self._pool.submit(fn, item)] = (i, item)
                procs.update(_processes(self._pool))
                if not pending:
                    break
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for fut in done:
                    i, item = pending.pop(fut)
                    exc = fut.exception()
                    if isinstance(exc, BrokenProcessPool):
                        broken = True
                        lost.append((i, item, ""))
                    elif exc is not None:
                        yield i, _failure(exc)
                    else:
                        yield i, fut.result()
                if broken:
                    # every task of a broken pool ends: keep the results it delivered
                    why = _describe_death(procs)
                    wait(pending)
                    for fut, (i, item) in pending.items():
                        exc = fut.exception()
                        if isinstance(exc, BrokenProcessPool):
                            lost.append((i, item, ""))
                        elif exc is not None:
                            yield i, _failure(exc)
                        else:
                            yield i, fut.result()
                    pending.clear()
                    lost = [(i, item, w or why) for i, item, w in lost]
                    _stop_pool(self._pool)
                    self._pool = self._new_pool(self._workers)
                    procs = {}
            for i, item, why in lost:
                yield i, self._retry(fn, item, why, retry_pool)
        except BaseException:
            for fut in pending:
                fut.cancel()
            if self._pool is not None:
                _stop_pool(self._pool)
                self._pool = None
            raise
        finally:
            for pool in retry_pool:
                _stop_pool(pool)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """Runs items as tasks on a Dask distributed cluster.

    Parameters
    ----------
    address : str or dask.distributed.Client
        Scheduler address (e.g. ``"tcp://10.0.0.5:8786"``), or an existing client (which is
        then left open by :meth:`close`).
    timeout : float
        Seconds to wait for the scheduler.

    Raises
    ------
    ConfigurationError
        If ``dask.distributed`` is not installed or the scheduler cannot be reached.

    Notes
    -----
    Workers must have btd-qp importable (the same version); every item carries its own seed,
    so which worker runs it does not change its result. Dask itself re-runs the tasks of a
    worker that dies (up to its ``allowed-failures``); a task that keeps killing workers
    yields a :class:`TaskFailure` with ``lost_worker=True``. On Ctrl-C the unfinished tasks
    are cancelled on the cluster.
    """

    kind = "dask"
    #: Tasks submitted ahead per worker thread (bounds memory for huge batches).
    AHEAD = 4

    def __init__(self, address: Any, timeout: float = 30.0) -> None:
        try:
            from dask.distributed import Client
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ConfigurationError(
                "the dask executor needs dask.distributed: pip install 'btd-qp[distributed]'"
            ) from exc
        if isinstance(address, Client):
            self._client = address
            self._owns = False
        else:
            if not isinstance(address, str) or not address:
                raise ConfigurationError(
                    "a Dask scheduler address such as 'tcp://host:8786' is required, "
                    f"got {address!r}"
                )
            try:
                self._client = Client(address, timeout=timeout)
            except Exception as exc:  # OSError, TimeoutError, ValueError of a bad address
                raise ConfigurationError(
                    f"cannot reach the Dask scheduler at {address!r}: {exc}"
                ) from exc
            self._owns = True

    @property
    def client(self) -> Any:
        """The underlying ``dask.distributed.Client``."""
        return self._client

    @property
    def workers(self) -> int:
        info = self._client.scheduler_info()
        return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))

    def describe(self) -> str:
        return f"Dask cluster at {self._client.scheduler.address} ({self.workers} threads)"

    def imap_unordered(
        self, fn: Callable[[T], R], items: Iterable[T]
    ) -> Iterator[tuple[int, R | TaskFailure]]:
        from dask.distributed import KilledWorker
        from dask.distributed import as_completed as dask_as_completed

        source = enumerate(items)
        ahead = self.AHEAD * self.workers
        position: dict[str, int] = {}
        running = dask_as_completed()
        try:
            for i, item in source:
                fut = self._client.submit(fn, item, pure=False)
                position[fut.key] = i
                running.add(fut)
                if len(position) >= ahead:
                    break
            for fut in running:
                i = position.pop(fut.key)
                if fut.status == "error":
                    exc = fut.exception()
                    lost = isinstance(exc, KilledWorker)
                    yield (
                        i,
                        TaskFailure(f"{type(exc).__name__}: {exc}", lost, None if lost else exc),
                    )
                else:
                    yield i, fut.result()
                fut.release()
                for j, item in source:  # top up by one
                    nxt = self._client.submit(fn, item, pure=False)
                    position[nxt.key] = j
                    running.add(nxt)
                    break
        finally:
            left = list(running.futures) if hasattr(running, "futures") else []
            if left:
                with contextlib.suppress(Exception):
                    self._client.cancel(left)
            running.clear()

    def close(self) -> None:
        if self._owns and self._client is not None:
            self._client.close()
            self._owns = False


def make_executor(
    kind: str | None = None,
    workers: int | None = None,
    scheduler: Any = None,
) -> Executor:
    """Build an executor from command-line style options.

    Parameters
    ----------
    kind : {"process", "dask", "serial"}, optional
        Default: ``"dask"`` when ``scheduler`` is given, else ``"process"``.
    workers : int, optional
        Processes of the local pool (ignored by the others).
    scheduler : str or dask.distributed.Client, optional
        Dask scheduler address; required for ``"dask"``.

    Raises
    ------
    ConfigurationError
        Unknown kind, ``"dask"`` without a scheduler, a scheduler with another kind, or bad
        ``workers``.
    """
    if kind is None:
        kind = "dask" if scheduler is not None else "process"
    if kind not in EXECUTOR_KINDS:
        raise ConfigurationError(f"unknown executor {kind!r}; choose one of {EXECUTOR_KINDS}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigurationError(f"workers must be a positive integer, got {workers!r}")
    if kind == "dask":
        if scheduler is None:
            raise ConfigurationError("the dask executor needs a scheduler address (--scheduler)")
        return DaskExecutor(scheduler)
    if scheduler is not None:
        raise ConfigurationError(
            f"a scheduler address was given but the executor is {kind!r}; use --executor dask"
        )
    if kind == "serial":
        return SerialExecutor()
    return ProcessExecutor(workers)
