"""Join the outputs of a sharded evaluation (`shard=(i, n)`, every n-th token) into the CSV an unsharded run
writes, refusing missing, overlapping or mixed shards and shards still being written."""

from __future__ import annotations

import json
import time
from pathlib import Path

from navsim_io.fileio import atomic_write_bytes
from navsim_io.pdm.evaluation import EvaluationResult, evaluation_stamp
from navsim_io.pdm.outputs import OutputLock, OutputLockedError, locks_held_by_others, output_stem
from navsim_io.pdm.rows import EvaluationError, metric_columns
from navsim_io.pdm.score_csv import RowLog, write_failures, write_score_csv
from navsim_io.pdm.two_frame import StateStore, inject_two_frame_comfort


def merge_shards(out_dir: str | Path, metric: str | None = None) -> EvaluationResult:
    """Join `shard_<i>_of_<n>.csv` files into `pdm_score.csv`; refuses missing, overlapping or mixed shards, and
    shards still being written."""
    out_dir = Path(out_dir)
    with OutputLock(out_dir, output_stem(None)):
        return _merge_shards(out_dir, metric)


def _merge_shards(out_dir: Path, metric: str | None) -> EvaluationResult:
    stamps = sorted(out_dir.glob("shard_*_of_*.json"))
    if not stamps:
        raise EvaluationError(f"no shard outputs (shard_<i>_of_<n>.json) in {out_dir}")
    busy = [(path, holder) for path, holder in locks_held_by_others(out_dir) if path.name.startswith(".shard_")]
    if busy:
        path, holder = busy[0]
        raise OutputLockedError(f"{out_dir}: a shard is still being written (lock file {path} is held by {holder}); "
                                f"merge after every shard has finished")
    identities, commits, not_found = [], set(), {}
    for path in stamps:
        stamp = json.loads(path.read_text())
        if "finished" not in stamp:
            raise EvaluationError(f"{path}: shard did not finish; rerun it (it resumes) before merging")
        identities.append(stamp["identity"])
        commits.add(stamp.get("git_commit", "unknown"))
        not_found.update(stamp.get("not_found") or {})
    counts = {tuple(i["shard"])[1] for i in identities}
    if len(counts) != 1:
        raise EvaluationError(f"{out_dir}: shards of different splittings {sorted(counts)}")
    count = counts.pop()
    present = sorted(i["shard"][0] for i in identities)
    if present != list(range(count)):
        missing = sorted(set(range(count)) - set(present))
        raise EvaluationError(f"{out_dir}: shard(s) {missing} of {count} missing; run them before merging")
    keys = {(i["agent"], i["metric"], i["metric_cache_version"], i["tokens"], i.get("sources")) for i in identities}
    if len(keys) != 1:
        raise EvaluationError(f"{out_dir}: shards come from different runs {sorted(keys, key=str)} (agent, metric, "
                              f"cache version, tokens, data sources); rerun the odd ones")
    agent_name, shard_metric, cache_version_used, tokens_digest, sources = keys.pop()
    if metric is not None and metric != shard_metric:
        raise EvaluationError(f"{out_dir}: shards were scored with metric={shard_metric}, not {metric}")
    rows: dict[str, dict] = {}
    shard_of: dict[str, str] = {}
    for index in range(count):
        stem = output_stem((index, count))
        # The working CSV: the shard's rows with their errors, and for v2 before EC, which pairs frames across
        # shards (every n-th token: a frame's predecessor is in another shard).
        for token, row in RowLog(out_dir / f"{stem}.rows.csv", shard_metric).read().items():
            if token in rows:
                raise EvaluationError(f"token {token} appears in more than one shard")
            rows[token] = row
            shard_of[token] = stem
    merged = list(rows.values())
    if shard_metric == "v2":
        stores = {stem: StateStore(out_dir / f"{stem}.states") for stem in set(shard_of.values())}
        merged = inject_two_frame_comfort(merged, lambda token: stores[shard_of[token]].load(token))
    csv_path = out_dir / "pdm_score.csv"
    failures_path = out_dir / "pdm_score.failures.csv"
    stamp_path = out_dir / "pdm_score.json"
    avg = write_score_csv(csv_path, merged, shard_metric)
    not_found = {t: reason for t, reason in not_found.items() if t not in rows}
    write_failures(failures_path, merged, not_found)
    counts = {"tokens": len(merged), "valid": sum(r["valid"] for r in merged),
              "failed": sum(not r["valid"] for r in merged), "shards": count}
    extra = {"not_found": not_found} if not_found else {}
    if not_found:
        counts["not_found"] = len(not_found)
    stamp = evaluation_stamp(shard_metric, {}, identity={"agent": agent_name, "metric": shard_metric,
                                                  "metric_cache_version": cache_version_used,
                                                  "tokens": tokens_digest, "shard": None, "sources": sources},
                      merged_from=[p.name for p in stamps], shard_git_commits=sorted(commits), counts=counts,
                      average={c: avg[c] for c in metric_columns(shard_metric)},
                      finished=time.strftime("%Y-%m-%d %H:%M:%S"), **extra)
    atomic_write_bytes(stamp_path, json.dumps(stamp, indent=1, default=str).encode())
    return EvaluationResult(sorted(merged, key=lambda r: r["token"]), avg, csv_path, failures_path, stamp_path,
                            shard_metric, counts=counts, not_found=not_found)
