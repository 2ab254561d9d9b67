"""The anchors' PDM sub-scores as training targets: scored once per training scene with the project's scorer,
stored next to the feature cache (keyed by the anchors, the metric, the metric cache's dataset and sources and
the scorer's version, so a change of any of them rescores), and attached to each sample's targets as
``anchor_scores`` (K, M)."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from navsim_io.fileio import atomic_write_bytes
from navsim_io.pdm.metric_cache import MetricCache, cache_version
from navsim_io.pdm.vocabulary import VOCABULARY_COLUMNS, VocabularyScores, score_vocabulary


def training_trajectories(dataset, indices: Sequence[int]) -> np.ndarray:
    """(N, T, 3) ground-truth ``trajectory`` targets of the samples at `indices` (what the anchors are fitted to)."""
    return np.stack([dataset[i][1]["trajectory"].numpy() for i in indices])


def scores_path(directory: Path, anchors: np.ndarray, metric: str, cache: MetricCache, tokens: Sequence[str]) -> Path:
    """The file of these anchors' scores on these tokens of this metric cache."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(anchors, dtype=np.float32).tobytes())
    digest.update(json.dumps({"metric": metric, "dataset": cache.dataset, "sources": cache.sources_digest(),
                              "scorer": cache_version(), "tokens": list(tokens)}, sort_keys=True).encode())
    return Path(directory) / f"anchor_scores_{metric}_{digest.hexdigest()[:16]}.npz"


def load_or_score(directory: Path, cache: MetricCache, tokens: Sequence[str], anchors: np.ndarray, metric: str,
                  workers: int = 1, progress: bool = False) -> VocabularyScores:
    """The anchors' scores on `tokens`: read from `directory` when this exact set was scored before, else scored
    (in `workers` processes) and written atomically."""
    path = scores_path(directory, anchors, metric, cache, tokens)
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            failed = json.loads(str(data["failed"]))
            return VocabularyScores(metric, [str(t) for t in data["tokens"]], data["scores"], failed)
    result = score_vocabulary(cache, tokens, anchors, metric, workers=workers, progress=progress)
    buffer = io.BytesIO()
    np.savez(buffer, tokens=np.array(result.tokens, dtype=str), scores=result.scores,
             failed=np.array(json.dumps(result.failed)), columns=np.array(VOCABULARY_COLUMNS[metric]))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buffer.getvalue())
    return result


class WithAnchorScores(torch.utils.data.Dataset):
    """A (features, targets) dataset restricted to the samples whose scene has anchor scores, each sample's
    targets completed with ``anchor_scores`` (K, M) float32."""

    def __init__(self, dataset, indices: Sequence[int], tokens: Sequence[str], scores: VocabularyScores):
        row = {token: i for i, token in enumerate(scores.tokens)}
        kept = [(i, row[tokens[i]]) for i in indices if tokens[i] in row]
        self._dataset, self._samples, self._scores = dataset, kept, torch.from_numpy(np.asarray(scores.scores))
        self.dropped = [tokens[i] for i in indices if tokens[i] not in row]

    def __len__(self) -> int:
        return len(self._samples)

    def __getitem__(self, index: int):
        sample, row = self._samples[index]
        features, targets = self._dataset[sample]
        return features, {**targets, "anchor_scores": self._scores[row]}
