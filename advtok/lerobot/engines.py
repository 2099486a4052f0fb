"""Where the per-file work units run: ``--engine local`` (this process or its worker processes) or ``ray``.

``encode``, ``fit-bpe`` and ``report`` open a ``session`` (for Ray, the connection starts
then, in the background, while the command reads the dataset), ask it for a pool and
submit work units to it; a pool has ``submit(fn, item) -> concurrent.futures.Future``, so the same
``run`` loop (results in order, progress on the driver as each unit finishes)
drives this process, a process pool and Ray alike. ``groups`` cuts the files
into tasks that each carry enough work to pay for a task's overhead, and
``share`` sends a large object (a tokenizer) to the workers once rather than
with every task. With ``run(..., split=True)`` a unit returns (small, kept): on
Ray ``kept`` (encode's token arrays, fit's action columns) stays in the object
store, only ``small`` reaches the driver, and a later ``run(..., kept=...)``
gives it to its units from the store (``Kept``) instead of through a file. A
Ray pool runs every unit as a Ray task:

- ``address=None`` starts a local Ray instance for the command (``num_cpus``,
  no dashboard, every server on 127.0.0.1) and stops it at the end; an address
  joins that cluster and only disconnects from it at the end;
- a task whose worker dies or that raises anything but an ``AdvtokError`` is
  retried (``RETRIES`` times); an ``AdvtokError`` (a corrupt file, say) would fail
  the same way again, so it comes back at once and fails the command with its
  message, which names the file;
- on failure every pending task is cancelled and waited for, so none is still
  writing when the caller removes its partial output.

Tasks read and write the same paths as local workers, so on a cluster of
several machines the dataset, ``--out`` and the tokenizer must lie on a
filesystem every node mounts at the same path (or in an object store), and
advtok must be installed on every node. A joined cluster's tasks get the
driver's AWS endpoint, region and credential variables (``FORWARDED_ENV``) through
the job's ``runtime_env``, so an ``s3://`` dataset works on a cluster started
without them.

>>> with ray_pool(None, cpus=1) as pool:                      # doctest: +SKIP
...     pool.submit(sum, [1, 2]).result()
3
"""

from __future__ import annotations

import concurrent.futures as cf
import itertools
import os
import signal
import socket
import sys
import threading
import warnings
from collections.abc import Callable, Sequence
from contextlib import contextmanager, nullcontext

import numpy as np

from advtok import _parallel
from advtok.errors import AdvtokError, DatasetError, MissingExtraError

ENGINES = ("local", "ray")
Progress = Callable[[str, int, int], None]  # (stage, done, total): how a command shows its work as it goes
RETRIES = 3  # attempts after the first, for a task whose worker died or that raised something unexpected
CONNECT_TIMEOUT = 5.0  # seconds to reach --ray-address before calling it unreachable
# Ray binds its servers to the node IP it picks; with this switch off it picks the loopback address,
# and every server then listens on 127.0.0.1 only. Ray reads it once, when it is first imported.
_LOOPBACK_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
# The object-store settings of the driver (advtok.fs reads them) that a joined cluster's tasks get too: its nodes
# were started with their own environment, without the endpoint or credentials this command was given.
FORWARDED_ENV = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY",
                 "AWS_SESSION_TOKEN", "AWS_REGION", "AWS_DEFAULT_REGION")


def check_engine(engine: str, ray_address: str | None = None) -> str:
    """``engine`` if it is one advtok has (and ``ray_address`` goes with it); a one-line error otherwise."""
    if engine not in ENGINES:
        raise DatasetError(f"--engine {engine!r} is not known; expected one of {', '.join(ENGINES)}.")
    if ray_address and engine != "ray":
        raise DatasetError("--ray-address needs --engine ray; add it, or drop --ray-address.")
    return engine


def _import_ray(loopback: bool):
    """Import Ray (the ``ray`` extra); with ``loopback``, so that a local instance listens on 127.0.0.1 only."""
    if sys.modules.get("ray") is not None:  # imported before: its node address is already decided
        return sys.modules["ray"]
    old = os.environ.get(_LOOPBACK_SWITCH)
    if loopback:
        os.environ[_LOOPBACK_SWITCH] = "0"
    try:
        import ray
    except ImportError:
        raise MissingExtraError(
            "--engine ray needs the 'ray' package, which is not installed. Install it with: pip install 'advtok[ray]'"
        ) from None
    finally:
        if old is None:
            os.environ.pop(_LOOPBACK_SWITCH, None)
        else:
            os.environ[_LOOPBACK_SWITCH] = old
    return ray


def forwarded_env() -> dict | None:
    """A Ray ``runtime_env`` giving this job's tasks the driver's ``FORWARDED_ENV`` variables (None: it has none).

    A local instance started for the command inherits the whole environment; a running cluster's
    workers do not, so without this an ``s3://`` path fails in every task on a cluster started
    without the credentials.
    """
    env = {k: os.environ[k] for k in FORWARDED_ENV if os.environ.get(k)}
    return {"env_vars": env} if env else None


def _is_loopback(address: str) -> bool:
    host = address.split("://")[-1].rpartition(":")[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def _check_reachable(address: str) -> None:
    """A one-line error for a HOST:PORT nobody answers at, before Ray's own long retries."""
    if "://" in address or address == "auto" or ":" not in address:
        return  # ray:// clients and "auto" are Ray's to resolve
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT):
            pass
    except (OSError, ValueError) as exc:
        raise DatasetError(f"--ray-address {address}: no Ray cluster answers there ({exc}); start one with "
                           "`ray start --head` and pass the address it prints, or drop --ray-address to run "
                           "a local Ray instance.") from None


def _unit(fn, item, *kept):
    """One work unit inside a Ray task: an ``AdvtokError`` comes back as a value, so Ray does not retry it.

    ``kept`` is a task argument, not inside ``item``: Ray hands it over before the task starts, where a
    ``ray.get`` inside the task would give up the task's CPU and wait to get it back.
    """
    _prepare_worker()
    try:
        return True, fn(item, *kept)
    except AdvtokError as exc:
        return False, exc


def _split_unit(fn, item, *kept):
    """``_unit`` for a unit whose result is (small, kept): two task returns, so only the small part reaches the
    driver and ``kept`` stays in the object store for a later task (``Kept``)."""
    ok, value = _unit(fn, item, *kept)
    return ((True, value[0]), value[1]) if ok else ((False, value), None)


def _warm(item) -> None:
    """The work unit of ``RayPool.warm``: nothing past what ``_unit`` does (its import has imported advtok)."""


_PREPARED = False


def quiet_worker(threads: int) -> None:
    """Set up a worker process: no per-call warnings (units report clipping in their summaries) and its share
    of the threads (the processes share the cores, and oversubscribing them costs time)."""
    warnings.simplefilter("ignore")
    os.environ["TOKENIZERS_PARALLELISM"] = "false"
    _parallel.THREADS = threads


def _prepare_worker() -> None:
    """Once per Ray worker process: ``quiet_worker`` with the threads of this task's one CPU of the cluster."""
    global _PREPARED
    if not _PREPARED:
        quiet_worker(1)
        _PREPARED = True


def describe(item) -> str:
    """The data file(s) a work unit covers, for an error message."""
    if isinstance(item, (list, tuple)) and item and not isinstance(item[0], str):
        names = [describe(i) for i in item]
        return names[0] if len(names) == 1 else f"{names[0]} (and {len(names) - 1} more files of its task)"
    if isinstance(item, tuple) and item:
        return str(item[0])  # (src, ...) argument tuples
    return str(getattr(item, "src", item))


def no_progress(stage: str, done: int, total: int) -> None:
    """A ``Progress`` that shows nothing."""


def run(fn, items: list, pool, stage: str, progress: Progress | None, size: Callable = lambda item: 1,
        merge: Callable | None = None, split: bool = False, kept: list | None = None):
    """Map ``fn`` over ``items`` in ``pool`` (None = this process); ``progress`` (if any) counts ``size(item)``.

    Returns the results in order; with ``merge``, their fold ``merge(merge(r0, r1), ...)`` instead,
    taken as results arrive (``merge`` must be exact and commutative), so only a few are held at once.
    With ``split``, ``fn`` returns (small, kept) and each result is (small, ``Kept``), and only
    ``small`` passes through the driver (``keeps``). With ``kept`` (a ``Kept`` per item), unit i is
    ``fn(items[i], kept[i]'s value)``.

    >>> run(abs, [-1, 2], None, "demo", None)
    [1, 2]
    >>> run(abs, [-1, 2], None, "demo", None, merge=lambda a, b: a + b)
    3
    """
    progress = progress or no_progress
    results: list = [None] * len(items)
    acc, empty = None, True
    sizes = [size(item) for item in items]
    total, done = sum(sizes), 0
    progress(stage, 0, total)

    def take(i: int, value) -> None:
        nonlocal acc, empty, done
        if merge is None:
            results[i] = value
        else:
            acc, empty = (value if empty else merge(acc, value)), False
        done += sizes[i]
        progress(stage, done, total)

    given = [() if kept is None else (kept[i],) for i in range(len(items))]
    if pool is None:
        for i, item in enumerate(items):
            value = fn(item, *(k.argument() for k in given[i]))
            take(i, (value[0], Kept(value=value[1])) if split else value)
            del value  # else it stays alive through the next unit, and a merge then holds two results at once
        return results if merge is None else acc
    futures = {(pool.submit_split if split else pool.submit)(fn, item, *given[i]): i for i, item in enumerate(items)}
    try:
        for fut in cf.as_completed(list(futures)):
            take(futures.pop(fut), fut.result())  # the future is dropped with its result
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    return results if merge is None else acc


def groups(items: Sequence, sizes: Sequence[float], parts: int = 1, batch: float = float("inf")) -> list[list]:
    """Consecutive ``items`` in about equal groups: at least ``parts`` of them (workers then get even
    shares) and enough that none holds much more than ``batch`` of size. An item joins the group its
    middle falls in, so a group may pass ``batch`` a little.

    >>> groups("abcd", [1, 1, 1, 1], parts=2)
    [['a', 'b'], ['c', 'd']]
    """
    sizes = np.asarray(sizes, dtype=np.float64)
    total = float(sizes.sum())
    if total == 0:
        return [list(items)] if len(items) else []
    n = max(1, parts, int(np.ceil(total / batch)))
    middle = np.cumsum(sizes) - sizes / 2
    which = np.minimum(n - 1, (middle * n / total).astype(np.int64))
    out: list[list] = [[] for _ in range(n)]
    for item, g in zip(items, which.tolist()):
        out[g].append(item)
    return [g for g in out if g]


_SHARED: dict = {}  # this process's copies of shared objects, by key, oldest first
SHARED_KEPT = 4
_KEYS = itertools.count()


class Shared:
    """A handle to an object sent to the workers once (``share``); ``get()`` inside a work unit gives it."""

    def __init__(self, key: str, value=None, ref=None):
        self.key, self._value, self._ref = key, value, ref

    def get(self):
        if self._value is not None:
            return self._value
        if self.key not in _SHARED:  # first use in this worker: fetch it from the object store, once
            import ray

            while len(_SHARED) >= SHARED_KEPT:  # a sweep shares a tokenizer per setting: keep the latest few
                _SHARED.pop(next(iter(_SHARED)))
            _SHARED[self.key] = ray.get(self._ref)
        return _SHARED[self.key]

    def __getstate__(self):  # the handle travels; the object itself only through the store (or not at all)
        return {"key": self.key, "_value": None if self._ref is not None else self._value, "_ref": self._ref}


class Kept:
    """The kept part of a ``run(..., split=True)`` result, for later work units (``run(..., kept=...)``): the
    value itself, or (Ray) a reference to it in the object store, from which Ray hands it to the task (on one
    node without a copy; Ray spills it to disk when the store is full, and runs its task again if it is lost)."""

    def __init__(self, value=None, ref=None):
        self._value, self._ref = value, ref

    def argument(self):
        """What a unit takes for it: the value, or for a Ray task the reference, which Ray resolves before the task."""
        return self._value if self._ref is None else self._ref


def keeps(pool) -> bool:
    """Whether ``pool`` keeps a unit's large results for later units itself (``run(..., split=True)``): Ray does,
    in its object store; local worker processes pass such data through files (and this process holds it)."""
    return isinstance(pool, RayPool)


def share(pool, value) -> Shared:
    """``value`` for the work units of ``pool``: in the object store once for a Ray pool, as is otherwise."""
    key = f"{os.getpid()}-{next(_KEYS)}"
    if isinstance(pool, RayPool):
        return Shared(key, ref=pool.ray.put(value))
    return Shared(key, value=value)


class RayPool:
    """Work units as Ray tasks; ``submit`` gives a ``concurrent.futures.Future`` of the unit's result."""

    def __init__(self, ray, slots: int):
        self.ray, self.slots = ray, slots
        self._task = ray.remote(_unit).options(num_cpus=1, max_retries=RETRIES, retry_exceptions=True)
        self._split_task = ray.remote(_split_unit).options(num_cpus=1, max_retries=RETRIES, retry_exceptions=True,
                                                           num_returns=2)
        self._refs: dict = {}  # the tasks not finished yet (a finished one's result is not kept alive here)
        self._warming: list = []  # the warm-up tasks (``warm``)
        self._numbers = itertools.count()

    def warm(self) -> None:
        """A no-op task per CPU, so the job's workers start (and import advtok) before the first real task needs
        them; nothing waits for these."""
        self._warming = [self._task.remote(_warm, None) for _ in range(self.slots)]

    def submit(self, fn, item, *kept: Kept) -> cf.Future:
        """``fn(item, *kept values)`` as a task; its future."""
        return self._follow(self._task.remote(fn, item, *(k.argument() for k in kept)), item)

    def submit_split(self, fn, item, *kept: Kept) -> cf.Future:
        """``submit`` for a unit returning (small, kept): the future gives (small, ``Kept``); ``kept`` stays in the store."""
        ref, result = self._split_task.remote(fn, item, *(k.argument() for k in kept))
        return self._follow(ref, item, Kept(ref=result))

    def _follow(self, ref, item, kept: Kept | None = None) -> cf.Future:
        number = next(self._numbers)
        self._refs[number] = ref
        out: cf.Future = cf.Future()

        def done(fut: cf.Future) -> None:
            self._refs.pop(number, None)
            try:
                ok, value = fut.result()
            except Exception as exc:  # the task failed for good: its last try died or raised
                cause = getattr(exc, "cause", None)
                if isinstance(cause, AdvtokError):
                    _settle(out.set_exception, cause)
                    return
                _settle(out.set_exception, DatasetError(
                    f"{describe(item)}: the Ray task failed after {RETRIES + 1} tries "
                    f"({type(cause or exc).__name__}: {_first_line(cause or exc)})."))
                return
            if ok:
                _settle(out.set_result, value if kept is None else (value, kept))
            else:
                _settle(out.set_exception, value)

        ref.future().add_done_callback(done)
        return out

    def stop(self) -> None:
        """Cancel what has not finished and wait until no task of this pool is running."""
        pending = list(self._refs.values())
        warming, self._warming = self._warming, []
        for ref in warming:  # a no-op still waiting for its worker: cancelled before it starts
            self.ray.cancel(ref)
        for ref in pending:
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # finished already, or its worker is gone
                pass
        if pending or warming:
            self.ray.wait(pending + warming, num_returns=len(pending) + len(warming), timeout=60)
        self._refs = {}


def _settle(setter, value) -> None:
    try:
        setter(value)
    except cf.InvalidStateError:  # the caller cancelled this future after an earlier failure
        pass


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else ""


class Session:
    """Where a command's work units will run, set up while the command prepares (``session``).

    For ``ray`` the connection is made in a background thread, begun as soon as its CPU count is known (a
    joined cluster has its own; a local instance takes ``cpus``): importing Ray, joining the cluster (or
    starting the instance) and starting the job's workers (each warmed by a no-op task, which imports advtok
    there) then overlap the command's own reading of the dataset's footers and the tokenizer. ``pool(local)``
    waits for it and gives the ``RayPool``; for ``local`` it is ``local()``'s pool. When the pool's block
    ends, the same thread shuts the connection down (Ray takes up to a quarter of a second for it) while the
    command finishes its own work, and ``close`` waits for that. One thread does both: a local instance's
    processes die with the thread that started them (Linux's parent-death signal follows the thread).
    """

    def __init__(self, engine: str, address: str | None = None, cpus: int | None = None):
        self.engine, self.address, self.cpus = engine, address, cpus
        self._pool: RayPool | None = None
        self._error: BaseException | None = None
        self._ready, self._release = threading.Event(), threading.Event()
        self._thread: threading.Thread | None = None
        self._started = False  # this session connected (or started) Ray: it shuts it down
        if engine == "ray" and (address or cpus is not None):
            self._start()

    def _start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="advtok-ray", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            # A driver registers under this machine's node address; for a cluster on 127.0.0.1 (one started
            # on this machine by the same rule) that must be the loopback address too, or ray.init waits forever.
            ray = _import_ray(loopback=self.address is None or _is_loopback(self.address))
            if not ray.is_initialized():
                _init_ray(ray, self.address, self.cpus)
                self._started = True
            self._pool = RayPool(ray, slots=max(1, int(ray.cluster_resources().get("CPU", 1))))
            self._pool.warm()
        except BaseException as exc:  # raised in the command's thread, by pool()
            self._error = exc
        finally:
            self._ready.set()
        self._release.wait()
        if self._started:  # what this session connected (or started), it shuts down
            ray.shutdown()

    @contextmanager
    def pool(self, local=lambda: nullcontext(None), cpus: int | None = None):
        """The pool for the work units: ``local()``'s (a process pool, or None for this process) or the
        ``RayPool`` (on a local instance of ``cpus`` CPUs, if the session did not know them when it began)."""
        if self.engine != "ray":
            with local() as p:
                yield p
            return
        if self._thread is None:
            self.cpus = cpus
            self._start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        if self._started and threading.current_thread() is threading.main_thread():
            # What ray.init does when the main thread calls it: SIGTERM exits the way an error does (the partial
            # output removed, Ray shut down), rather than killing the process where it stands.
            signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))
        try:
            yield self._pool
        finally:
            self._pool.stop()  # nothing of this pool's is still running (a warm-up task, a failed run's others)
            self._release.set()  # the shutdown begins, in the background

    def close(self) -> None:
        """Disconnect what this session connected (or stop the instance it started), and wait until that is done."""
        self._release.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None


def _init_ray(ray, address: str | None, cpus: int | None) -> None:
    if address:
        _check_reachable(address)
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                     runtime_env=forwarded_env())
        except Exception as exc:
            raise DatasetError(f"--ray-address {address}: could not join the Ray cluster "
                               f"({type(exc).__name__}: {_first_line(exc)}).") from None
    else:
        # address="local" always starts a new instance, whatever RAY_ADDRESS or a leftover
        # /tmp/ray/ray_current_cluster of an earlier run says.
        ray.init(address="local", num_cpus=cpus or os.cpu_count() or 1, include_dashboard=False,
                 log_to_driver=False, logging_level="ERROR")


@contextmanager
def session(engine: str, *, ray_address: str | None = None, cpus: int | None = None):
    """A ``Session`` for ``engine``, begun now (a Ray connection starts in the background) and closed at the end.

    A Ray connection the caller made already (``ray.is_initialized()``) is used and left open; what the
    session starts (or connects), it shuts down at the end. A failure to connect is raised by ``pool()``.
    """
    s = Session(check_engine(engine, ray_address), ray_address, cpus)
    try:
        yield s
    finally:
        s.close()


@contextmanager
def pool(engine: str, local, *, ray_address: str | None = None, cpus: int | None = None):
    """The pool for ``engine``: ``local()``'s (a process pool, or None for this process) or a ``RayPool``."""
    with session(engine, ray_address=ray_address, cpus=cpus) as s, s.pool(local) as p:
        yield p


@contextmanager
def ray_pool(address: str | None, cpus: int | None = None):
    """A ``RayPool`` on the cluster at ``address``, or on a local instance of ``cpus`` CPUs started for it."""
    with pool("ray", None, ray_address=address, cpus=cpus) as p:
        yield p
