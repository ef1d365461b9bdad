"""Where batch tasks run: in this process, on a local pool of spawned processes, or on a Dask cluster; and the
thread limits that keep the workers from oversubscribing the machine.

Each runner yields ``(task, rows)`` as tasks finish; a worker that dies becomes error rows for its task, never
a stopped batch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError, QuadflowError

if TYPE_CHECKING:  # pragma: no cover
    from .task import LogTask

__all__ = ["THREAD_ENV_VARS", "dask_client", "limit_threads", "run_dask", "run_pool", "run_serial", "thread_env"]

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
"""Environment variables that set the thread count of the numerical libraries in a worker."""


@contextlib.contextmanager
def thread_env(threads: int) -> Iterator[None]:
    """Set :data:`THREAD_ENV_VARS` for the processes started inside the block (restored afterwards)."""
    old = {k: os.environ.get(k) for k in THREAD_ENV_VARS}
    os.environ.update({k: str(threads) for k in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def limit_threads(threads: int, *, torch_too: bool = False) -> dict[str, int]:
    """Limit this process's numerical threads: the environment (libraries loaded later), numba and torch (when
    loaded, or when ``torch_too``). Called by the pool's worker initializer and by each task sent to Dask. Returns
    what was set."""
    threads = max(1, int(threads))
    for k in THREAD_ENV_VARS:
        os.environ[k] = str(threads)
    done = {"env": threads}
    if "numba" in sys.modules:
        try:
            import numba

            # numba.config sets its attributes at import time (from the environment): invisible to a type checker
            numba.set_num_threads(min(threads, int(numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
            done["numba"] = int(numba.get_num_threads())
        except Exception:  # noqa: BLE001 - a numba without a threading layer: nothing to limit
            pass
    if torch_too or "torch" in sys.modules:
        import torch

        torch.set_num_threads(threads)
        with contextlib.suppress(RuntimeError):  # only possible before any parallel work has run
            torch.set_num_interop_threads(threads)
        done["torch"] = int(torch.get_num_threads())
    return done


def _error_rows(task: LogTask, reason: str) -> list[dict[str, Any]]:
    from .task import _base_row

    return [{**_base_row(task), "reason": reason}]


def run_serial(tasks: Iterable[LogTask]) -> Iterator[tuple[LogTask, list[dict[str, Any]]]]:
    """Tasks one after the other in this process."""
    from .task import process_log

    for t in tasks:
        yield t, process_log(t)


def _init_worker(threads: int, torch_too: bool) -> None:
    """Initializer of a pool worker: thread limits (:func:`limit_threads`); Ctrl-C is left to the parent, which
    stops the workers itself (no traceback from every worker)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads(threads, torch_too=torch_too)


def _stop_pool(pool: Any, *, wait: bool) -> None:
    """Shut ``pool`` down; without ``wait`` (an interrupt, an error) its worker processes are terminated."""
    if wait:
        pool.shutdown(wait=True, cancel_futures=True)
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())  # no public way to stop running workers
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)


def run_pool(tasks: Sequence[LogTask], workers: int, threads: int, torch_too: bool
              ) -> Iterator[tuple[LogTask, list[dict[str, Any]]]]:
    """Tasks on a pool of ``workers`` spawned processes, at most 2 per worker in flight. When a worker process
    dies (killed, out of memory, a crash in a native library) the pool is replaced; the tasks that were running
    are run again at the end, one at a time, and one that kills its worker again becomes an error row."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    from .task import process_log

    ctx = mp.get_context("spawn")  # no fork of a parent that may hold threads (torch, BLAS)
    suspects: list[LogTask] = []
    died = ("the worker process died while processing this log (killed, out of memory or a crash in a native "
            "library)")

    def run(queue: list[LogTask], n: int, win: int, alone: bool) -> Iterator[tuple[LogTask, list[dict]]]:
        while queue:
            pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker,
                                       initargs=(threads, torch_too))
            inflight: dict[Future, LogTask] = {}
            clean = False
            try:
                broken = False
                while (queue and not broken) or inflight:
                    while queue and len(inflight) < win and not broken:
                        t = queue.pop(0)
                        try:
                            inflight[pool.submit(process_log, t)] = t
                        except BrokenProcessPool:
                            queue.insert(0, t)
                            broken = True
                    if not inflight:
                        break
                    done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                    for fut in done:
                        t = inflight.pop(fut)
                        try:
                            rows = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            if alone:
                                yield t, _error_rows(t, died)
                            else:
                                suspects.append(t)
                            continue
                        except Exception as e:  # noqa: BLE001 - e.g. a result that cannot be unpickled
                            rows = _error_rows(t, f"the worker failed: {type(e).__name__}: {e}")
                        yield t, rows
                    if broken and not alone:  # the tasks running beside the one that died: retry alone later
                        suspects.extend(inflight.values())
                        inflight.clear()
                clean = True
            finally:
                _stop_pool(pool, wait=clean)

    with thread_env(threads):
        yield from run(list(tasks), workers, 2 * workers, alone=False)
        yield from run(suspects, 1, 1, alone=True)


def dask_client(address: str, connect_timeout: float) -> Any:
    """A ``dask.distributed`` client of the cluster at ``address`` that has at least one worker."""
    try:
        from distributed import Client
    except ImportError as e:  # pragma: no cover - dask[distributed] is a dependency
        raise ConfigError(f"--scheduler needs dask.distributed ({e}); pip install 'dask[distributed]'") from None
    try:
        client = Client(address, timeout=connect_timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise QuadflowError(f"cannot connect to the Dask scheduler at {address} ({type(e).__name__}: {e}); "
                            "start one with `dask scheduler` and workers with `dask worker ADDRESS`") from None
    try:
        client.wait_for_workers(1, timeout=connect_timeout)
    except (TimeoutError, OSError):
        client.close()
        raise QuadflowError(f"the Dask cluster at {address} has no workers (waited {connect_timeout:g} s); "
                            "start some with `dask worker ADDRESS`") from None
    except BaseException:
        client.close()
        raise
    return client


def run_dask(tasks: Sequence[LogTask], client: Any) -> Iterator[tuple[LogTask, list[dict[str, Any]]]]:
    """Tasks on a Dask distributed cluster (``client``, closed at the end), at most 2 per worker thread in
    flight."""
    from distributed import as_completed

    from .task import process_log

    try:
        window = 2 * max(1, sum(client.nthreads().values()))
        queue = list(tasks)
        owner: dict[str, LogTask] = {}

        def submit_one() -> Any:
            t = queue.pop(0)
            # one numerical thread per task: a Dask worker runs --nthreads tasks at once
            fut = client.submit(process_log, dataclasses.replace(t, threads=1), pure=False,
                                key=f"quadflow-batch-{t.log_id}-{os.urandom(4).hex()}")
            owner[fut.key] = t
            return fut

        first = [submit_one() for _ in range(min(window, len(queue)))]
        if not first:
            return
        ac = as_completed(first, loop=client.loop)
        for fut in ac:
            t = owner.pop(fut.key)
            try:
                rows = fut.result()
            except Exception as e:  # noqa: BLE001 - e.g. KilledWorker: the worker died on this log
                rows = _error_rows(t, f"the Dask task failed: {type(e).__name__}: {e}")
            fut.release()
            yield t, rows
            if queue:
                ac.add(submit_one())
    finally:
        client.close()
