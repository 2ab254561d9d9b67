"""A trajectory vocabulary: k-means over the training split's ground-truth trajectories.

The planner's modes start from these anchors and regress offsets from them (as DiffusionDrive's and Hydra-MDP's
vocabularies), so the winner-take-all label of a scene is the anchor nearest its ground truth, fixed from the first
step and the same in every cascade layer, instead of whichever freshly initialised mode happens to lie nearest.
The fit is deterministic for a seed and the anchors travel with the checkpoint (a persistent buffer of the planner).
"""

from __future__ import annotations

import numpy as np


def anchor_distances(anchors: np.ndarray, trajectories: np.ndarray) -> np.ndarray:
    """(N, K) mean xy distance over the poses between each trajectory (N, T, >=2) and each anchor (K, T, >=2)."""
    diff = trajectories[:, None, :, :2] - anchors[None, :, :, :2]
    return np.sqrt((diff ** 2).sum(-1)).mean(-1)


def _kmeans_plus_plus(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each next centre drawn with probability proportional to its squared distance."""
    centres = [points[rng.integers(len(points))]]
    closest = ((points - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        total = closest.sum()
        index = int(rng.choice(len(points), p=closest / total)) if total > 0 else int(rng.integers(len(points)))
        centres.append(points[index])
        closest = np.minimum(closest, ((points - points[index]) ** 2).sum(1))
    return np.stack(centres)


def fit_anchors(trajectories: np.ndarray, k: int, seed: int, iterations: int = 100) -> np.ndarray:
    """K anchors (K, T, 3) from N ground-truth trajectories (N, T, 3) (ego-local x, y, heading).

    Lloyd iterations on the flattened xy from a seeded k-means++ start; a cluster that empties is re-seeded at the
    point farthest from its centre. An anchor's heading is the circular mean of its members'. Anchors are returned
    sorted by their final pose (x, then y), so that their order, too, depends only on the data and the seed.
    """
    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.ndim != 3 or trajectories.shape[2] < 3:
        raise ValueError(f"fit_anchors: trajectories must be (N, T, 3), got {trajectories.shape}")
    n, t = trajectories.shape[:2]
    if not 1 <= k <= n:
        raise ValueError(f"fit_anchors: cannot fit {k} anchors to {n} trajectories")
    if not np.isfinite(trajectories).all():
        raise ValueError("fit_anchors: trajectories contain NaN or inf")
    points = trajectories[..., :2].reshape(n, 2 * t)
    rng = np.random.default_rng(seed)
    centres = _kmeans_plus_plus(points, k, rng)
    labels = np.full(n, -1)
    for _ in range(iterations):
        squared = ((points[:, None] - centres[None]) ** 2).sum(-1)
        new_labels = squared.argmin(1)
        for cluster in range(k):
            if not (new_labels == cluster).any():  # re-seed an empty cluster at the worst-served point
                worst = int(squared[np.arange(n), new_labels].argmax())
                new_labels[worst] = cluster
                squared[worst] = 0.0
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
        centres = np.stack([points[labels == cluster].mean(0) for cluster in range(k)])
    heading = trajectories[..., 2]
    anchors = np.zeros((k, t, 3))
    for cluster in range(k):
        members = labels == cluster
        anchors[cluster, :, :2] = centres[cluster].reshape(t, 2)
        anchors[cluster, :, 2] = np.arctan2(np.sin(heading[members]).mean(0), np.cos(heading[members]).mean(0))
    order = np.lexsort((anchors[:, -1, 1], anchors[:, -1, 0]))
    return anchors[order].astype(np.float32)
