"""The PDM score of a model on a validation split during training (the `epoch_metrics` hook of `fit`).

Choices (epochs, loss weights, sizes, the checkpoint) are made on validation, never on navtest, and the loss is a
poor proxy for how a planner drives: this scores the model's trajectories on the validation scenes with the same
scorer as the evaluation, from the feature cache (the builders the evaluation runs) and the split's metric cache.
"""

from __future__ import annotations

import numpy as np
import torch

from e2e.data import predict_batches
from navsim_io.pdm.metric_cache import MetricCache
from navsim_io.pdm.rows import metric_columns
from navsim_io.pdm.scorer import score_proposals


class ValidationPDMScore:
    """Callable `(agent, epoch) -> {"val_pdms": mean score x 100, "val_<column>": mean sub-score x 100}` over the
    (features, targets) `dataset` whose tokens are `tokens`; scenes missing from the metric cache are skipped and
    counted in `val_pdms_scenes`."""

    def __init__(self, dataset, tokens: list[str], cache: MetricCache, metric: str, batch_size: int = 16):
        self._dataset, self._tokens, self._metric, self._batch_size = dataset, list(tokens), metric, batch_size
        self._worlds = {t: cache.load(t) for t in self._tokens if t in cache}

    def trajectories(self, agent) -> np.ndarray:
        """(N, T, 3) planned trajectory of every validation scene, in dataset order."""
        return np.concatenate([out["trajectory"].float().cpu().numpy()
                               for out, _ in predict_batches(agent, self._dataset, self._batch_size)])

    def __call__(self, agent, epoch: int) -> dict[str, float]:
        rows = [score_proposals(self._worlds[token], trajectory[None].astype(np.float64), self._metric)[0]
                for token, trajectory in zip(self._tokens, self.trajectories(agent)) if token in self._worlds]
        result = {"val_pdms": 100.0 * float(np.mean([r["score"] for r in rows])) if rows else float("nan"),
                  "val_pdms_scenes": float(len(rows))}
        for column in metric_columns(self._metric):
            if column == "score":
                continue
            values = [r[column] for r in rows if r.get(column) is not None]
            if values:
                result[f"val_{column}"] = 100.0 * float(np.mean(values))
        return result
