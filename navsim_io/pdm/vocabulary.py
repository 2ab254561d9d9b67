"""PDM sub-scores of one fixed set of proposals (a trajectory vocabulary) in every scene of a metric cache.

A planner that learns how each of its anchors would score (Hydra-MDP's idea) needs these as training targets; the
batched scorer makes them cheap (all anchors of a scene in one call, against the scene's cached reference).
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from navsim_io.parallel import pool_context
from navsim_io.pdm.metric_cache import MetricCache
from navsim_io.pdm.rows import describe
from navsim_io.pdm.score_parts import V11_COLUMNS, V2_COLUMNS
from navsim_io.pdm.scorer import score_proposals

VOCABULARY_COLUMNS = {"v1.1": V11_COLUMNS + ("score",), "v2": V2_COLUMNS + ("score",)}


@dataclass
class VocabularyScores:
    """`scores[i, k, m]`: column m of proposal k in scene `tokens[i]`; `failed`: token -> why it has no row."""

    metric: str
    tokens: list[str]
    scores: np.ndarray  # (N, K, M) float32
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def columns(self) -> tuple[str, ...]:
        return VOCABULARY_COLUMNS[self.metric]


def proposal_scores(world, proposals: np.ndarray, metric: str) -> np.ndarray:
    """(P, M) float32 sub-scores (VOCABULARY_COLUMNS[metric], the score last) of P proposals in one world, in one
    batched scorer call."""
    rows = score_proposals(world, proposals, metric)
    return np.array([[float(row[c]) for c in VOCABULARY_COLUMNS[metric]] for row in rows], dtype=np.float32)


def _score_scene(cache: MetricCache, token: str, proposals: np.ndarray, metric: str) -> np.ndarray | str:
    """(K, M) sub-scores of the proposals in one scene, or the reason it could not be scored."""
    try:
        return proposal_scores(cache.load(token), proposals, metric)
    except Exception as exc:  # noqa: BLE001 - a bad scene is reported, the others are still scored
        return describe(exc)


_WORKER: dict = {}


def _init_worker(cache: MetricCache, proposals: np.ndarray, metric: str) -> None:
    _WORKER.update(cache=cache, proposals=proposals, metric=metric)


def _score_in_worker(token: str):
    return _score_scene(_WORKER["cache"], token, _WORKER["proposals"], _WORKER["metric"])


def score_vocabulary(cache: MetricCache, tokens: Sequence[str], proposals: np.ndarray, metric: str = "v1.1",
                     workers: int = 1, progress: bool = False) -> VocabularyScores:
    """Score the (K, T, 3) ego-local proposals in every scene of `tokens` (single-frame scores; v2 without the
    two-frame extended comfort). A scene that cannot be loaded or scored is listed in `failed`, not scored 0."""
    if metric not in VOCABULARY_COLUMNS:
        raise ValueError(f"score_vocabulary: metric must be one of {tuple(VOCABULARY_COLUMNS)}, got {metric!r}")
    proposals = np.asarray(proposals, dtype=np.float64)
    if proposals.ndim != 3 or proposals.shape[2] != 3:
        raise ValueError(f"score_vocabulary: proposals must be (K, T, 3), got {proposals.shape}")
    from tqdm import tqdm

    tokens = list(tokens)
    with tqdm(total=len(tokens), desc="vocabulary scores", unit="token", disable=not progress) as bar:
        if workers <= 1:
            results = []
            for token in tokens:
                results.append(_score_scene(cache, token, proposals, metric))
                bar.update()
        else:
            with ProcessPoolExecutor(workers, mp_context=pool_context(), initializer=_init_worker,
                                     initargs=(cache, proposals, metric)) as pool:
                results = []
                for result in pool.map(_score_in_worker, tokens, chunksize=8):
                    results.append(result)
                    bar.update()
    scored = [(t, r) for t, r in zip(tokens, results) if not isinstance(r, str)]
    failed = {t: r for t, r in zip(tokens, results) if isinstance(r, str)}
    m = len(VOCABULARY_COLUMNS[metric])
    scores = np.stack([r for _, r in scored]) if scored else np.zeros((0, len(proposals), m), np.float32)
    return VocabularyScores(metric, [t for t, _ in scored], scores, failed)
