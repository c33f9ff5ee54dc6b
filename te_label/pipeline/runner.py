"""Chain the stages over a dataset: plan units, skip what is written, label, write atomically.

The unit of work is a shard: a fixed-size chunk of the dataset's frames in their stable order
(scene, then time). Its file name carries its index and a digest of the configuration hash and
its frame tokens, so a rerun with the same configuration finds it and skips it, and a rerun
with another configuration never mistakes it for its own. Processing a unit is a pure function
of (configuration, unit) whose output is written with a temporary file and a rename: resume,
retries, ``--shard i/N`` slices and Ray all rest on that. Memory is bounded by the frames in
flight plus one shard's rows.
"""

from __future__ import annotations

import hashlib
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Optional, Sequence

import pyarrow.parquet as pq
from tqdm import tqdm

from te_label import __version__
from te_label.foundation.errors import OutputError, StrictModeError, TELabelError, UnitsFailedError  # noqa: F401 (UnitsFailedError re-exported)
from te_label.foundation.records import STATUS_ERROR, FrameKey
from te_label.foundation.records.arrow import schema_of
from te_label.io.shards.reader import SHARD_DIR, read_shard_metadata
from te_label.io.shards.schema import FRAME_SCHEMA
from te_label.io.shards.writer import TMP_SUFFIX, tmp_is_stale, write_rows
from te_label.pipeline.config import RunConfig
from te_label.pipeline.executors import LocalExecutor, Outcome, run_shards_on_ray
from te_label.pipeline.folder_guard import (
    COMPONENT_ROWS_KEY,
    RunLock,
    changed_inputs,
    component_manifest,
    input_identity,
    table_problem,
)
from te_label.pipeline.labeller import FrameLabeller, Worker, make_record, open_components  # noqa: F401 (re-exported)
from te_label.pipeline.run_folder import RunFolder
from te_label.pipeline.sources import open_sources
from te_label.pipeline.summary import ShardSummary, summarize_shards
from te_label.pipeline.timers import StageTimers


@dataclass(frozen=True)
class ShardPlan:
    index: int
    shard_id: str
    keys: tuple[FrameKey, ...]

    @property
    def file_name(self) -> str:
        return f"{self.shard_id}.parquet"


def plan_shards(keys: Sequence[FrameKey], frames_per_shard: int, config_hash: str, dataset: str) -> list[ShardPlan]:
    plans = []
    for index, start in enumerate(range(0, len(keys), frames_per_shard)):
        chunk = tuple(keys[start : start + frames_per_shard])
        digest = hashlib.sha1((config_hash + "\n" + "\n".join(k.frame_token for k in chunk)).encode()).hexdigest()[:10]
        plans.append(ShardPlan(index, f"{dataset}-{index:05d}-{digest}", chunk))
    return plans


@dataclass
class RunSummary:
    out: Path
    config_hash: str
    frames_planned: int
    frames_labelled: int  # this run
    shards_written: int
    shards_skipped: int
    elapsed_s: float
    timers: dict
    totals: ShardSummary = field(repr=False)
    failed_units: list = field(default_factory=list)
    post_passes: dict = field(default_factory=dict)  # name -> summary of each post-pass that ran (aggregate)

    @property
    def num_errors(self) -> int:
        return self.totals.status.get(STATUS_ERROR, 0)

    def as_dict(self) -> dict:
        return {
            "out": str(self.out),
            "config_hash": self.config_hash,
            "te_label_version": __version__,
            "frames_planned": self.frames_planned,
            "frames_labelled_this_run": self.frames_labelled,
            "shards_written": self.shards_written,
            "shards_skipped": self.shards_skipped,
            "failed_units": self.failed_units,
            "elapsed_s": round(self.elapsed_s, 3),
            "frames_per_s": round(self.frames_labelled / self.elapsed_s, 3) if self.elapsed_s > 0 else None,
            "timers": self.timers,
            "totals": self.totals.as_dict(),
            "aggregate": self.post_passes.get("aggregate"),
            **{k: v for k, v in self.post_passes.items() if k != "aggregate"},
        }


def _unlink_unit(out: Path, name: str, components: Sequence) -> None:
    for folder in (out / SHARD_DIR, *(out / c.name for c in components)):
        (folder / name).unlink(missing_ok=True)


def _prepare_out(
    folder: RunFolder,
    cfg: RunConfig,
    config_hash: str,
    inputs: dict[str, str],
    plans: Sequence[ShardPlan],
    components: Sequence,
    log: Callable[[str], None],
) -> dict[str, frozenset[str]]:
    """Check the folder before labelling into it; returns ``--retry-errors``' units (file name -> error frames).

    Nothing finished is deleted unless told: ``--force`` removes every table first, ``--prune`` the
    shards of this configuration outside this run's selection. A table this run would skip is
    verified (``folder_guard.table_problem``) and, when it fails, named and its unit relabelled.
    """
    out = folder.path
    shard_dir = folder.shards_dir
    component_dirs = [out / c.name for c in components]
    shard_dir.mkdir(parents=True, exist_ok=True)
    for d in (shard_dir, *component_dirs):
        for tmp in d.glob(f".*{TMP_SUFFIX}"):
            if tmp_is_stale(tmp):
                tmp.unlink(missing_ok=True)  # left by a killed run; never a complete shard
    existing = sorted(p for p in shard_dir.glob("*.parquet") if not p.name.startswith("."))
    if cfg.force:
        for d in (shard_dir, *component_dirs):
            for p in d.glob("*.parquet"):
                p.unlink(missing_ok=True)
        return {}
    if existing and folder.has_config() and folder.config_hash() == config_hash:
        before = folder.config_document().get("inputs")
        changed = changed_inputs(before, inputs)
        if changed:
            raise OutputError(
                f"{out}: the inputs changed since its labels were written ("
                + "; ".join(f"{k}: {before.get(k)} -> {inputs.get(k)}" for k in changed)
                + "); its labels would be stale: use --force to relabel everything, or another --out"
            )
    by_name = {p.file_name: p for p in plans}
    foreign: list[str] = []
    outside: list[str] = []
    retry: dict[str, frozenset[str]] = {}
    for p in existing:
        plan = by_name.get(p.name)
        if plan is None:
            try:
                h = read_shard_metadata(p).get("config_hash")
            except Exception:  # an unreadable footer: not a table of this run to keep or trust
                outside.append(f"{p.name} (unreadable)")
                continue
            (foreign if h != config_hash else outside).append(p.name)
            continue
        # the name carries a digest of the config hash and the unit's frames: the file is this unit's
        problem = table_problem(p, len(plan.keys), [k.frame_token for k in plan.keys])
        where = p
        if problem is None:
            manifest = component_manifest(p) or {}
            for comp in components:
                where = out / comp.name / p.name
                problem = table_problem(where, manifest.get(comp.name))
                if problem:
                    break
        if problem:
            log(f"resume check: {where}: {problem}; relabelling unit {plan.shard_id} (only it)")
            _unlink_unit(out, p.name, components)
        elif cfg.retry_errors:
            t = pq.read_table(p, columns=["frame_token", "status"])
            errs = frozenset(
                tok for tok, st in zip(t.column("frame_token").to_pylist(), t.column("status").to_pylist()) if st == STATUS_ERROR
            )
            if errs:
                retry[p.name] = errs
    if foreign:
        raise OutputError(
            f"{shard_dir} holds {len(foreign)} shard(s) of another configuration (e.g. {foreign[0]}); "
            "use another --out or --force to replace them"
        )
    if outside:
        if cfg.prune:
            for name in outside:
                name = name.removesuffix(" (unreadable)")
                log(f"--prune: removing {shard_dir / name} (outside this run's selection)")
                _unlink_unit(out, name, components)
        else:
            raise OutputError(
                f"{shard_dir} holds {len(outside)} shard(s) this run does not plan (e.g. {outside[0]}): they were "
                "labelled for another selection (--limit, --scene, --log, --tokens) or dataroot. Nothing was deleted. "
                "Rerun with that selection, use another --out, or --prune to remove them"
            )
    return retry


class UnitWriter:
    """Turns a unit's frame outcomes into its files (components first, the frames shard last).

    ``retry`` (``--retry-errors``): units whose file exists and whose listed frames are relabelled;
    their other rows are kept as written.
    """

    def __init__(
        self,
        cfg: RunConfig,
        out: Path,
        config_hash: str,
        components: Sequence,
        log: Callable[[str], None],
        retry: Optional[dict[str, ShardPlan]] = None,
    ) -> None:
        self.cfg, self.out, self.config_hash, self.components, self.log = cfg, out, config_hash, list(components), log
        self.meta = {"config": cfg.hashed_dict()}
        self.retry = dict(retry or {})  # file name -> the unit's full plan

    def __call__(self, plan: ShardPlan, outcomes: Iterable[Outcome], on_frame: Callable[[], None] = lambda: None) -> dict:
        path = self.out / SHARD_DIR / plan.file_name
        full = self.retry.get(plan.file_name)
        if path.exists() and full is None:  # another worker (or an earlier run) finished it
            return {"shard_id": plan.shard_id, "skipped": True, "frames": 0, "seconds": {}}
        frame_rows, rows = [], {c.name: [] for c in self.components}
        timers = StageTimers()
        for o in outcomes:
            if o.error is not None:  # name the frame the unit failed on
                raise UnitFrameError(o.key.frame_token, o.error) from o.error
            r = o.result
            if r.status == STATUS_ERROR:
                if self.cfg.strict:
                    raise StrictModeError(f"--strict: {r.error}")
                self.log(f"error: {r.error}")
            frame_rows.append(r.row)
            for name, row in r.component_rows.items():
                if row is not None:
                    rows[name].append(row)
            timers.add(r.seconds)
            on_frame()
        relabelled = len(frame_rows)
        if full is not None:
            frame_rows, rows = self._merge(path, full, frame_rows, rows)
        t0 = time.perf_counter()
        for comp in self.components:
            target = self.out / comp.name / plan.file_name
            try:
                write_rows(
                    target,
                    rows[comp.name],
                    schema_of(comp.record_type),
                    self.config_hash,
                    plan.shard_id,
                    self.meta,
                    comp.schema_version,
                )
            except OSError as exc:
                raise OutputWriteError(target, exc) from None
        meta = {**self.meta, COMPONENT_ROWS_KEY: {c.name: len(rows[c.name]) for c in self.components}}
        try:
            write_rows(path, frame_rows, FRAME_SCHEMA, self.config_hash, plan.shard_id, meta)
        except OSError as exc:
            raise OutputWriteError(path, exc) from None
        timers.add({"write": time.perf_counter() - t0})
        return {"shard_id": plan.shard_id, "skipped": False, "frames": relabelled, "seconds": dict(timers.seconds)}

    def _merge(self, path: Path, full: ShardPlan, frame_rows: list, rows: dict) -> tuple[list, dict]:
        """The unit's written rows with the relabelled frames' rows in their place (plan order)."""
        new = {r["frame_token"]: r for r in frame_rows}
        old = pq.read_table(path).to_pylist()
        merged = [new.get(r["frame_token"], r) for r in old]
        order = {k.frame_token: i for i, k in enumerate(full.keys)}
        out_rows = {}
        for comp in self.components:
            kept = [r for r in pq.read_table(self.out / comp.name / path.name).to_pylist() if r.get("frame_token") not in new]
            out_rows[comp.name] = sorted(kept + rows[comp.name], key=lambda r: order.get(r.get("frame_token"), len(order)))
        return merged, out_rows


class UnitFrameError(Exception):
    """A unit stopped on one of its frames by an exception that is not a frame error (it names the frame)."""

    def __init__(self, frame_token: str, cause: BaseException) -> None:
        self.frame_token, self.cause = frame_token, cause
        super().__init__(f"on frame {frame_token}: {type(cause).__name__}: {cause}")

    def __reduce__(self):  # raised in a worker that writes its unit: it travels back pickled
        return (type(self), (self.frame_token, self.cause))


class OutputWriteError(Exception):
    """Writing one of the run's files failed (disk full, permissions): not retried, it names the path."""

    def __init__(self, path: Path, cause: OSError) -> None:
        self.path, self.cause = path, cause
        super().__init__(f"cannot write {path}: {cause.strerror or cause}")

    def __reduce__(self):
        return (type(self), (self.path, self.cause))


def _group_by_plan(outcomes: Iterable[Outcome], plans: Sequence[ShardPlan]) -> Iterable[tuple[ShardPlan, list[Outcome]]]:
    """Consecutive outcomes of each plan (they arrive in plan order), one plan at a time."""
    it = iter(outcomes)
    for plan in plans:
        yield plan, [next(it) for _ in plan.keys]


# A pass over the finished run folder (``te_label.runs``: aggregation), run after all units are written:
# (name, fn(out, cfg, log) -> its summary). The runner takes them as arguments so that this layer
# never imports the post-passes; ``te_label.runs.run_job`` chooses them from the configuration.
PostPass = tuple[str, Callable[[Path, RunConfig, Callable[[str], None]], Optional[dict]]]


def run(
    cfg: RunConfig, log: Callable[[str], None] = lambda m: print(m, file=sys.stderr), post_passes: Sequence[PostPass] = ()
) -> RunSummary:
    """Label the configured frames into ``cfg.out`` (frames shards and component tables), then ``post_passes``."""
    t0 = time.perf_counter()
    timers = StageTimers()
    config_hash = cfg.config_hash()
    with timers("index"):
        sources = open_sources(cfg)  # fails fast on a bad dataroot or option
        keys = sources[0].frame_keys()
    all_keys = keys  # the selection before --limit: the dataroot's identity
    if cfg.limit is not None:
        keys = keys[: cfg.limit]
    plans = plan_shards(keys, cfg.frames_per_shard, config_hash, cfg.dataset)
    slice_i, slice_n = cfg.shard_slice()
    mine = [p for p in plans if p.index % slice_n == slice_i]
    out = Path(cfg.out)
    components = open_components(cfg)
    folder = RunFolder(out)
    lock = RunLock(out)
    lock.acquire(slice_n > 1, config_hash, folder.config_hash)
    try:
        inputs = input_identity(cfg, all_keys)
        retry_errors = _prepare_out(folder, cfg, config_hash, inputs, plans, components, log)
        try:
            folder.write_config(cfg, config_hash, inputs)
        except OSError as exc:
            raise UnitsFailedError(f"cannot write {folder.config_path}: {exc.strerror or exc}") from None
        lock.prepared()
        return _label_and_summarize(
            cfg, folder, config_hash, keys, mine, components, retry_errors, timers, t0, log, post_passes, sources
        )
    finally:
        lock.release()


def _label_and_summarize(
    cfg, folder, config_hash, keys, mine, components, retry_errors, timers, t0, log, post_passes, sources=None
) -> RunSummary:
    out, shard_dir = folder.path, folder.shards_dir
    slice_i, slice_n = cfg.shard_slice()
    todo = [p for p in mine if not (shard_dir / p.file_name).exists()]
    skipped = len(mine) - len(todo)
    retry_plans = {p.file_name: p for p in mine if p.file_name in retry_errors}
    for p in retry_plans.values():
        todo.append(ShardPlan(p.index, p.shard_id, tuple(k for k in p.keys if k.frame_token in retry_errors[p.file_name])))
    if retry_plans:
        log(
            f"--retry-errors: relabelling {sum(len(v) for v in retry_errors.values())} error frame(s) in {len(retry_plans)} shard(s)"
        )
    if skipped:
        log(f"resuming: {skipped} of {len(mine)} shard(s) already written, {sum(len(p.keys) for p in todo)} frame(s) to go")
    writer = UnitWriter(cfg, out, config_hash, components, log, retry_plans)
    frames_mine = sum(len(p.keys) for p in mine)
    bar = tqdm(
        total=frames_mine,
        initial=frames_mine - sum(len(p.keys) for p in todo),
        unit="frame",
        disable=not cfg.progress,
        dynamic_ncols=True,
        file=sys.stderr,
    )
    results: list[dict] = []
    failed: list[dict] = []
    write_error: Optional[OutputWriteError] = None
    try:
        if cfg.executor == "ray":
            results = run_shards_on_ray(cfg, todo, writer, cfg.retries, log)
            bar.update(sum(r.get("frames", 0) for r in results))
        else:
            results, failed = _run_local(cfg, todo, writer, bar, log, sources)
    except OutputWriteError as exc:
        write_error = exc
        failed = [{"shard_id": "(output)", "failed": str(exc)}]
    finally:
        bar.close()
    failed += [r for r in results if "failed" in r]
    written = [r for r in results if "failed" not in r and not r.get("skipped")]
    for r in written:
        timers.add(r["seconds"], calls=r["frames"])
    present = [shard_dir / p.file_name for p in mine if (shard_dir / p.file_name).exists()]
    totals = summarize_shards(present)
    summary = RunSummary(
        out,
        config_hash,
        len(keys),
        sum(r["frames"] for r in written),
        len(written),
        skipped,
        time.perf_counter() - t0,
        timers.as_dict(),
        totals,
        failed,
    )
    post_error: Optional[str] = None
    if post_passes and slice_n == 1 and not failed:
        for name, post_pass in post_passes:
            try:
                with timers(name):
                    summary.post_passes[name] = post_pass(out, cfg, log)
            except (KeyboardInterrupt, TELabelError):
                raise
            except (MemoryError, OSError, ValueError, RuntimeError) as exc:  # the labels are written: say so in run.json
                post_error = f"{name} failed: {type(exc).__name__}: {exc}"
                summary.post_passes[name] = {"failed": post_error}
                break
        summary.timers = timers.as_dict()
        summary.elapsed_s = time.perf_counter() - t0
    elif post_passes and slice_n > 1:
        names = ", ".join(n for n, _ in post_passes)
        log(f"--shard {slice_i}/{slice_n}: {names} waits for all slices; run `te-label aggregate {out}` when they are done")
    try:
        folder.write_summary(summary.as_dict(), slice_i, slice_n)
    except OSError as exc:
        raise UnitsFailedError(
            f"cannot write {folder.summary_path(slice_i, slice_n)}: {exc.strerror or exc}"
            + (f" (and {write_error})" if write_error else "")
        ) from None
    if post_error is not None:
        raise TELabelError(f"{post_error} (the frames shards are written and kept; run.json records it)")
    if write_error is not None:
        raise UnitsFailedError(f"{write_error}; the units written before it are kept (free space, then rerun to resume)")
    if failed:
        raise UnitsFailedError(
            f"{len(failed)} unit(s) failed (the rest were written; rerun to retry): "
            + "; ".join(f"{f['shard_id']}: {f['failed']}" for f in failed[:5])
        )
    return summary


# exceptions that may not recur when a unit is tried again (a worker died, memory ran short, a read failed);
# any other failure is deterministic (same configuration, same frame): it is reported, not retried
_TRANSIENT = (BrokenProcessPool, EOFError, OSError, MemoryError)  # OSError: a read that may succeed next time


def _transient(exc: BaseException) -> bool:
    cause = exc.cause if isinstance(exc, UnitFrameError) else exc
    return isinstance(cause, _TRANSIENT)


def _logging_to_parent(writer: UnitWriter) -> Callable[..., dict]:
    """The unit writer as a worker runs it: its log lines come back in the unit's summary (``log``).

    The worker holds a forked copy of the writer, whose ``log`` (e.g. a list's append in a caller of
    ``run``) would keep them in that process.
    """

    def write(plan: ShardPlan, outcomes: Iterable[Outcome]) -> dict:
        lines: list[str] = []
        writer.log = lines.append  # the worker's copy
        return {**writer(plan, outcomes), "log": lines}

    return write


def _units_written_here(
    executor: LocalExecutor, pending: Sequence[ShardPlan], writer: UnitWriter, bar: Any
) -> Iterator[tuple[ShardPlan, Optional[dict], Optional[Exception]]]:
    """Frames labelled by the executor, each unit written in this process: (plan, summary, None | exception)."""
    items = ((plan, key) for plan in pending for key in plan.keys)
    for plan, outcomes in _group_by_plan(executor.imap(items), pending):
        try:
            yield plan, writer(plan, outcomes, lambda: bar.update(1)), None
        except (StrictModeError, KeyboardInterrupt, OutputWriteError):
            raise
        except Exception as exc:
            yield plan, None, exc


def _run_local(
    cfg: RunConfig, todo: Sequence[ShardPlan], writer: UnitWriter, bar, log, sources=None
) -> tuple[list[dict], list[dict]]:
    # the sources opened for the index serve the in-process or forked worker too (opened once, models loaded once)
    executor = LocalExecutor(cfg, cfg.workers, sources=sources)
    results: list[dict] = []
    try:
        pending = list(todo)
        final: list[tuple[ShardPlan, BaseException]] = []  # deterministic failures: reported, not retried
        for attempt in range(cfg.retries + 1):
            failed: list[tuple[ShardPlan, BaseException]] = []
            by_unit = executor.writes_units(len(pending))
            # by_unit: whole units to the workers, each writes its own files, this process only collects
            units = (
                executor.imap_units(pending, _logging_to_parent(writer))
                if by_unit
                else _units_written_here(executor, pending, writer, bar)
            )
            for plan, res, exc in units:
                if exc is None:
                    assert res is not None
                    for line in res.pop("log", ()):  # what the unit's writer logged in its worker
                        log(line)
                    results.append(res)
                    if by_unit:
                        bar.update(res.get("frames", 0))
                    continue
                if isinstance(exc, (StrictModeError, KeyboardInterrupt, OutputWriteError)):
                    raise exc
                if _transient(exc):
                    failed.append((plan, exc))
                else:
                    final.append((plan, exc))
                log(f"unit {plan.shard_id} failed: {type(exc).__name__}: {exc}")
            if not failed:
                break
            pending = [p for p, _ in failed]
            executor.reset()  # a dead worker breaks the pool: start fresh
            if attempt < cfg.retries:
                log(f"retrying {len(pending)} failed unit(s) (attempt {attempt + 2} of {cfg.retries + 1})")
        final += failed
        return results, [{"shard_id": p.shard_id, "failed": f"{type(e).__name__}: {e}"} for p, e in final]
    finally:
        executor.close()
