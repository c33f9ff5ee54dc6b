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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from tqdm import tqdm

from te_label import __version__
from te_label.foundation.errors import OutputError, StrictModeError, UnitsFailedError  # noqa: F401 (UnitsFailedError re-exported)
from te_label.foundation.records import STATUS_ERROR, FrameKey
from te_label.foundation.records.arrow import schema_of
from te_label.io.shards.reader import SHARD_DIR, read_shard_metadata
from te_label.io.shards.schema import FRAME_SCHEMA
from te_label.io.shards.writer import TMP_SUFFIX, tmp_is_stale, write_rows
from te_label.pipeline.config import RunConfig
from te_label.pipeline.executors import LocalExecutor, Outcome, run_shards_on_ray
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


def _prepare_out(shard_dir: Path, config_hash: str, force: bool, planned: set[str], component_dirs: Sequence[Path] = ()) -> None:
    shard_dir.mkdir(parents=True, exist_ok=True)
    for folder in (shard_dir, *component_dirs):
        for tmp in folder.glob(f".*{TMP_SUFFIX}"):
            if tmp_is_stale(tmp):
                tmp.unlink(missing_ok=True)  # left by a killed run; never a complete shard
    existing = [p for p in shard_dir.glob("*.parquet")]
    if force:
        for folder in (shard_dir, *component_dirs):
            for p in folder.glob("*.parquet"):
                p.unlink(missing_ok=True)
        return
    foreign = []
    for p in existing:
        try:
            h = read_shard_metadata(p).get("config_hash")
        except Exception:  # unreadable: not ours to trust
            h = None
        if h != config_hash:
            foreign.append(p.name)
        elif p.name not in planned:
            p.unlink(missing_ok=True)  # same configuration, superseded selection (e.g. another --limit)
    if foreign:
        raise OutputError(
            f"{shard_dir} holds {len(foreign)} shard(s) of another configuration (e.g. {foreign[0]}); "
            "use another --out or --force to replace them"
        )


class UnitWriter:
    """Turns a unit's frame outcomes into its files (components first, the frames shard last)."""

    def __init__(self, cfg: RunConfig, out: Path, config_hash: str, components: Sequence, log: Callable[[str], None]) -> None:
        self.cfg, self.out, self.config_hash, self.components, self.log = cfg, out, config_hash, list(components), log
        self.meta = {"config": cfg.hashed_dict()}

    def __call__(self, plan: ShardPlan, outcomes: Iterable[Outcome], on_frame: Callable[[], None] = lambda: None) -> dict:
        path = self.out / SHARD_DIR / plan.file_name
        if path.exists():  # another worker (or an earlier run) finished it
            return {"shard_id": plan.shard_id, "skipped": True, "frames": 0, "seconds": {}}
        frame_rows, rows = [], {c.name: [] for c in self.components}
        timers = StageTimers()
        for o in outcomes:
            if o.error is not None:
                raise o.error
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
        t0 = time.perf_counter()
        for comp in self.components:
            write_rows(
                self.out / comp.name / plan.file_name,
                rows[comp.name],
                schema_of(comp.record_type),
                self.config_hash,
                plan.shard_id,
                self.meta,
                comp.schema_version,
            )
        write_rows(path, frame_rows, FRAME_SCHEMA, self.config_hash, plan.shard_id, self.meta)
        timers.add({"write": time.perf_counter() - t0})
        return {"shard_id": plan.shard_id, "skipped": False, "frames": len(frame_rows), "seconds": dict(timers.seconds)}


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
        adapter, _, _ = open_sources(cfg)  # fails fast on a bad dataroot or option
        keys = adapter.frame_keys()
    if cfg.limit is not None:
        keys = keys[: cfg.limit]
    plans = plan_shards(keys, cfg.frames_per_shard, config_hash, cfg.dataset)
    slice_i, slice_n = cfg.shard_slice()
    mine = [p for p in plans if p.index % slice_n == slice_i]
    out = Path(cfg.out)
    shard_dir = out / SHARD_DIR
    components = open_components(cfg)
    _prepare_out(shard_dir, config_hash, cfg.force, {p.file_name for p in plans}, [out / c.name for c in components])
    folder = RunFolder(out)
    folder.write_config(cfg, config_hash)

    todo = [p for p in mine if not (shard_dir / p.file_name).exists()]
    skipped = len(mine) - len(todo)
    if skipped:
        log(f"resuming: {skipped} of {len(mine)} shard(s) already written, {sum(len(p.keys) for p in todo)} frame(s) to go")
    writer = UnitWriter(cfg, out, config_hash, components, log)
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
    try:
        if cfg.executor == "ray":
            results = run_shards_on_ray(cfg, todo, writer, cfg.retries, log)
            bar.update(sum(r.get("frames", 0) for r in results))
        else:
            results, failed = _run_local(cfg, todo, writer, bar, log)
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
    if post_passes and slice_n == 1 and not failed:
        for name, post_pass in post_passes:
            with timers(name):
                summary.post_passes[name] = post_pass(out, cfg, log)
        summary.timers = timers.as_dict()
        summary.elapsed_s = time.perf_counter() - t0
    elif post_passes and slice_n > 1:
        names = ", ".join(n for n, _ in post_passes)
        log(f"--shard {slice_i}/{slice_n}: {names} waits for all slices; run `te-label aggregate {out}` when they are done")
    folder.write_summary(summary.as_dict(), slice_i, slice_n)
    if failed:
        raise UnitsFailedError(
            f"{len(failed)} unit(s) failed after {cfg.retries} retries (the rest were written; rerun to retry): "
            + "; ".join(f"{f['shard_id']}: {f['failed']}" for f in failed[:5])
        )
    return summary


def _run_local(cfg: RunConfig, todo: Sequence[ShardPlan], writer: UnitWriter, bar, log) -> tuple[list[dict], list[dict]]:
    executor = LocalExecutor(cfg, cfg.workers)
    results: list[dict] = []
    try:
        pending = list(todo)
        for attempt in range(cfg.retries + 1):
            failed: list[tuple[ShardPlan, BaseException]] = []
            items = ((plan, key) for plan in pending for key in plan.keys)
            for plan, outcomes in _group_by_plan(executor.imap(items), pending):
                try:
                    results.append(writer(plan, outcomes, lambda: bar.update(1)))
                except (StrictModeError, KeyboardInterrupt):
                    raise
                except Exception as exc:
                    failed.append((plan, exc))
                    log(f"unit {plan.shard_id} failed: {type(exc).__name__}: {exc}")
            if not failed:
                return results, []
            pending = [p for p, _ in failed]
            executor.reset()  # a dead worker breaks the pool: start fresh
            if attempt < cfg.retries:
                log(f"retrying {len(pending)} failed unit(s) (attempt {attempt + 2} of {cfg.retries + 1})")
        return results, [{"shard_id": p.shard_id, "failed": f"{type(e).__name__}: {e}"} for p, e in failed]
    finally:
        executor.close()
