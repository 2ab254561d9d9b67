"""The evaluator's CSV files: the working CSV a run appends to and resumes from (`RowLog`), NAVSIM's score CSV
with its average row, and the failures CSV. Every whole file is written atomically."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from navsim_io.fileio import atomic_write_bytes
from navsim_io.pdm.rows import AVERAGE_TOKEN, FRAME_COLUMNS, EvaluationError, metric_columns


def _format(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def _parse_row(raw: dict, metric: str) -> dict:
    row = {"token": raw["token"], "valid": raw["valid"] == "True", "error": raw.get("error", "")}
    for column in metric_columns(metric):
        text = raw.get(column, "")
        row[column] = float(text) if text not in ("", None) else math.nan
    if "start_time" in raw:  # a v2 working CSV
        row.update(log_name=raw["log_name"], frame_type=raw["frame_type"],
                   start_time=float(raw["start_time"]) if raw["start_time"] else math.nan)
    return row


def _write_csv(path: Path, lines: Iterable[list]) -> None:
    """A whole CSV via a temporary file + os.replace, so a kill never leaves a half-written file."""
    text = io.StringIO(newline="")
    csv.writer(text).writerows(lines)
    atomic_write_bytes(path, text.getvalue().encode())


class RowLog:
    """The working CSV of a run: one line per finished token, flushed at once, read back to resume."""

    def __init__(self, path: Path, metric: str) -> None:
        self.path = Path(path)
        self.metric = metric
        self.header = ["token", "valid", *metric_columns(metric), *(FRAME_COLUMNS if metric == "v2" else ()), "error"]

    def read(self) -> dict[str, dict]:
        """Finished rows by token; a line cut short by a kill is dropped (and the file rewritten without it)."""
        if not self.path.is_file():
            return {}
        with open(self.path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header != self.header:
                raise EvaluationError(f"{self.path}: columns {header} do not match a metric={self.metric} run; "
                                      f"use another out= directory")
            complete, rows = True, {}
            for values in reader:
                if len(values) != len(self.header):
                    complete = False
                    continue
                row = _parse_row(dict(zip(self.header, values)), self.metric)
                rows[row["token"]] = row
        if not complete:
            self._rewrite(rows.values())
        return rows

    def _rewrite(self, rows: Iterable[dict]) -> None:
        _write_csv(self.path, [self.header, *([_format(row[c]) for c in self.header] for row in rows)])

    def reset(self, rows: Iterable[dict]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rewrite(rows)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow([_format(row[c]) for c in self.header])
            fh.flush()
            os.fsync(fh.fileno())


def average_row(rows: Sequence[dict], metric: str) -> dict:
    """NAVSIM's summary row: column-wise mean skipping NaN (failed tokens), valid = all rows valid."""
    out = {"token": AVERAGE_TOKEN[metric], "valid": bool(rows) and all(r["valid"] for r in rows)}
    for column in metric_columns(metric):
        values = np.array([r[column] for r in rows], dtype=np.float64)
        finite = values[~np.isnan(values)]
        out[column] = float(finite.mean()) if finite.size else math.nan
    return out


def write_score_csv(path: Path, rows: Sequence[dict], metric: str) -> dict:
    """The NAVSIM-format CSV (pandas-style leading index column, `average` row last); returns the average."""
    rows = sorted(rows, key=lambda r: r["token"])
    avg = average_row(rows, metric)
    columns = ["token", "valid", *metric_columns(metric)]
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ([index, *(_format(row[c]) for c in columns)] for index, row in enumerate([*rows, avg]))
    _write_csv(path, [["", *columns], *lines])
    return avg


def read_score_csv(path: str | Path, metric: str) -> tuple[list[dict], dict]:
    """Token rows and the average row of a CSV written by `write_score_csv` (or by NAVSIM)."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        parsed = [_parse_row(raw, metric) for raw in reader]
    if not parsed or parsed[-1]["token"] != AVERAGE_TOKEN[metric]:
        raise EvaluationError(f"{path}: last row is not '{AVERAGE_TOKEN[metric]}'; not a finished score CSV")
    return parsed[:-1], parsed[-1]


def write_failures(path: Path, rows: Sequence[dict], not_found: Mapping[str, str] | None = None) -> None:
    """token, reason of every failed row and of every split token that is in no log (`not_found`)."""
    failed = [(r["token"], r["error"]) for r in rows if not r["valid"]]
    failed += [(token, reason) for token, reason in (not_found or {}).items()]
    _write_csv(path, [["token", "error"], *(list(item) for item in sorted(failed))])
