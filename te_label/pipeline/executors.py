"""How frames get labelled: in this process, in a local process pool, or by Ray actors.

Local execution streams frame keys through ``--workers`` processes and yields results in input
order (so the shards are identical whatever the worker count), with a bounded number of frames
in flight (memory stays bounded). Model stages get one device per worker when several devices
are named (``--device cuda:0,cuda:1``). Ray runs whole shards on actors that load their models
once and write their shard files themselves, with the same atomic rename and skip-if-present
rule as a local run.
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import sys
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Callable, Iterable, Iterator, Optional, Sequence, TypeVar

from te_label.foundation.errors import ConfigError
from te_label.foundation.records import FrameKey
from te_label.pipeline.config import RunConfig
from te_label.pipeline.labeller import FrameResult, Worker
from te_label.pipeline.sources import Sources

_WORKER: Optional[Worker] = None
_Plan = TypeVar("_Plan")
# the unit writer of a forked pool (set in the parent before the pool forks; see LocalExecutor.imap_units)
_UNIT_WRITER: Optional[Callable[..., dict]] = None


def _single_threaded_math() -> None:
    """One BLAS/OpenMP thread per worker process: N workers on N cores, not N x N threads."""
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


def _init_forked() -> None:
    _single_threaded_math()


def _init_worker(cfg: RunConfig, devices: "mp.Queue | None") -> None:
    global _WORKER
    _single_threaded_math()
    device = devices.get() if devices is not None else None
    _WORKER = Worker(cfg, device)


def _label_in_worker(key: FrameKey) -> FrameResult:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.label(key)


def _write_unit_in_worker(plan) -> dict:
    """Label a whole unit and write its files here, in the worker (the parent only collects summaries)."""
    assert _WORKER is not None and _UNIT_WRITER is not None, "worker not initialised for units"
    return _UNIT_WRITER(plan, (Outcome(k, plan, *_safe(_WORKER, k)) for k in plan.keys))


class Outcome:
    """A frame's result, or the exception that stopped it (a unit failure, not a frame error)."""

    __slots__ = ("key", "tag", "result", "error")

    def __init__(self, key: FrameKey, tag: object, result: Optional[FrameResult], error: Optional[BaseException]) -> None:
        self.key, self.tag, self.result, self.error = key, tag, result, error


MODEL_FREE_DEPTH = ("size-prior", "none")


def _model_free(cfg: RunConfig) -> bool:
    """True when no stage loads a neural network (forking the parent is then safe and fast)."""
    return cfg.box_source != "detector" and cfg.depth.backend in MODEL_FREE_DEPTH and os.name == "posix"


def devices_of(cfg: RunConfig) -> list[str]:
    """Devices named for the model stages: ``cuda:0,cuda:1`` gives two; ``cpu`` none in particular."""
    names = [d.strip() for d in (cfg.device or "").split(",") if d.strip()]
    return [d for d in names if d != "cpu"]


class LocalExecutor:
    """Labels frames in order with ``workers`` processes (1: in this process)."""

    def __init__(self, cfg: RunConfig, workers: int = 1, window_per_worker: int = 8, sources: Optional[Sources] = None) -> None:
        self.cfg = cfg
        # already opened sources (the runner's, from indexing): the worker built in this process (one worker) or
        # forked from it uses them instead of opening its own (Worker opens its own on a device of its own)
        self.sources = sources
        devices = devices_of(cfg)
        self.workers = max(1, workers, len(devices))
        self.devices = devices
        self.window = self.workers * window_per_worker
        self._pool: Optional[ProcessPoolExecutor] = None
        self._forked = False  # the pool's processes are forks of this one (they inherit _WORKER and _UNIT_WRITER)
        self._frozen = False  # gc.freeze() was called for this run (undone by close)
        self._local: Optional[Worker] = None

    def _start(self) -> None:
        if self.workers == 1:
            if self._local is None:
                self._local = Worker(self.cfg, self.devices[0] if self.devices else None, self.sources)
                gc.freeze()  # the opened sources (tables, boxes) live for the run: not traversed by every full collection
                self._frozen = True
            return
        if self._pool is None:
            global _WORKER
            if not self.devices and _model_free(self.cfg):
                # No model in the parent: build the worker once here (tables read once) and fork it.
                _WORKER = Worker(self.cfg, sources=self.sources)
                if "torch" not in sys.modules:
                    gc.freeze()  # the parent's objects out of the collector: the forks do not touch (copy) their pages
                    self._frozen = True
                    self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("fork"), initializer=_init_forked)
                    self._forked = True
                    return
                _WORKER = None  # something loaded torch: forking it is not safe, spawn instead
            ctx = mp.get_context("spawn")  # safe with threads and CUDA in the parent
            queue = None
            if self.devices:
                queue = ctx.Queue()
                for i in range(self.workers):
                    queue.put(self.devices[i % len(self.devices)])
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker, initargs=(self.cfg, queue))
            self._forked = False

    def writes_units(self, num_units: int) -> bool:
        """True when whole units go to the workers, each writing its own files (``imap_units``).

        Only for a forked pool (no model: the unit writer is inherited, not pickled) and with at least
        two units a worker; otherwise frames are spread one by one (``imap``) and this process writes.
        Measured with 2 workers on 2,000 frames (2-core machine): per-frame tasks cost the parent a
        pickled row and a future per frame and every shard write, which it does while both workers
        run; with units that work is spread over the workers.
        """
        forks = not self.devices and _model_free(self.cfg) and "torch" not in sys.modules  # as _start decides
        return self.workers > 1 and forks and num_units >= 2 * self.workers

    def imap_units(
        self, plans: Sequence[_Plan], write_unit: Callable[..., dict]
    ) -> Iterator[tuple[_Plan, Optional[dict], Optional[BaseException]]]:
        """(plan, summary, None) or (plan, None, exception) per unit, as they finish; the workers write."""
        global _UNIT_WRITER
        _UNIT_WRITER = write_unit  # before the pool forks: the workers inherit it
        self._start()
        if self._pool is None or _WORKER is None or not self._forked:
            raise RuntimeError("imap_units needs a forked pool (see writes_units)")
        pending = {self._pool.submit(_write_unit_in_worker, plan): plan for plan in plans}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                plan = pending.pop(fut)
                try:
                    yield plan, fut.result(), None
                except Exception as exc:
                    yield plan, None, exc

    def imap(self, items: Iterable[tuple[object, FrameKey]]) -> Iterator[Outcome]:
        """(tag, key) pairs in, outcomes out in the same order."""
        self._start()
        if self._local is not None:
            for tag, key in items:
                try:
                    yield Outcome(key, tag, self._local.label(key), None)
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as exc:  # a bug or an I/O failure: the unit fails, the run goes on
                    yield Outcome(key, tag, None, exc)
            return
        assert self._pool is not None
        pending: deque[tuple[object, FrameKey, Future]] = deque()
        for tag, key in items:
            pending.append((tag, key, self._pool.submit(_label_in_worker, key)))
            if len(pending) >= self.window:
                yield self._collect(*pending.popleft())
        while pending:
            yield self._collect(*pending.popleft())

    def _collect(self, tag: object, key: FrameKey, fut: Future) -> Outcome:
        try:
            return Outcome(key, tag, fut.result(), None)
        except Exception as exc:
            return Outcome(key, tag, None, exc)

    def close(self) -> None:
        if self._frozen:  # a process that runs again (a notebook, the tests) collects this run's cycles after all
            gc.unfreeze()
            self._frozen = False
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def reset(self) -> None:
        """Drop a broken pool (a worker died) so the next call starts a fresh one."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def run_shards_on_ray(cfg: RunConfig, plans: Sequence, write_unit, retries: int, log) -> list[dict]:
    """Run shard plans on Ray actors; each actor writes its own shard. Returns per-unit results."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'te-label[ray]'") from None

    started_here = False
    if not ray.is_initialized():
        kwargs = {"include_dashboard": False, "log_to_driver": False}
        if cfg.ray_address:
            ray.init(address=cfg.ray_address, **kwargs)
        else:
            ray.init(num_cpus=max(1, cfg.workers), **kwargs)
        started_here = True

    @ray.remote
    class ShardActor:
        def __init__(self, cfg: RunConfig) -> None:
            self.worker = Worker(cfg)  # models load once per actor

        def process(self, plan) -> dict:
            return write_unit(plan, (Outcome(k, plan, *_safe(self.worker, k)) for k in plan.keys))

    def _submit(actor, plan):
        return actor.process.remote(plan)

    try:
        actors = [ShardActor.remote(cfg) for _ in range(max(1, cfg.workers))]
        results: list[dict] = []
        todo = list(plans)
        for attempt in range(retries + 1):
            failed = []
            pool = ActorPool(actors)
            for plan, res in zip(todo, _ordered(pool, _submit, todo, ray)):
                if isinstance(res, Exception):
                    failed.append((plan, res))
                else:
                    results.append(res)
            if not failed:
                break
            todo = [p for p, _ in failed]
            if attempt < retries:
                log(f"retrying {len(todo)} failed unit(s) (attempt {attempt + 2} of {retries + 1})")
                actors = [ShardActor.remote(cfg) for _ in range(max(1, cfg.workers))]
        else:
            for plan, exc in failed:
                results.append({"shard_id": plan.shard_id, "failed": f"{type(exc).__name__}: {exc}"})
        return results
    finally:
        if started_here:
            ray.shutdown()


def _safe(worker: Worker, key: FrameKey):
    try:
        return worker.label(key), None
    except Exception as exc:
        return None, exc


def _ordered(pool, submit, plans, ray) -> Iterator:
    """Results of ``pool.map`` with each failure returned as its exception instead of raised."""
    for plan in plans:
        pool.submit(submit, plan)
    for _ in plans:
        try:
            yield pool.get_next()
        except Exception as exc:  # RayTaskError / RayActorError
            yield exc
