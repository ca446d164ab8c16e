"""Independent tasks on a local process pool or a Ray cluster, behind one small API.

    from handplan.executor import get_executor
    with get_executor("local", workers=2) as ex:     # or "ray", "ray=auto", "ray=10.0.0.5:6379"
        for result in ex.map(run_trial, trials):      # results in task order
            ...

`Executor.map(fn, tasks, shared=None)`:

- `fn` is a module-level function (workers import it by name) called as
  `fn(task)`, or `fn(shared, task)` when `shared` is given. `shared` is sent
  once per map on Ray (the object store) and with every task on the local
  pool: put big read-only inputs (a model, validation paths) there.
- `tasks` is any iterable, even an endless one. It is pulled lazily, at most
  `window` tasks ahead of the consumer, so a generator can look at the
  results consumed so far to decide what to hand out next.
- Results come back in task order, whichever worker finished first.
- A task whose worker died (process killed, node lost) runs again, up to
  `retries` times, then the map fails. A task that carries its own seed
  gives the same result when rerun, so a retry neither loses nor duplicates
  anything.
- An exception raised by `fn` is raised in the caller with its type and
  message (the worker's traceback chained as its cause); the tasks still in
  flight are cancelled. Closing the generator (leaving the loop) cancels
  them too.
- Stopping (`handplan.stopping`): workers ignore Ctrl-C and SIGHUP (the
  parent decides); the wait for a result gives way to a second signal;
  `close()` after a stop ends the workers instead of waiting for tasks whose
  results nobody will read, and a signal during `close()` never breaks it.

Executors:

- `local` (default): `workers` spawned processes (fresh interpreters, one
  BLAS thread each); `workers=1` runs the tasks in this process, one at a
  time, with nothing sent anywhere.
- `ray`: a new Ray instance on this machine with `workers` CPUs (or the
  cluster named by `$RAY_ADDRESS` when it is set); `ray=auto` the cluster
  this machine has joined (`ray start`); `ray=HOST:PORT` or
  `ray=ray://HOST:10001` a remote cluster, whose nodes need the same
  handplan installed. There `workers` is the number of tasks kept running at
  once (default: the cluster's CPUs). Ray is the `ray` extra: without it,
  the error names the install command.

Task rules that keep results identical whichever executor ran them: the task
carries everything that varies (indices, seeds, file paths), `fn` reads no
global state the parent changed at run time, and results are plain data
(numpy arrays, dataclasses of them), as small as the caller needs.

Wiring a command (`collect` does it this way):

    from handplan.commands._flags import add_executor_arguments, executor_from_args

    def add_arguments(p):
        ...
        add_executor_arguments(p)          # --executor local|ray[=ADDRESS] and --workers K

    def run(args):
        with executor_from_args(args) as ex:
            for fig in ex.map(_one_trial, trials, shared=plans):
                ...

For `compare`, a task is (scenario file, controller, plan index, trial
index) with the plans as `shared`; for `evaluate --cv`, the held-out path
index with the validation paths as `shared`; for `plan --benchmark`,
(scenario, planner, seed); for `calibrate`, one candidate parameter set's
rollouts. Progress is the caller's: count the results as they come.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import signal
import socket
import sys
import threading
import traceback
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_for
from typing import Any, Callable, Iterable, Iterator

from handplan import stopping
from handplan.errors import DependencyNotInstalled, HandplanError, InputError

__all__ = ["Executor", "ExecutorSpec", "TaskError", "WorkerLost", "get_executor",
           "EXECUTOR_KINDS", "DEFAULT_RETRIES", "RAY_INSTALL"]

EXECUTOR_KINDS = ("local", "ray")
DEFAULT_RETRIES = 3
RAY_INSTALL = 'pip install "handplan[ray]"  (or: pip install "ray>=2.9")'
RAY_DEFAULT_PORT = 6379
#: seconds to wait for a Ray cluster to answer (HANDPLAN_RAY_CONNECT_TIMEOUT overrides)
RAY_CONNECT_TIMEOUT_S = 30.0
#: seconds between looks at a stop request while a worker's result is awaited
STOP_POLL_S = 0.2
#: seconds a terminated worker gets to end before it is killed
WORKER_END_S = 5.0
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class TaskError(RuntimeError):
    """A task failed in a worker with an exception that could not be sent back as itself."""


class WorkerLost(HandplanError):
    """A task's worker died more often than the retries allow."""


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker (chained as the cause of the one re-raised)."""

    def __init__(self, text: str):
        super().__init__(text)
        self.text = text

    def __str__(self) -> str:
        return self.text


# ---------------------------------------------------------------------------- the spec

@dataclass(frozen=True)
class ExecutorSpec:
    """`local`, `ray` or `ray=ADDRESS`, parsed."""

    kind: str = "local"
    address: str | None = None

    @classmethod
    def parse(cls, text: str, source: str = "executor") -> "ExecutorSpec":
        raw = str(text).strip()
        kind, sep, address = raw.partition("=")
        kind, address = kind.strip().lower(), address.strip()
        if kind not in EXECUTOR_KINDS:
            raise InputError(source, None, f"expected local, ray or ray=ADDRESS, got {raw!r}")
        if kind == "local" and sep:
            raise InputError(source, None, f"the local executor takes no address, got {raw!r}")
        if sep and not address:
            raise InputError(source, None, "expected ray=ADDRESS (HOST:PORT, ray://HOST:PORT or auto), got 'ray='")
        return cls(kind, address or None)

    def __str__(self) -> str:
        return self.kind if self.address is None else f"{self.kind}={self.address}"


# ---------------------------------------------------------------------------- what runs in a worker

@dataclass
class _Outcome:
    value: Any = None
    error: tuple | None = None  # (exception class or None, args, attributes, traceback text)


def call_captured(fn: Callable, shared: Any, task: Any, has_shared: bool) -> _Outcome:
    """Run one task in a worker; an exception comes back as data (every executor alike)."""
    try:
        return _Outcome(value=fn(shared, task) if has_shared else fn(task))
    except Exception as exc:  # noqa: BLE001 - sent back and re-raised in the caller
        text = traceback.format_exc()
        packed = (type(exc), exc.args, dict(getattr(exc, "__dict__", {})), text)
        try:
            pickle.dumps(packed)
        except Exception:  # noqa: BLE001 - an exception that cannot travel is sent as text
            packed = (None, (f"{type(exc).__name__}: {exc}",), {}, text)
        return _Outcome(error=packed)


def reraise_captured(error: tuple, index: int):
    """Raise in the caller the exception `call_captured` sent back from task `index`."""
    cls, args, attributes, text = error
    exc = None
    if cls is not None:
        try:
            # rebuilt without calling __init__: project errors take other arguments than their args
            exc = cls.__new__(cls)
            BaseException.__init__(exc, *args)
            exc.__dict__.update(attributes)
        except Exception:  # noqa: BLE001
            exc = None
    if exc is None:
        exc = TaskError(f"task {index} failed in a worker: {args[0] if args else '?'}")
    raise exc from _RemoteTraceback(text)


def _init_worker() -> None:
    # one BLAS thread per worker process: the pool is the parallelism
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    # Ctrl-C and a hang-up reach the terminal's whole process group: stopping is the parent's
    # decision (handplan.stopping), which ends its workers itself
    for sig in (signal.SIGINT, getattr(signal, "SIGHUP", None)):
        if sig is not None:
            signal.signal(sig, signal.SIG_IGN)
    _exit_with_parent()


def _exit_with_parent() -> None:
    """End this worker when the process that started it ends, however it ended (SIGTERM, SIGKILL,
    a crash): a pool worker waits on its task queue forever, which the parent's death never closes."""
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:
        return

    def watch():
        wait_for([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


# ---------------------------------------------------------------------------- backends

class _InlineBackend:
    """Tasks run in this process when the consumer asks for them."""

    kind = "local"
    window = 1

    def __init__(self):
        self.workers = 1

    def share(self, obj):
        return obj

    def submit(self, fn, shared, task, has_shared):
        return fn, shared, task, has_shared

    def ready(self, handle, timeout: float) -> bool:
        return True

    def wait(self, handle) -> _Outcome:
        fn, shared, task, has_shared = handle
        # run here, exceptions keep their own traceback
        return _Outcome(value=fn(shared, task) if has_shared else fn(task))

    def is_lost(self, handle) -> bool:
        return False

    def cancel(self, handles) -> None:
        pass

    def close(self) -> None:
        pass


class _LostTask(Exception):
    """Internal: the worker running a task died."""


@dataclass
class _PoolHandle:
    future: Any
    pool: Any


class _PoolBackend:
    """A spawned process pool, rebuilt when a worker dies (the pool breaks as a whole)."""

    kind = "local"

    def __init__(self, workers: int):
        self.workers = workers
        self.window = 2 * workers
        self._pool = None

    def _current(self):
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # spawn: no state inherited from the parent, so the same results as in one process
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=_init_worker)
        return self._pool

    def _drop(self, pool) -> None:
        if pool is self._pool:
            self._pool = None
            pool.shutdown(wait=False, cancel_futures=True)

    def share(self, obj):
        return obj

    def submit(self, fn, shared, task, has_shared) -> _PoolHandle:
        from concurrent.futures.process import BrokenProcessPool

        for _ in range(2):
            pool = self._current()
            try:
                return _PoolHandle(pool.submit(call_captured, fn, shared, task, has_shared), pool)
            except BrokenProcessPool:
                self._drop(pool)
        raise WorkerLost("the local process pool keeps breaking: its workers die as they start")

    def ready(self, handle: _PoolHandle, timeout: float) -> bool:
        from concurrent.futures import wait

        return bool(wait([handle.future], timeout=timeout).done)

    def wait(self, handle: _PoolHandle) -> _Outcome:
        from concurrent.futures.process import BrokenProcessPool

        try:
            return handle.future.result()
        except BrokenProcessPool:
            self._drop(handle.pool)
            raise _LostTask from None

    def is_lost(self, handle: _PoolHandle) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        f = handle.future
        return f.done() and not f.cancelled() and isinstance(f.exception(), BrokenProcessPool)

    def cancel(self, handles) -> None:
        for h in handles:
            h.future.cancel()

    def close(self) -> None:
        if self._pool is not None:
            if stopping.stop_requested():
                _end_workers(self._pool)
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _end_workers(pool) -> None:
    """End a pool's workers at once: the tasks still running are dropped, not waited for."""
    processes = list(getattr(pool, "_processes", {}).values())
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(WORKER_END_S)
        if process.is_alive():
            process.kill()
            process.join()
    # a worker ended while it sent a result leaves half a message in the result pipe, on which the
    # pool's manager thread would wait forever (and `shutdown` with it): with this process's write
    # end closed too, no writer is left and the read ends in end-of-file, which the pool takes as broken
    writer = getattr(getattr(pool, "_result_queue", None), "_writer", None)
    if writer is not None:
        writer.close()


def _import_ray():
    try:
        import ray
    except ImportError:
        raise DependencyNotInstalled(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    return ray


class _RayBackend:
    """Ray tasks; retries are ours (max_retries=0), the same rule as the local pool's."""

    kind = "ray"

    def __init__(self, address: str | None, workers: int | None):
        ray = _import_ray()
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            _ray_connect(ray, address, workers)
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = int(workers) if workers else max(1, cpus)
        self.window = 2 * self.workers
        self._remote = ray.remote(max_retries=0, num_cpus=1)(call_captured)
        ex = ray.exceptions
        self._lost_types = tuple(getattr(ex, n) for n in ("WorkerCrashedError", "NodeDiedError", "ObjectLostError",
                                                           "LocalRayletDiedError", "OwnerDiedError")
                                 if hasattr(ex, n))

    def share(self, obj):
        return self._ray.put(obj)

    def submit(self, fn, shared, task, has_shared):
        return self._remote.remote(fn, shared, task, has_shared)

    def ready(self, ref, timeout: float) -> bool:
        done, _ = self._ray.wait([ref], timeout=timeout)
        return bool(done)

    def wait(self, ref) -> _Outcome:
        try:
            return self._ray.get(ref)
        except self._lost_types:
            raise _LostTask from None
        except self._ray.exceptions.RayTaskError as exc:
            # `call_captured` catches the task's own errors: this one happened before it ran
            cause = getattr(exc, "cause", None)
            if isinstance(cause, ImportError):
                raise HandplanError(f"a Ray worker cannot import what the task needs ({cause}): install the same "
                                    "handplan on every node of the cluster") from None
            raise

    def is_lost(self, ref) -> bool:
        ready, _ = self._ray.wait([ref], timeout=0)
        if not ready:
            return False
        try:
            self._ray.get(ref, timeout=0)
        except self._lost_types:
            return True
        except Exception:  # noqa: BLE001 - any other error shows when the task is reached
            return False
        return False

    def cancel(self, refs) -> None:
        for ref in refs:
            try:
                self._ray.cancel(ref)
            except Exception:  # noqa: BLE001 - finished or already gone
                pass

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False


def _ray_connect(ray, address: str | None, workers: int | None) -> None:
    """`ray.init`, keeping this process's signal handlers: Ray installs its own for SIGTERM (an exit),
    which would replace the stop handlers (`handplan.stopping`) and outlive the executor."""
    handlers = {sig: signal.getsignal(sig) for sig in stopping.STOP_SIGNALS}
    try:
        _ray_init(ray, address, workers)
    finally:
        if threading.current_thread() is threading.main_thread():
            for sig, handler in handlers.items():
                if handler is not None:
                    signal.signal(sig, handler)


def _ray_init(ray, address: str | None, workers: int | None) -> None:
    target = address or os.environ.get("RAY_ADDRESS") or None
    quiet = dict(log_to_driver=False, logging_level=logging.ERROR)
    if target is None or target == "local":
        # address="local": a new instance, never one some other process happens to run here
        ray.init(address="local", num_cpus=int(workers) if workers else os.cpu_count(), include_dashboard=False,
                 runtime_env={"env_vars": {"PYTHONPATH": _driver_path()}}, **quiet)
        return
    if target != "auto":
        _check_reachable(target)
    _probe_cluster(target)
    try:
        ray.init(address=target, **quiet)
    except Exception as exc:  # noqa: BLE001 - the cluster went away since the probe
        raise InputError("executor", None, f"cannot connect to the Ray cluster at {target}: "
                                             f"{_first_line(str(exc))}") from None


_PROBE = ("import logging, sys, ray; ray.init(address=sys.argv[1], log_to_driver=False, "
          "logging_level=logging.ERROR); ray.shutdown()")


def _probe_cluster(target: str) -> None:
    """Connect once from a child process, which can be stopped: ray.init in this
    process retries for minutes, logging every attempt, when something answers
    on the port but no Ray cluster does."""
    import subprocess

    timeout = float(os.environ.get("HANDPLAN_RAY_CONNECT_TIMEOUT", RAY_CONNECT_TIMEOUT_S))
    try:
        probe = subprocess.run([sys.executable, "-c", _PROBE, target], capture_output=True, text=True,
                               timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise InputError("executor", None, f"no Ray cluster answered at {target} within {timeout:g} s "
                                             "(check the address: the head node's GCS port, usually 6379)") from None
    if probe.returncode != 0:
        lines = [ln.strip() for ln in probe.stderr.splitlines() if ln.strip() and not ln.startswith((" ", "["))]
        reason = lines[-1] if lines else f"exit status {probe.returncode}"
        raise InputError("executor", None, f"cannot connect to the Ray cluster at {target}: {reason}")


def _first_line(text: str) -> str:
    return (text.strip().splitlines() or ["?"])[0]


def _driver_path() -> str:
    # workers of a local instance see what this process sees, as spawned pool workers do
    return os.pathsep.join(p for p in sys.path if p)


def _check_reachable(target: str) -> None:
    host, port = _host_port(target)
    try:
        socket.create_connection((host, port), timeout=5.0).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise InputError("executor", None, f"cannot reach a Ray cluster at {target}: {reason} "
                                             f"(start one with `ray start --head`, or check the address)") from None


def _host_port(target: str) -> tuple[str, int]:
    rest = target.split("://", 1)[1] if "://" in target else target
    host, sep, port = rest.rpartition(":")
    if not sep:
        return rest, RAY_DEFAULT_PORT
    if not port.isdigit() or not host:
        raise InputError("executor", None, f"expected ray=HOST:PORT, got ray={target}")
    return host.strip("[]"), int(port)


# ---------------------------------------------------------------------------- the executor

@dataclass
class _Slot:
    index: int
    task: Any
    handle: Any
    attempts: int = 0


class Executor:
    """Runs tasks with `map`; a context manager that releases its workers on exit."""

    def __init__(self, backend, spec: ExecutorSpec, retries: int = DEFAULT_RETRIES):
        self._backend = backend
        self.spec = spec
        self.retries = int(retries)

    @property
    def kind(self) -> str:
        return self._backend.kind

    @property
    def workers(self) -> int:
        return self._backend.workers

    def __repr__(self) -> str:
        return f"Executor({self.spec}, workers={self.workers})"

    def map(self, fn: Callable, tasks: Iterable, shared: Any = None, *, window: int | None = None) -> Iterator:
        """Results of `fn` over `tasks`, in task order (see the module docstring)."""
        _check_importable(fn)
        backend = self._backend
        has_shared = shared is not None
        shared_handle = backend.share(shared) if has_shared else None
        window = max(1, int(window or backend.window))
        source = iter(tasks)
        slots: deque[_Slot] = deque()
        index = 0
        exhausted = False
        try:
            while True:
                while not exhausted and len(slots) < window:
                    try:
                        task = next(source)
                    except StopIteration:
                        exhausted = True
                        break
                    slots.append(_Slot(index, task, backend.submit(fn, shared_handle, task, has_shared)))
                    index += 1
                if not slots:
                    return
                head = slots[0]
                while not backend.ready(head.handle, STOP_POLL_S):
                    stopping.check_hurry()  # a second Ctrl-C does not wait for a long task
                try:
                    outcome = backend.wait(head.handle)
                except _LostTask:
                    # resubmit every task that died with it (a local pool breaks as a whole)
                    for slot in slots:
                        if slot is head or backend.is_lost(slot.handle):
                            self._resubmit(slot, fn, shared_handle, has_shared)
                    continue
                slots.popleft()
                if outcome.error is not None:
                    reraise_captured(outcome.error, head.index)
                yield outcome.value
        finally:
            backend.cancel([s.handle for s in slots])

    def _resubmit(self, slot: _Slot, fn, shared_handle, has_shared) -> None:
        slot.attempts += 1
        if slot.attempts > self.retries:
            raise WorkerLost(f"task {slot.index}: its worker died {slot.attempts} times "
                             f"(retries: {self.retries}); the task itself may crash its worker")
        logging.getLogger(__name__).warning("a worker died; task %d runs again (attempt %d)",
                                            slot.index, slot.attempts + 1)
        slot.handle = self._backend.submit(fn, shared_handle, slot.task, has_shared)

    def close(self) -> None:
        with stopping.protected():  # a signal meanwhile is recorded: a pool shut half-way hangs the exit
            self._backend.close()

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_importable(fn: Callable) -> None:
    qualname = getattr(fn, "__qualname__", "")
    if not callable(fn) or "<lambda>" in qualname or "<locals>" in qualname:
        raise TypeError(f"executor tasks need a module-level function (workers import it by name), got {fn!r}")


def checked_spec(spec: str | ExecutorSpec = "local", workers: int | None = None) -> ExecutorSpec:
    """The executor spec, with `workers` checked: one-line errors before anything starts."""
    spec = spec if isinstance(spec, ExecutorSpec) else ExecutorSpec.parse(spec)
    if workers is not None and int(workers) < 1:
        raise InputError("workers", None, f"expected a positive count, got {workers}")
    most = max_local_workers()
    if spec.kind == "local" and workers is not None and int(workers) > most:
        raise InputError("workers", None, f"at most {most} local processes on this machine ({os.cpu_count()} "
                                            f"CPUs), got {workers}; use --executor ray for a cluster")
    return spec


def max_local_workers() -> int:
    """The most processes a local pool starts: a few per CPU (more only queue for the same cores)."""
    return max(16, 4 * (os.cpu_count() or 1))


def get_executor(spec: str | ExecutorSpec = "local", workers: int | None = None,
                 retries: int = DEFAULT_RETRIES) -> Executor:
    """An executor for `local`, `ray` or `ray=ADDRESS` (see the module docstring).

    `workers`: local processes (default 1: in this process), or Ray tasks at
    once (default: the cluster's CPUs; on a new local instance, its CPUs).
    """
    spec = checked_spec(spec, workers)
    if retries < 0:
        raise InputError("retries", None, f"expected a count >= 0, got {retries}")
    if spec.kind == "local":
        n = int(workers or 1)
        backend = _InlineBackend() if n == 1 else _PoolBackend(n)
    else:
        backend = _RayBackend(spec.address, workers)
    return Executor(backend, spec, retries)
