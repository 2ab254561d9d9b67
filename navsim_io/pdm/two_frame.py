"""metric=v2's two-frame extended comfort (EC), which needs every frame of a log scored first.

EC compares the agent's simulated states of a frame with those of the frame ~0.5 s before it in the same log
(NAVSIM's `run_pdm_score_one_stage.py`, docs/pdm_score.md). The working CSV therefore keeps each row's
single-frame result (EC NaN, score /14) and the simulated states are kept per token next to it (`StateStore`,
`<stem>.states/`); the final rows are derived from them by pairing frames (`adjacent_frames`) and injecting EC
(`inject_two_frame_comfort`), after a whole run, a resume or a shard merge.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from navsim_io.fileio import atomic_write
from navsim_io.pdm.comfort import EC_MAX_INTERVAL_S, two_frame_extended_comfort
from navsim_io.pdm.rows import EC_COLUMN, metric_columns
from navsim_io.pdm.score_parts import extended_score


class StateStore:
    """The agent's simulated states per token of a v2 run (`<dir>/<token>.npy`, written atomically).

    Two-frame extended comfort pairs a frame with its predecessor only after both are scored, possibly in another
    process, another shard or before an interruption, so the states must outlive the scoring process.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def _path(self, token: str) -> Path:
        return self.root / f"{token}.npy"

    def save(self, token: str, states: np.ndarray) -> None:
        atomic_write(self._path(token), lambda fh: np.save(fh, np.asarray(states, dtype=np.float64),
                                                            allow_pickle=False))

    def __contains__(self, token: str) -> bool:
        return self._path(token).is_file()

    def load(self, token: str) -> np.ndarray | None:
        """The token's states, or None if absent or unreadable (its EC is then NaN)."""
        try:
            return np.load(self._path(token), allow_pickle=False)
        except (OSError, ValueError):
            return None


def adjacent_frames(rows: Sequence[dict]) -> dict[str, str]:
    """now token -> previous token, as NAVSIM's `infer_start_adjacent_mapping`: per log, the valid ORIGINAL rows
    sorted by start time, each paired with its predecessor when |dt| <= 0.55 s (the first frame of every
    contiguous run has none, and neither has a frame after a failed one)."""
    logs: dict[str, list[dict]] = {}
    for row in rows:
        if row["valid"] and row.get("frame_type") == "ORIGINAL":
            logs.setdefault(row["log_name"], []).append(row)
    mapping = {}
    for frames in logs.values():
        frames = sorted(frames, key=lambda r: r["start_time"])
        for previous, current in zip(frames, frames[1:]):
            if abs(current["start_time"] - previous["start_time"]) <= EC_MAX_INTERVAL_S:
                mapping[current["token"]] = previous["token"]
    return mapping


def inject_two_frame_comfort(rows: Sequence[dict], load_states) -> list[dict]:
    """The v2 rows with EC and the final score: NAVSIM's `create_scene_aggregators` + `compute_final_scores`.

    A paired frame gets EC from its own and its predecessor's simulated states (`load_states(token)`) and the
    score prod * (5EP + 5TTC + 2LK + 2HC + 2EC) / 16; an unpaired one keeps EC = NaN and the /14 score. EC is not
    human-filtered. NAVSIM aborts the run on a pair with dt outside (0, 0.55) s (e.g. duplicated start times);
    such a pair, or one whose states are missing, gets EC = NaN here. The input rows are not modified.
    """
    by_token = {r["token"]: r for r in rows}
    mapping = adjacent_frames(rows)
    out = []
    for row in rows:
        row = dict(row)
        if row["valid"]:
            row[EC_COLUMN] = math.nan
            previous = mapping.get(row["token"])
            if previous is not None:
                interval = row["start_time"] - by_token[previous]["start_time"]
                current_states, previous_states = load_states(row["token"]), load_states(previous)
                if current_states is not None and previous_states is not None and \
                        0.0 < interval < EC_MAX_INTERVAL_S:
                    row[EC_COLUMN] = float(two_frame_extended_comfort(current_states, previous_states, interval)[0])
            sub = {c: np.array([row[c]]) for c in metric_columns("v2")}
            row["score"] = float(extended_score(sub, sub[EC_COLUMN])[0])
        out.append(row)
    return out
