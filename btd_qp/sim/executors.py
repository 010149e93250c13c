"""Where Monte Carlo runs execute: serially, on a local process pool, or on a Dask cluster.

Every executor offers the same :meth:`Executor.map`: apply a picklable top-level function to
each item and return the results **in the order of the items**, whatever order they finish
in, calling an optional ``progress`` callback once per finished item. Runs are pure functions
of their item (the seed travels inside it), so the results do not depend on the executor.

``dask.distributed`` is imported only when a :class:`DaskExecutor` is built, so the rest of
the package works without it.
"""

from __future__ import annotations

import multiprocessing
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from types import TracebackType
from typing import Any, TypeVar

from ..exceptions import ConfigurationError

__all__ = [
    "EXECUTOR_KINDS",
    "DaskExecutor",
    "Executor",
    "ProcessExecutor",
    "SerialExecutor",
    "make_executor",
]

T = TypeVar("T")
R = TypeVar("R")

#: Names accepted by :func:`make_executor` and ``--executor``.
EXECUTOR_KINDS = ("process", "dask", "serial")


class Executor(ABC):
    """Runs a function over items and returns the results in item order.

    Use as a context manager (or call :meth:`close`) to release workers.
    """

    #: Short name (``"serial"``, ``"process"``, ``"dask"``).
    kind: str = ""

    @property
    @abstractmethod
    def workers(self) -> int:
        """Number of tasks that can run at once."""

    @abstractmethod
    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        progress: Callable[[], None] | None = None,
    ) -> list[R]:
        """Return ``[fn(item) for item in items]``, computed by this executor.

        Parameters
        ----------
        fn : callable
            A picklable (module-level) function of one argument.
        items : sequence
            Its arguments (picklable).
        progress : callable, optional
            Called with no argument each time one item finishes.
        """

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

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        progress: Callable[[], None] | None = None,
    ) -> list[R]:
        out: list[R] = []
        for item in items:
            out.append(fn(item))
            if progress is not None:
                progress()
        return out


def _collect(futures: Sequence[Future[Any]], progress: Callable[[], None] | None) -> list[Any]:
    for fut in as_completed(futures):
        fut.result()  # re-raise a worker's exception as soon as it is known
        if progress is not None:
            progress()
    return [f.result() for f in futures]


class ProcessExecutor(Executor):
    """A local pool of worker processes (:class:`concurrent.futures.ProcessPoolExecutor`).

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

    def __init__(self, workers: int | None = None, start_method: str = "spawn") -> None:
        n = (os.cpu_count() or 1) if workers is None else workers
        if not isinstance(n, int) or n < 1:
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

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        progress: Callable[[], None] | None = None,
    ) -> list[R]:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self._workers, mp_context=self._context)
        futures = [self._pool.submit(fn, item) for item in items]
        try:
            return _collect(futures, progress)
        except BaseException:
            for f in futures:
                f.cancel()
            raise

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
    so which worker runs it does not change its result.
    """

    kind = "dask"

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
            except (OSError, TimeoutError) as exc:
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

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        progress: Callable[[], None] | None = None,
    ) -> list[R]:
        from dask.distributed import as_completed as dask_as_completed

        futures = self._client.map(fn, list(items), pure=False)
        try:
            for fut in dask_as_completed(futures):
                if fut.status == "error":
                    fut.result()  # raises the task's exception
                if progress is not None:
                    progress()
            return list(self._client.gather(futures))
        finally:
            for f in futures:
                f.release()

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
