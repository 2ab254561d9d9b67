"""Score an agent over a split: the run that turns tokens into NAVSIM's CSVs, resumable and shardable.

Agent inference runs in this process; each token becomes a row (`navsim_io.pdm.rows`: a score or the reason it
has none) scored in a process pool. Rows are appended to a working CSV as they are scored
(`navsim_io.pdm.score_csv`), so a killed run resumes where it stopped; `shard=(i, n)` evaluates every n-th token
and `navsim_io.pdm.shards.merge_shards` joins the shard outputs into the same CSV an unsharded run writes. Every
output carries a stamp (metric version, git commit, package versions, resolved config) next to it, and the run
holds the output's lock (`navsim_io.pdm.outputs`). The stamp's identity includes the digest of the metric cache's
sources (the hashed log and map files): rows scored before a log or map changed are rescored, never resumed.
Split tokens that are in no log (`not_found`) go into the failures CSV and the stamp's counts. metric=v2's
two-frame extended comfort is injected once every token is scored (`navsim_io.pdm.two_frame`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from navsim_io.fileio import atomic_write_bytes
from navsim_io.parallel import pool_context
from navsim_io.pdm.metric_cache import MetricCache, cache_version
from navsim_io.pdm.outputs import OutputLock, output_stem
from navsim_io.pdm.rows import (STATES_KEY, EvaluationError, describe, failed_row, metric_columns, run_agent,
                                score_token)
from navsim_io.pdm.score_csv import RowLog, write_failures, write_score_csv
from navsim_io.pdm.two_frame import StateStore, inject_two_frame_comfort
from navsim_io.provenance import git_commit, package_versions


@dataclass
class EvaluationResult:
    rows: list[dict]
    average: dict
    csv_path: Path
    failures_path: Path
    stamp_path: Path
    metric: str
    seconds: float = 0.0
    resumed: int = 0
    counts: dict = field(default_factory=dict)
    not_found: dict = field(default_factory=dict)  # split tokens in no log -> reason (not in `rows`)

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if not r["valid"]]


def evaluation_stamp(metric: str, config: dict | None = None, **extra) -> dict:
    """What an output was made by: metric and cache versions, git commit, package versions, resolved config."""
    return {"metric": metric, "metric_cache_version": cache_version(), "git_commit": git_commit(),
            "packages": package_versions(), "config": config or {}, **extra}


def shard_tokens(tokens: Sequence[str], shard: tuple[int, int] | None) -> list[str]:
    """Every n-th token starting at i: shards are disjoint, cover the split and balance across logs."""
    if shard is None:
        return list(tokens)
    index, count = shard
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"shard {index}/{count}: need 0 <= i < n")
    return list(tokens)[index::count]



# Worker side of the process pool: the cache is opened once per worker process.
_WORKER: dict = {}


def _init_worker(cache_root: str, rebuild_hint: str, cache_metric: str | None, cache_dataset: str | None,
                 metric: str, sources: dict | None = None) -> None:
    _WORKER["cache"] = MetricCache(cache_root, rebuild_hint, cache_metric, cache_dataset, sources)
    _WORKER["metric"] = metric


def _score_in_worker(token: str, trajectory) -> dict:
    return score_token(_WORKER["cache"], token, trajectory, _WORKER["metric"])


def evaluate(agent, tokens: Sequence[str], scene_source, cache: MetricCache, out_dir: str | Path,
             metric: str = "v1.1", workers: int = 1, shard: tuple[int, int] | None = None,
             config: dict | None = None, retry_failed: bool = False, progress: bool = True,
             not_found: Mapping[str, str] | None = None) -> EvaluationResult:
    """Evaluate `agent` on `tokens` (or this shard of them) and write the CSV, failures list and stamp.

    Agent inference runs in this process (a learned agent keeps its one GPU); scoring runs in `workers` processes.
    Tokens already in the working CSV of `out_dir` are not redone (failed ones too, unless `retry_failed`), unless
    the metric cache's sources changed since they were scored. The outputs are locked while the run writes them
    (`OutputLockedError` for a second run). `not_found`: split tokens that are in no log (token -> reason), written
    to the failures CSV and counted in the stamp; they have no row in the score CSV.
    """
    metric_columns(metric)
    if cache.metric not in (None, metric):
        raise EvaluationError(f"metric cache {cache.root} holds metric={cache.metric} references; "
                              f"metric={metric} needs its own cache")
    with OutputLock(out_dir, output_stem(shard)):
        return _evaluate(agent, tokens, scene_source, cache, Path(out_dir), metric, workers, shard, config,
                         retry_failed, progress, dict(not_found or {}))


def _same_identity(previous: dict, identity: dict, ignore: tuple[str, ...] = ()) -> bool:
    keys = (set(previous) | set(identity)) - set(ignore)
    return all(previous.get(k) == identity.get(k) for k in keys)


def _evaluate(agent, tokens: Sequence[str], scene_source, cache: MetricCache, out_dir: Path, metric: str,
              workers: int, shard: tuple[int, int] | None, config: dict | None, retry_failed: bool, progress: bool,
              not_found: dict[str, str]) -> EvaluationResult:
    unique = list(dict.fromkeys(tokens))
    if len(unique) != len(tokens):
        print(f"warning: {len(tokens) - len(unique)} repeated tokens in the token list; each token is scored once",
              file=sys.stderr, flush=True)
    tokens = unique
    stem = output_stem(shard)
    stamp_path = out_dir / f"{stem}.json"
    identity = {"agent": agent.name(), "metric": metric, "metric_cache_version": cache_version(),
                "tokens": _tokens_digest(tokens), "shard": list(shard) if shard else None,
                "sources": cache.sources_digest()}
    rescore = False
    if stamp_path.is_file():
        previous = json.loads(stamp_path.read_text()).get("identity", {})
        if previous and not _same_identity(previous, identity):
            if not _same_identity(previous, identity, ignore=("sources",)):
                raise EvaluationError(f"{out_dir} holds a different run ({previous}); this run is {identity}. "
                                      f"Use another out= directory (or delete that one) instead of mixing results")
            rescore = True  # same run, but a log or map file changed since its rows were scored
    out_dir.mkdir(parents=True, exist_ok=True)
    stamp = evaluation_stamp(metric, config, identity=identity, started=time.strftime("%Y-%m-%d %H:%M:%S"))
    atomic_write_bytes(stamp_path, json.dumps(stamp, indent=1, default=str).encode())

    todo_all = shard_tokens(tokens, shard)
    log = RowLog(out_dir / f"{stem}.rows.csv", metric)
    store = StateStore(out_dir / f"{stem}.states") if metric == "v2" else None
    wanted = set(todo_all)
    done = {t: r for t, r in log.read().items() if t in wanted}
    if rescore and done:
        print(f"{out_dir}: the metric cache's sources (log and map files) changed since its {len(done)} rows were "
              f"scored; rescoring every token instead of resuming", flush=True)
        done = {}
        if store is not None:
            shutil.rmtree(store.root, ignore_errors=True)
    if retry_failed:
        done = {t: r for t, r in done.items() if r["valid"]}
    if store is not None:  # a scored v2 row is only complete with its simulated states
        done = {t: r for t, r in done.items() if not r["valid"] or t in store}
    log.reset(done.values())
    resumed = len(done)
    todo = [t for t in todo_all if t not in done]
    rows = dict(done)

    def record(row: dict) -> None:
        states = row.pop(STATES_KEY, None)
        if states is not None:  # states first: a row in the working CSV implies its states on disk
            store.save(row["token"], states)
        rows[row["token"]] = row
        log.append(row)

    bar = _progress_bar(len(todo_all), resumed, f"{agent.name()} {metric}", progress)
    start = time.perf_counter()
    agent.initialize()
    pool = ProcessPoolExecutor(workers, mp_context=pool_context(), initializer=_init_worker,
                               initargs=(str(cache.root), cache.rebuild_hint, cache.metric, cache.dataset, metric,
                                         cache.sources)) \
        if workers > 1 else None
    pending: dict[Future, str] = {}
    try:
        for token in todo:
            trajectory, failure = run_agent(agent, scene_source, token, metric)
            if failure is not None:
                record(failure)
                bar.update(1)
                continue
            if pool is None:
                record(score_token(cache, token, trajectory, metric))
                bar.update(1)
                continue
            pending[pool.submit(_score_in_worker, token, trajectory)] = token
            while len(pending) >= 2 * workers:
                _drain(pending, record, bar, metric)
        while pending:
            _drain(pending, record, bar, metric)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
    seconds = time.perf_counter() - start

    final_rows = [rows[t] for t in todo_all]
    if store is not None:
        final_rows = inject_two_frame_comfort(final_rows, store.load)
    csv_path = out_dir / f"{stem}.csv"
    failures_path = out_dir / f"{stem}.failures.csv"
    avg = write_score_csv(csv_path, final_rows, metric)
    not_found = {t: reason for t, reason in not_found.items() if t not in rows}
    write_failures(failures_path, final_rows, not_found)
    counts = {"tokens": len(final_rows), "valid": sum(r["valid"] for r in final_rows),
              "failed": sum(not r["valid"] for r in final_rows), "resumed": resumed}
    if not_found:
        counts["not_found"] = len(not_found)
    stamp.update(finished=time.strftime("%Y-%m-%d %H:%M:%S"), seconds=round(seconds, 3), counts=counts,
                 average={c: avg[c] for c in metric_columns(metric)})
    if not_found:
        stamp["not_found"] = not_found
    atomic_write_bytes(stamp_path, json.dumps(stamp, indent=1, default=str).encode())
    return EvaluationResult(final_rows, avg, csv_path, failures_path, stamp_path, metric, seconds, resumed, counts,
                            not_found)


def _tokens_digest(tokens: Sequence[str]) -> str:
    """Identifies the token list of a run, so a resume or merge never mixes two splits."""
    return hashlib.sha1("\n".join(tokens).encode()).hexdigest()[:16]


def _drain(pending: dict, record, bar, metric: str) -> None:
    """Wait for at least one scoring job and record what finished."""
    finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
    for future in finished:
        token = pending.pop(future)
        try:
            row = future.result()
        except Exception as exc:  # a worker that died (e.g. out of memory) fails only its token
            row = failed_row(token, metric, f"scoring worker failed: {describe(exc)}")
        record(row)
        bar.update(1)


def _progress_bar(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="token", disable=not enabled, dynamic_ncols=True)
