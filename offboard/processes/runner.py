"""Map a picklable task over items: in this process, on local worker processes, or on a dask.distributed
cluster, with the results as they complete and a cancellation that leaves nothing running behind.

    with Runner(workers=2) as r:                    # or Runner(scheduler="tcp://HOST:8786"); workers=1: here
        for index, result in r.map(task, items, on_done=lambda done, total: ...):
            ...

`Runner.parallelism` (1, the local worker count, or the cluster's total threads) is known on entering, for
callers that split their work by it. Results come in completion order with the index of their item; a
caller that needs a fixed order sorts them (`offboard tune` by combination and run, `offboard montecarlo`
by controller and seed).

Cancellation (Ctrl-C in the caller, an exception out of a task, or leaving the loop early):
  local processes  queued items are dropped; each worker gets SIGTERM, which ends its running task the way
                   Ctrl-C ends it in the foreground (an asyncio task run through `run_async`, e.g. a
                   simulator flight: its SIGINT handler, so the flight stops and its simulator child is
                   stopped; other tasks: the TaskCancelled exception); after a grace period the workers
                   still alive and every process they started are killed (SIGKILL). Workers ignore SIGINT
                   (a terminal's Ctrl-C reaches the whole process group): the caller's cancellation decides.
  dask             the futures are cancelled; a running task sees its key cancelled on its worker within
                   0.2 s and is ended the same way (asyncio tasks run through `run_async`; plain
                   computations run to their end).
Tasks that start processes of their own should start them with offboard.processes.children.exit_with_parent, so that a
worker killed outright takes them with it.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from offboard.errors import ConfigError

CANCEL_GRACE_S = 15.0  # how long cancelled local workers get to end their task before SIGKILL


class TaskCancelled(BaseException):
    """Raised inside a worker's running task when the runner cancels it (not an Exception: a task's broad
    `except Exception` does not swallow it)."""


def cpu_count() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# --------------------------------------------------------------------------------------------- worker side
_in_worker = False  # set in local worker processes (the runner's initializer)
_cancel = threading.Event()  # local workers: the runner asked this process to stop
_running = False  # local workers: a task is running in the main thread
_loops_lock = threading.Lock()
_loops: dict = {}  # thread ident -> the _TaskLoop running there


class _TaskLoop(asyncio.SelectorEventLoop):
    """The event loop of `run_async`. In a worker (a local worker process, or a thread other than the main
    one, e.g. a dask worker's), a SIGINT handler the task installs is kept instead of installed: signals
    belong to the main thread, and a worker's SIGINT is the runner's cancellation. `interrupt()` calls the
    kept handlers (thread-safe)."""

    def __init__(self):
        super().__init__()
        self._kept: dict = {}

    def _keep(self) -> bool:
        return _in_worker or threading.current_thread() is not threading.main_thread()

    def add_signal_handler(self, sig, callback, *args):
        if sig == signal.SIGINT and self._keep():
            self._kept[sig] = (callback, args)
            if _cancel.is_set():
                self.call_soon(callback, *args)
            return None
        return super().add_signal_handler(sig, callback, *args)

    def remove_signal_handler(self, sig):
        if sig in self._kept:
            del self._kept[sig]
            return True
        return super().remove_signal_handler(sig)

    def interrupt(self) -> bool:
        """Call the kept SIGINT handlers in the loop's thread; False when there is none."""
        kept = list(self._kept.values())
        for cb, args in kept:
            try:
                self.call_soon_threadsafe(cb, *args)
            except RuntimeError:  # the loop is closed
                return False
        return bool(kept)


def run_async(coro):
    """asyncio.run(coro) for a task: in a worker, the runner's cancellation reaches the coroutine's SIGINT
    handler (see the module docstring); in the foreground, Ctrl-C does as usual."""
    with asyncio.Runner(loop_factory=_TaskLoop) as r:
        loop = r.get_loop()
        me = threading.get_ident()
        with _loops_lock:
            _loops[me] = loop
        try:
            return r.run(coro)
        finally:
            with _loops_lock:
                _loops.pop(me, None)


def cancel_requested() -> bool:
    """True in a local worker that the runner is cancelling (long tasks may check it between steps)."""
    return _cancel.is_set()


def _worker_init() -> None:
    global _in_worker
    _in_worker = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)


def _on_sigterm(signum, frame) -> None:
    _cancel.set()
    with _loops_lock:
        loops = list(_loops.values())
    if any(loop.interrupt() for loop in loops):
        return  # the task's own SIGINT handler ends it
    if _running:
        raise TaskCancelled("cancelled by the runner")


_CANCELLED = "offboard.processes.runner: cancelled"  # what a local worker returns for an item it was told to drop


def _pool_call(fn, item):
    global _running
    if _cancel.is_set():
        return _CANCELLED
    _running = True
    try:
        return fn(item)
    finally:
        _running = False


def _dask_call(fn, item):
    """A task on a dask worker: a watcher thread interrupts its run_async loop when its key is cancelled."""
    me = threading.get_ident()
    done = threading.Event()
    try:
        from distributed import get_worker
        from distributed.worker import thread_state

        worker, key = get_worker(), thread_state.key
    except (ImportError, ValueError, AttributeError):
        worker = key = None

    def watch():
        while not done.wait(0.2):
            try:
                ts = worker.state.tasks.get(key)
                gone = ts is None or ts.state in ("cancelled", "released", "forgotten")
            except Exception:  # noqa: BLE001 - the worker is shutting down
                gone = True
            if gone:
                with _loops_lock:
                    loop = _loops.get(me)
                if loop is not None and loop.interrupt():
                    return

    if worker is not None:
        threading.Thread(target=watch, daemon=True, name="runner-cancel-watch").start()
    try:
        return fn(item)
    finally:
        done.set()


# --------------------------------------------------------------------------------------------- processes
def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tasks:
        try:
            with open(f"/proc/{pid}/task/{t}/children") as f:
                out += [int(x) for x in f.read().split()]
        except OSError:
            continue
    return out


def _start_time(pid: int) -> str | None:
    """The process' start time (field 22 of /proc/PID/stat): tells a pid from a later reuse of it."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def descendants(pid: int) -> dict[int, str | None]:
    """Every process below pid (children, grandchildren, ...): pid -> start time (Linux /proc; else empty)."""
    found: dict = {}
    todo = [pid]
    while todo:
        for c in _children(todo.pop()):
            if c not in found:
                found[c] = _start_time(c)
                todo.append(c)
    return found


def _alive(pid: int, started: str | None) -> bool:
    st = _start_time(pid)
    if st is None or (started is not None and st != started):
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


# --------------------------------------------------------------------------------------------- the runner
class Runner:
    """Where tasks run: workers=1 (this process), workers=N (N local processes, None: all cores) or a dask
    scheduler address. A context manager (the dask client lives inside it); `map` is a generator."""

    def __init__(self, workers: int | None = 1, scheduler: str | None = None, connect_timeout_s: float = 10.0,
                 preload: Iterable[str] = ()):
        if scheduler is None:
            workers = cpu_count() if workers is None else workers
            if not isinstance(workers, int) or workers < 1:
                raise ConfigError(f"--workers: must be >= 1, got {workers}")
        elif "://" not in scheduler:
            raise ConfigError(f"--scheduler: {scheduler!r} is not a scheduler address; give e.g. tcp://HOST:8786")
        self.workers = workers
        self.scheduler = scheduler
        self.connect_timeout_s = connect_timeout_s
        self.preload = list(preload)
        self.client: Any = None  # a distributed.Client (optional dependency) with a scheduler

    def __enter__(self) -> Runner:
        if self.scheduler is not None:
            try:
                from distributed import Client
            except ImportError:
                raise ConfigError("--scheduler: dask.distributed is not installed; pip install "
                                  "'tubeflight[tune]'") from None
            try:
                self.client = Client(self.scheduler, timeout=f"{self.connect_timeout_s}s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--scheduler: cannot connect to {self.scheduler} ({exc}); start `dask "
                                  "scheduler` and workers there, or drop --scheduler for local processes") from None
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    @property
    def parallelism(self) -> int:
        """Tasks that run at once: 1, the local worker count, or the cluster's threads (at least 1)."""
        if self.client is not None:
            return sum(self.client.nthreads().values()) or 1
        return self.workers or 1

    @property
    def where(self) -> str:
        return f"dask scheduler {self.scheduler}" if self.scheduler else f"{self.workers} local worker(s)"

    def map(self, fn: Callable[[Any], Any], items: Iterable, on_done: Callable[[int, int], None] | None = None
            ) -> Iterator[tuple[int, Any]]:
        """(index, fn(item)) for every item, as they complete; on_done(done, total) after each. An exception
        of a task is raised here (the other tasks are cancelled)."""
        items = list(items)
        total = len(items)
        if self.scheduler is not None:
            if self.client is None:
                raise RuntimeError("Runner.map with a scheduler: use the Runner as a context manager")
            gen: Generator[tuple[int, Any], None, None] = self._map_dask(fn, items)
        else:
            workers = self.workers
            assert workers is not None  # __init__ resolves it when there is no scheduler
            if workers <= 1 or total <= 1:
                gen = ((i, fn(item)) for i, item in enumerate(items))
            else:
                gen = self._map_local(fn, items, min(workers, total))
        done = 0
        try:
            for i, r in gen:
                done += 1
                if on_done:
                    on_done(done, total)
                yield i, r
        finally:
            gen.close()

    def _map_local(self, fn, items, workers) -> Generator[tuple[int, Any], None, None]:
        import multiprocessing

        ctx = multiprocessing.get_context("forkserver")  # no fork of a threaded parent
        if self.preload:
            ctx.set_forkserver_preload(self.preload)
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
        index = {pool.submit(_pool_call, fn, item): i for i, item in enumerate(items)}
        pending = set(index)
        finished_ok = False
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    yield index[f], f.result()
            finished_ok = True
        finally:
            if finished_ok:
                pool.shutdown(wait=True)
            else:  # an error, Ctrl-C or an early exit: stop the workers and everything they started
                _cancel_pool(pool, list(index))

    def _map_dask(self, fn, items) -> Generator[tuple[int, Any], None, None]:
        from distributed import as_completed

        client = self.client
        futures = client.map(_dask_call, [fn] * len(items), items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures, loop=client.loop):
                yield index[fut.key], fut.result()
        except BaseException:
            client.cancel(futures)
            raise
        finally:
            client.cancel([f for f in futures if not f.done()])


def _cancel_pool(pool: ProcessPoolExecutor, futures: list) -> None:
    """Drop the queued items, SIGTERM the workers (their running task ends as under Ctrl-C), wait up to
    CANCEL_GRACE_S, then SIGKILL the workers left and every process the workers started."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for f in futures:
        f.cancel()
    pool.shutdown(wait=False, cancel_futures=True)
    tree: dict = {}
    for p in procs:
        tree.update(descendants(p.pid))
        _kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + CANCEL_GRACE_S
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            tree.update(descendants(p.pid))
            _kill(p.pid, signal.SIGKILL)
            p.join(5.0)
    # what the workers started and did not stop (e.g. a worker killed above: its children got SIGTERM from
    # exit_with_parent; a short wait for them, then SIGKILL)
    end = time.monotonic() + 5.0
    while any(_alive(pid, st) for pid, st in tree.items()) and time.monotonic() < end:
        time.sleep(0.05)
    for pid, st in tree.items():
        if _alive(pid, st):
            _kill(pid, signal.SIGKILL)
    try:
        pool.shutdown(wait=True)
    except Exception:  # noqa: BLE001 - a broken pool after the kills
        pass


def run_tasks(fn: Callable[[Any], Any], items: Iterable, *, workers: int | None = 1, scheduler: str | None = None,
              on_done: Callable[[int, int], None] | None = None, connect_timeout_s: float = 10.0,
              preload: Iterable[str] = ()) -> Iterator[tuple[int, Any]]:
    """Runner(workers, scheduler, ...).map(fn, items, on_done) in one call (see Runner)."""
    with Runner(workers, scheduler, connect_timeout_s, preload) as r:
        yield from r.map(fn, items, on_done)
