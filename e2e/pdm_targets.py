"""PDM sub-score targets of the planner's scoring heads, from the project's own scorer, two ways:

- the anchors' scores (`load_or_score`, `WithAnchorScores`): fixed, so scored once per training scene, stored next
  to the feature cache (keyed by the anchors, the metric, the metric cache's dataset and sources and the scorer's
  version, so a change of any of them rescores), and attached to each sample's targets as ``anchor_scores`` (K, M);
- the predicted modes' scores (`WithSceneIndex`, `ModeScorer`): what the planner would actually drive, scored at
  every training step (a scene's K modes of every cascade layer in one batched call, ~6 ms), so the heads learn
  the scores of exactly the trajectories they choose between.
"""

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
from navsim_io.pdm.vocabulary import VOCABULARY_COLUMNS, VocabularyScores, proposal_scores, score_vocabulary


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


class WithSceneIndex(torch.utils.data.Dataset):
    """A (features, targets) dataset restricted to the samples whose scene is in `cache`, each sample's targets
    completed with ``scene_index`` (int64), its row in `tokens` (what `ModeScorer` looks the scene up by)."""

    def __init__(self, dataset, indices: Sequence[int], tokens: Sequence[str], cache: MetricCache):
        self._dataset = dataset
        self._samples = [i for i in indices if tokens[i] in cache]
        self.dropped = [tokens[i] for i in indices if tokens[i] not in cache]

    def __len__(self) -> int:
        return len(self._samples)

    def __getitem__(self, index: int):
        sample = self._samples[index]
        features, targets = self._dataset[sample]
        return features, {**targets, "scene_index": torch.tensor(sample, dtype=torch.int64)}


class ModeScorer:
    """`(scene_index (B,), trajectories (L, B, K, T, 3)) -> (L, B, K, M)` PDM sub-scores of the metric's
    columns (VOCABULARY_COLUMNS, the score last) of every mode, each scene's L x K proposals in one batched call.
    Worlds are loaded from `cache` on first use and kept (with their scene contexts) for the next epochs."""

    def __init__(self, cache: MetricCache, tokens: Sequence[str], metric: str):
        self._cache, self._tokens, self._metric = cache, list(tokens), metric
        self._columns = VOCABULARY_COLUMNS[metric]
        self._worlds: dict[int, object] = {}

    def _world(self, index: int):
        if index not in self._worlds:
            self._worlds[index] = self._cache.load(self._tokens[index])
        return self._worlds[index]

    def __call__(self, scene_index: torch.Tensor, trajectories: torch.Tensor) -> torch.Tensor:
        layers, batch, modes = trajectories.shape[:3]
        poses = trajectories.detach().float().cpu().numpy().astype(np.float64)
        out = np.empty((layers, batch, modes, len(self._columns)), dtype=np.float32)
        for b, index in enumerate(scene_index.tolist()):
            try:
                scores = proposal_scores(self._world(index), poses[:, b].reshape(layers * modes, *poses.shape[3:]),
                                         self._metric)
            except ValueError as exc:
                raise ValueError(f"token {self._tokens[index]}: the planner's modes could not be scored as PDM "
                                 f"targets: {exc}") from exc
            out[:, b] = scores.reshape(layers, modes, -1)
        return torch.from_numpy(out).to(trajectories.device)
