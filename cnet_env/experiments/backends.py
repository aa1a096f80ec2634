"""Run a list of independent, picklable tasks on local processes or on a Ray cluster, with retries.

Every sweep of the package (Fig. 1's points in :mod:`baselines.reproduce`, one training run per λ in
:mod:`training.sweep`, a grid of loads) is a list of tasks that each carry their own seed, so the results do not
depend on where they run. :func:`run_tasks` runs them with ``backend="local"`` (``workers`` processes, ``fork`` on
Linux, or the calling process for ``workers=1``) or ``backend="ray"`` (one Ray task per item, at most ``workers``
in flight; ``ray_address=None`` starts a local Ray, an address joins a cluster and ships the client's packages to
it, :func:`ensure_ray`). Every task runs with one BLAS thread (:func:`blas_threads`: a multi-threaded OpenBLAS
moved results in their 16th digit). A task that raises, or whose worker dies, is run again with the same
arguments up to ``retries`` more times; one that still fails is named in a :class:`TaskFailedError` after the
others finished (Ray's own retries are off, so every attempt is counted here). The user's view, with the cluster
set-up, is docs/distributed.md. ``ray`` is needed only for ``backend="ray"`` (``pip install "cnet_env[ray]"``).
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import ctypes
import dataclasses
import functools
import math
import multiprocessing
import os
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

from cnet_env.evaluation.progress import ProgressBar

T = TypeVar("T")
R = TypeVar("R")

#: Values of ``backend``.
BACKENDS: tuple[str, ...] = ("local", "ray")

#: Default number of extra attempts of a failing task.
DEFAULT_RETRIES = 2

#: The package folders shipped to an existing Ray cluster (``runtime_env`` ``py_modules``).
SHIPPED_PACKAGES: tuple[str, ...] = ("cnet_env", "baselines", "training")

#: Seconds allowed for a Ray address to answer before :func:`ensure_ray` gives up: the TCP connection and the
#: first reply of its gRPC server (a GCS or a Ray Client server answers in about a millisecond). Without this
#: check Ray itself retries an address that does not answer for about 12 minutes (20 attempts of about 36 s).
RAY_CONNECT_TIMEOUT_S = 10.0

#: The HTTP/2 connection preface and an empty SETTINGS frame: what a gRPC client sends first; a gRPC server
#: answers with its own SETTINGS frame (frame type 4).
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_HTTP2_SETTINGS = 4


# ======================================================================================== failures
@dataclasses.dataclass
class TaskFailure:
    """One task that failed on every attempt."""

    position: int
    """Its position in the list given to :func:`run_tasks`."""
    label: str
    """What it is (``label(task)``)."""
    attempts: int
    """How many times it was run."""
    error: str
    """The last attempt's error: its type, message and the worker's traceback."""
    first_error: str = ""
    """The first attempt's error, where it differs from the last (a retry can fail for another reason, e.g.
    because the first attempt left files behind)."""


class TaskFailedError(RuntimeError):
    """Some tasks failed on every attempt; the others finished (their results are in :attr:`results`).

    :param description: what was run (e.g. ``"fig1"``)
    :param failures: the failed tasks
    :param results: the results of the tasks that did finish, by position
    """

    def __init__(self, description: str, failures: list[TaskFailure], results: dict[int, Any]) -> None:
        self.description = description
        self.failures = failures
        self.results = results
        lines = [f"{description}: {len(failures)} task(s) failed after every attempt "
                 f"({len(results)} finished):"]
        for failure in failures:
            line = (f"  task {failure.position} ({failure.label}), {failure.attempts} attempt(s): "
                    f"{_last_line(failure.error)}")
            if failure.first_error:
                line += f" (first attempt: {_last_line(failure.first_error)})"
            lines.append(line)
        super().__init__("\n".join(lines))

    def details(self) -> str:
        """Every failure with its full error text (the workers' tracebacks)."""
        parts = [str(self)]
        for failure in self.failures:
            if failure.first_error:
                parts.append(f"--- task {failure.position} ({failure.label}), first attempt:\n"
                             f"{failure.first_error.rstrip()}")
            parts.append(f"--- task {failure.position} ({failure.label}), last attempt:\n{failure.error.rstrip()}")
        return "\n".join(parts)


class BackendUnavailableError(RuntimeError):
    """The backend cannot be used here (``ray`` not installed, a cluster that cannot be reached)."""


def _last_line(error: str) -> str:
    """The last line of an error text (``Type: message`` of a traceback)."""
    return error.strip().splitlines()[-1] if error.strip() else "?"


def _describe(exc: BaseException) -> str:
    """Type, message and traceback of an exception (a Ray task error already holds the worker's traceback)."""
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return text if text.strip() else f"{type(exc).__name__}: {exc}"


class _Attempt:
    """Book-keeping of one task across its attempts."""

    def __init__(self, position: int, label: str, max_attempts: int) -> None:
        self.position, self.label, self.max_attempts = position, label, max_attempts
        self.attempts = 0
        self.error = ""
        self.first_error: str | None = None

    def failed(self, error: str) -> bool:
        """Record a failed attempt; return whether the task may be tried again."""
        if self.first_error is None:
            self.first_error = error
        self.error = error
        return self.attempts < self.max_attempts

    def failure(self) -> TaskFailure:
        """The task's :class:`TaskFailure`."""
        first = self.first_error or ""
        return TaskFailure(self.position, self.label, self.attempts, self.error,
                           first if _last_line(first) != _last_line(self.error) else "")


# ======================================================================================== BLAS threads
#: (setter, getter) symbol pairs of the BLAS libraries whose thread count :func:`blas_threads` controls.
_BLAS_SYMBOLS: tuple[tuple[str, str], ...] = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)
_blas_handles: list[tuple[Any, Any]] | None = None


def _loaded_blas() -> list[tuple[Any, Any]]:
    """``(set_num_threads, get_num_threads)`` of every OpenBLAS loaded in this process (numpy's, scipy's), found
    in ``/proc/self/maps`` (Linux; elsewhere none is found and the thread count is left as it is)."""
    global _blas_handles
    if _blas_handles is not None:
        return _blas_handles
    import numpy  # noqa: F401 (loads numpy's BLAS)

    paths: list[str] = []
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            for line in maps:
                path = line.rsplit(None, 1)[-1] if "/" in line else ""
                name = os.path.basename(path).lower()
                if "openblas" in name and ".so" in name and path not in paths:
                    paths.append(path)
    except OSError:
        pass
    handles = []
    for path in paths:
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for setter, getter in _BLAS_SYMBOLS:
            if hasattr(library, setter) and hasattr(library, getter):
                handles.append((getattr(library, setter), getattr(library, getter)))
                break
    _blas_handles = handles
    return handles


@contextlib.contextmanager
def blas_threads(n: int = 1) -> Iterator[None]:
    """Run the body with ``n`` OpenBLAS threads (restored afterwards), whatever the process started with.

    :param n: threads (>= 1)
    """
    handles = _loaded_blas()
    before = [int(get()) for _set, get in handles]
    for set_threads, _get in handles:
        set_threads(int(n))
    try:
        yield
    finally:
        for (set_threads, _get), threads in zip(handles, before, strict=True):
            set_threads(threads)


#: glibc's mallopt parameters (malloc.h): M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
#: What :func:`keep_freed_memory` sets: arrays up to 32 MiB (glibc's largest mmap threshold) come from the heap,
#: and up to 512 MiB of freed heap stays with the process
KEPT_MMAP_THRESHOLD, KEPT_TRIM_THRESHOLD, KEPT_TOP_PAD = 1 << 25, 1 << 29, 1 << 26


@functools.lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Let this process (and the workers it forks later) reuse the memory of freed large arrays instead of handing
    it back to the kernel (glibc's ``mallopt``; elsewhere nothing changes).

    By default glibc maps every array above a threshold (128 KiB, adapted up to 32 MiB) fresh from the kernel and
    trims the heap's top when it is freed: a simulation that builds and drops arrays of a few MB per chunk (the
    event-by-event evaluator, :mod:`cnet_env.evaluation.continuous`) then pays a page fault per 4 KiB every
    chunk. Measured on Fig. 1's ET points (``python -m baselines.reproduce``): 1.1 million page faults and 3.1 s
    of system time per 40 points, about as much as their user time; none with this setting. Results do not
    change (only where memory comes from); the process keeps up to :data:`KEPT_TRIM_THRESHOLD` bytes of freed
    heap.

    :return: whether the settings were applied (glibc found and every call accepted)
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return all(bool(mallopt(param, value)) for param, value in (
        (_M_MMAP_THRESHOLD, KEPT_MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, KEPT_TRIM_THRESHOLD),
        (_M_TOP_PAD, KEPT_TOP_PAD)))


def _one_thread_call(fn: Callable[[T], R], task: T) -> R:
    """``fn(task)`` with one BLAS thread (see the module docstring)."""
    with blas_threads(1):
        return fn(task)


def _failed(state: _Attempt, error: str, bar: ProgressBar) -> bool:
    """Record a failed attempt of ``state``'s task and say so on ``bar``; return whether it is tried again."""
    what = f"{bar.desc}: task {state.position} ({state.label}) failed on"
    if state.failed(error):
        bar.write(f"{what} attempt {state.attempts}/{state.max_attempts} ({_last_line(error)}); retrying")
        return True
    bar.write(f"{what} every attempt ({state.attempts})")
    return False


# ======================================================================================== entry point
def run_tasks(
    fn: Callable[[T], R],
    tasks: Sequence[T],
    *,
    backend: str = "local",
    ray_address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    description: str = "tasks",
    retries: int = DEFAULT_RETRIES,
    label: Callable[[T], str] | None = None,
    order: Sequence[int] | None = None,
) -> list[R]:
    """Run ``fn(task)`` for every task; return the results in the order of ``tasks``.

    :param fn: a module-level function (picklable by reference: a worker imports its module)
    :param tasks: the tasks (picklable)
    :param backend: ``"local"`` (processes on this machine) or ``"ray"``
    :param ray_address: ``backend="ray"`` only: the cluster to join (``None``: start a local Ray with ``workers``
        CPUs)
    :param workers: processes (local) or tasks in flight (Ray); default: ``min(2, CPUs)`` locally, the cluster's
        CPUs on Ray
    :param progress: draw a tqdm bar over finished tasks on stderr
    :param description: the bar's label, also the first word of every message
    :param retries: extra attempts of a task that fails (>= 0)
    :param label: names a task in messages (default: its ``index`` attribute, else its position)
    :param order: the order in which to start the tasks, as positions (default: as given), e.g. the longest first
        so that the workers stay busy to the end; the results are returned in the order of ``tasks`` anyway
    :return: ``[fn(task) for task in tasks]``
    :raises ValueError: an unknown backend, ``workers < 1``, ``retries < 0``, or ``ray_address`` with ``local``
    :raises BackendUnavailableError: ``backend="ray"`` without ``ray`` installed, or a cluster that cannot be reached
    :raises TaskFailedError: after all tasks ran, if any failed on every attempt
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be an integer >= 1 or None, got {workers!r}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
    if backend == "local" and ray_address is not None:
        raise ValueError(f"ray_address={ray_address!r} needs backend='ray'")
    tasks = list(tasks)
    positions = list(range(len(tasks))) if order is None else [int(i) for i in order]
    if sorted(positions) != list(range(len(tasks))):
        raise ValueError(f"order must be a permutation of range({len(tasks)}), got {list(order or [])}")
    name = label or (lambda task: f"index {task.index}" if hasattr(task, "index") else "")
    states = {i: _Attempt(i, name(tasks[i]) or f"#{i}", retries + 1) for i in positions}
    if not tasks:
        return []
    bar = ProgressBar(len(tasks), description, unit="pt", delay=0.0, disable=not progress)
    try:
        if backend == "ray":
            results = _run_ray(fn, tasks, positions, states, bar, ray_address, workers)
        elif (workers or default_local_workers()) <= 1:
            results = _run_inline(fn, tasks, positions, states, bar)
        else:
            results = _run_processes(fn, tasks, positions, states, bar, workers or default_local_workers())
    finally:
        bar.close()
    failures = [s.failure() for s in states.values() if s.position not in results]
    if failures:
        raise TaskFailedError(description, sorted(failures, key=lambda f: f.position), results)
    return [results[i] for i in range(len(tasks))]


def default_local_workers() -> int:
    """Default number of local worker processes: ``min(2, CPUs)`` (the package's 2-core reference machine)."""
    return max(1, min(2, os.cpu_count() or 1))


# ======================================================================================== local
def _run_inline(fn: Callable[[T], R], tasks: list[T], positions: list[int], states: dict[int, _Attempt],
                bar: ProgressBar) -> dict[int, R]:
    results: dict[int, R] = {}
    for i in positions:
        state = states[i]
        while True:
            state.attempts += 1
            try:
                results[i] = _one_thread_call(fn, tasks[i])
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001 (every failure is reported)
                if _failed(state, _describe(exc), bar):
                    continue
            else:
                bar.update()
            break
    return results


def _call_in_worker(fn: Callable[[T], R], task: T) -> tuple[bool, Any]:
    """Run ``fn(task)`` in a worker; an exception comes back as text, so an unpicklable one cannot break the pool."""
    try:
        return True, _one_thread_call(fn, task)
    except BaseException as exc:  # noqa: BLE001
        return False, _describe(exc)


def _run_processes(fn: Callable[[T], R], tasks: list[T], positions: list[int], states: dict[int, _Attempt],
                   bar: ProgressBar, workers: int) -> dict[int, R]:
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    results: dict[int, R] = {}
    queue = list(positions)  # not yet submitted, in start order
    while queue:
        # a worker that dies (killed, out of memory) breaks the whole pool: the tasks in flight count an attempt
        # each, the pool is made again and the rest go on
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
            running: dict[concurrent.futures.Future, int] = {}

            def submit(pool: concurrent.futures.ProcessPoolExecutor,
                       running: dict[concurrent.futures.Future, int]) -> None:
                while queue and len(running) < workers:
                    i = queue.pop(0)
                    states[i].attempts += 1
                    running[pool.submit(_call_in_worker, fn, tasks[i])] = i

            submit(pool, running)
            broken = False
            while running:
                done, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
                for future in done:
                    i = running.pop(future)
                    state = states[i]
                    try:
                        ok, value = future.result()
                    except BrokenProcessPool as exc:
                        ok, value = False, f"the worker process died ({exc})"
                        broken = True
                    if ok:
                        results[i] = value
                        bar.update()
                    elif _failed(state, value, bar):
                        queue.insert(0, i)
                if broken:
                    for i in running.values():  # lost with the pool: count the attempt, try again
                        state = states[i]
                        if state.failed("the worker process died while the task ran"):
                            queue.insert(0, i)
                    running.clear()
                    break
                submit(pool, running)
    return results


# ======================================================================================== Ray
_RAY_STARTED_HERE = False


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise BackendUnavailableError(
            "backend 'ray' needs the ray package, which is not installed: pip install torch==2.13.0 && "
            "pip install \"cnet_env[ray]\" (see docs/distributed.md), or use backend 'local'"
        ) from exc
    return ray


def _shipped_modules() -> list[str]:
    """The folders of :data:`SHIPPED_PACKAGES` that are importable here."""
    import importlib.util

    folders = []
    for name in SHIPPED_PACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            folders.append(str(Path(next(iter(spec.submodule_search_locations)))))
    return folders


def _check_timeout(name: str, value: Any) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is a finite number of seconds > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")


def _ray_endpoint(ray_address: str) -> tuple[str, int] | None:
    """The ``(host, port)`` that joining ``ray_address`` connects to first (``auto``: the running cluster Ray
    finds on this machine); ``None`` where it cannot be told here (Ray then reports the address itself).

    :raises BackendUnavailableError: ``auto`` and no running Ray instance is found
    """
    address = ray_address.strip()
    if address == "local":
        return None
    if address == "auto":
        _import_ray()  # a clear error where ray is missing
        try:
            from ray._private.services import canonicalize_bootstrap_address

            address = canonicalize_bootstrap_address("auto") or ""
        except ConnectionError as exc:  # no running Ray instance found
            raise BackendUnavailableError(f"cannot reach the Ray cluster at 'auto': {exc}") from exc
        except Exception:  # noqa: BLE001 (a private helper of Ray: where it changes, Ray reports the address)
            return None
    address = address.removeprefix("ray://")
    host, _, port = address.rpartition(":")
    host = host.strip("[]")  # an IPv6 literal, [::1]:6379
    if not host or not port.isdecimal() or not port.isascii():
        return None
    return host, int(port)


def check_ray_address(ray_address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Check within ``timeout`` seconds that a Ray cluster answers at ``ray_address``: its port accepts a TCP
    connection and answers as a gRPC server (a Ray GCS or Ray Client server) does.

    With ``RAY_USE_TLS`` set only the TCP connection is checked (the server then expects TLS first).

    :param ray_address: ``HOST:PORT``, ``ray://HOST:PORT``, ``auto`` (``local`` is not checked)
    :param timeout: seconds for the connection and for the reply
    :raises BackendUnavailableError: naming the address, what failed and what to change
    """
    import socket
    import time

    _check_timeout("timeout", timeout)
    if not isinstance(ray_address, str):
        raise TypeError(f"ray_address must be a string (HOST:PORT, ray://HOST:PORT, auto), got "
                        f"{type(ray_address).__name__} {ray_address!r}")
    if not ray_address.strip():
        raise ValueError("ray_address must be a Ray address (HOST:PORT, ray://HOST:PORT, auto), got an empty string")
    endpoint = _ray_endpoint(ray_address)
    if endpoint is None:
        return
    host, port = endpoint
    fix = ("start a cluster there (ray start --head), give the head's address (HOST:6379, ray://HOST:10001 or "
           "auto on a node of the cluster), or leave the address out to start a local Ray")
    where = f"the Ray cluster at {ray_address!r}" + ("" if ray_address.strip() == f"{host}:{port}" else
                                                       f" ({host}:{port})")
    deadline = time.monotonic() + timeout
    try:
        connection = socket.create_connection((host, port), timeout=timeout)
    except OSError as exc:  # refused, unreachable, unknown host, timed out
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise BackendUnavailableError(f"cannot reach {where} within {timeout:g} s: {reason}; {fix}") from exc
    with connection:
        if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true", "yes"):
            return
        reply = b""
        try:
            connection.sendall(_HTTP2_PREFACE)
            while len(reply) < 9:
                connection.settimeout(max(1e-3, deadline - time.monotonic()))  # one deadline for both steps
                chunk = connection.recv(9 - len(reply))
                if not chunk:
                    break
                reply += chunk
        except OSError:
            pass
    if len(reply) < 9 or reply[3] != _HTTP2_SETTINGS:
        raise BackendUnavailableError(
            f"{where} accepts connections but does not answer as Ray does (no gRPC reply within {timeout:g} s): "
            f"is it another service's port, e.g. the dashboard's (8265)? The head's GCS listens on 6379 by default, "
            f"Ray Client on 10001; {fix}")


def ensure_ray(ray_address: str | None = None, workers: int | None = None,
               connect_timeout: float = RAY_CONNECT_TIMEOUT_S) -> Any:
    """Connect to Ray: join ``ray_address``, or start a local Ray with ``workers`` CPUs; once per process.

    A local Ray started here is shut down when the process exits (also after an error). Joining a cluster ships
    this client's ``cnet_env``, ``baselines`` and ``training`` folders to it (``runtime_env`` ``py_modules``).
    An address is first checked to answer (:func:`check_ray_address`, within ``connect_timeout`` seconds), and
    Ray then tries it once (``RAY_gcs_server_port_wait_time_s=1`` unless that is set already; Ray's own default
    retries for about 12 minutes), so an address that does not answer ends with an error in seconds.

    :param ray_address: the cluster (``None``: a local Ray)
    :param workers: CPUs of a local Ray (default: ``min(2, CPUs)``)
    :param connect_timeout: seconds allowed for the address to answer (> 0)
    :return: the ``ray`` module, initialised
    :raises BackendUnavailableError: ``ray`` is not installed, or the cluster cannot be reached
    """
    global _RAY_STARTED_HERE
    ray = _import_ray()
    if ray.is_initialized():
        return ray
    _check_timeout("connect_timeout", connect_timeout)
    # quiet, and no metrics exporter or dashboard on a local one (nothing outside the machine is reached)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        if ray_address is None:
            with _sigint_deferred():
                ray.init(num_cpus=workers or default_local_workers(), include_dashboard=False, log_to_driver=True,
                         configure_logging=False)
                _RAY_STARTED_HERE = True
                atexit.register(shutdown_ray)
        else:
            check_ray_address(ray_address, connect_timeout)
            with _environment(RAY_gcs_server_port_wait_time_s="1"), _sigint_deferred():
                ray.init(address=ray_address, runtime_env={"py_modules": _shipped_modules()},
                         configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        if isinstance(exc, BackendUnavailableError):
            raise
        where = "a local Ray" if ray_address is None else f"the Ray cluster at {ray_address!r}"
        raise BackendUnavailableError(f"cannot start or reach {where}: {exc}") from exc
    return ray


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold SIGINT back while the body (``ray.init``) runs; if one came, leave Ray and raise KeyboardInterrupt then.

    ``ray.init`` interrupted half-way leaves processes behind and its shutdown can crash the interpreter
    (measured: a segmentation fault, or exit status 1 instead of 130); a start takes a few seconds. Outside the
    main thread (where no signal handler can be set) the body runs as it is.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received:
            leave_ray()
            raise KeyboardInterrupt


@contextlib.contextmanager
def _environment(**defaults: str) -> Iterator[None]:
    """Set environment variables that are not set already, for the body only."""
    added = [name for name in defaults if name not in os.environ]
    for name in added:
        os.environ[name] = defaults[name]
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


def shutdown_ray() -> None:
    """Shut down the local Ray that :func:`ensure_ray` started (nothing if it joined a cluster or started none)."""
    global _RAY_STARTED_HERE
    if _RAY_STARTED_HERE:
        import ray

        ray.shutdown()
        _RAY_STARTED_HERE = False


def _ray_call(fn: Callable[[T], R], task: T) -> R:
    """Body of every Ray task (module-level, so that Ray pickles it by reference)."""
    return _one_thread_call(fn, task)


def leave_ray() -> None:
    """Shut down the local Ray that :func:`ensure_ray` started, or disconnect from the cluster it joined (which
    ends this driver's tasks there); nothing if Ray is not initialised.

    Called on SIGINT: a process that exits with Ray still connected exits with status 1 where Python's own
    exit by SIGINT gives 130, the status of an interrupted command everywhere else in the package.
    """
    global _RAY_STARTED_HERE
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
    _RAY_STARTED_HERE = False


def _run_ray(fn: Callable[[T], R], tasks: list[T], positions: list[int], states: dict[int, _Attempt], bar: ProgressBar,
             ray_address: str | None, workers: int | None) -> dict[int, R]:
    try:
        return _run_ray_tasks(fn, tasks, positions, states, bar, ray_address, workers)
    except KeyboardInterrupt:  # SIGINT: leave Ray, so that the process exits by SIGINT (status 130)
        leave_ray()
        raise


def _run_ray_tasks(fn: Callable[[T], R], tasks: list[T], positions: list[int], states: dict[int, _Attempt],
                   bar: ProgressBar, ray_address: str | None, workers: int | None) -> dict[int, R]:
    ray = ensure_ray(ray_address, workers)
    if workers is None:
        workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
    # no retries inside Ray: each attempt is submitted (and counted) here
    remote = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(_ray_call)
    fn_ref = ray.put(fn)
    results: dict[int, R] = {}
    queue = list(positions)
    running: dict[Any, int] = {}

    def submit() -> None:
        while queue and len(running) < workers:
            i = queue.pop(0)
            states[i].attempts += 1
            running[remote.remote(fn_ref, tasks[i])] = i

    submit()
    while running:
        done, _ = ray.wait(list(running), num_returns=1)
        for ref in done:
            i = running.pop(ref)
            state = states[i]
            try:
                results[i] = ray.get(ref)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001 (RayTaskError, WorkerCrashedError, ...)
                if _failed(state, _describe(exc), bar):
                    queue.insert(0, i)
            else:
                bar.update()
        submit()
    return results


def run_points(fn: Callable[[T], R], tasks: Sequence[T], **options: Any) -> list[R]:
    """:func:`run_tasks` for a grid of points (e.g. ``baselines.evaluate`` with several loads): one task per point,
    labelled ``"points"`` unless ``description`` says otherwise.

    Each task must carry its own seed (:func:`point_seed`) so that the results are the same on every backend.

    :param fn: a module-level function of one task
    :param tasks: one per point
    :param options: :func:`run_tasks`' keywords (``backend``, ``ray_address``, ``workers``, ``progress``, …)
    :return: the results, in the order of ``tasks``
    """
    return run_tasks(fn, tasks, **{"description": "points", **options})


def point_seed(seed: int, index: int) -> Any:
    """The seed of point ``index`` of a run seeded with ``seed``: ``SeedSequence(seed, spawn_key=(index,))``
    (the ``index``-th child of ``SeedSequence(seed)``, independent of how many points there are).

    :param seed: the run's seed (>= 0)
    :param index: the point's index (>= 0)
    :return: a :class:`numpy.random.SeedSequence`
    """
    import numpy as np

    return np.random.SeedSequence(int(seed), spawn_key=(int(index),))
