"""How well a multi-mode planner picks among its own modes (tools/diagnose_modes.py).

A multi-mode planner scores well only if two things hold: one of its modes drives well (the oracle: the best mode
of each scene by the real PDM score) and the selection finds it. Every mode of every scene is scored with the
project's scorer; the report sets the selected mode against the oracle, the modes' mean and two selection rules
that know nothing of the scene (the mode that travels least in the horizon; the medoid, nearest on average to the
other modes), says which sub-score fails in the selected mode where the oracle is better (points lost per cause),
and, for PDM-aware heads, how well each predicted sub-score correlates with the real one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from e2e.data import predict_batches
from navsim_io.pdm.rows import metric_columns
from navsim_io.pdm.scorer import score_proposals

# the multiplicative sub-scores, in the order a failed selected mode is blamed on them
GATES = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance")
SOFT_FAILURES = ("time_to_collision_within_bound",)  # a weighted term that is 0 or 1


def collect_modes(agent, dataset, batch_size: int = 16) -> dict[str, np.ndarray]:
    """Every scene's modes (N, K, T, 3), the selected mode's index (N,) and, for PDM-aware heads, the predicted
    sub-score probabilities (N, K, M) of the last cascade layer (``predicted``, in the planner's column order)."""
    out: dict[str, list] = {"modes": [], "selected": [], "predicted": []}
    for result, _ in predict_batches(agent, dataset, batch_size):
        if "mode_trajectories" not in result:
            raise ValueError(f"agent {agent.name()} plans one trajectory: mode diagnostics need a multi-mode "
                             "planner (outputs 'mode_trajectories')")
        out["modes"].append(result["mode_trajectories"].float().cpu().numpy())
        scores = result.get("selection_scores", result.get("mode_scores"))
        out["selected"].append(scores.argmax(dim=1).cpu().numpy())
        if "layer_pdm_logits" in result:
            out["predicted"].append(result["layer_pdm_logits"][-1].float().sigmoid().cpu().numpy())
    return {k: np.concatenate(v) for k, v in out.items() if v}


def score_modes(worlds: Mapping, tokens: Sequence[str], modes: np.ndarray,
                metric: str) -> tuple[dict[str, np.ndarray], list[int], dict[str, str]]:
    """Each sub-score and the score of every mode (columns -> (n, K)) for the scenes that could be scored, their
    indices into ``tokens``, and {token: reason} for those that could not (not in the metric cache, scorer error)."""
    rows, kept, failed = [], [], {}
    for i, token in enumerate(tokens):
        if token not in worlds:
            failed[token] = "not in the metric cache"
            continue
        try:
            rows.append(score_proposals(worlds[token], modes[i].astype(np.float64), metric))
        except ValueError as exc:
            failed[token] = str(exc)
            continue
        kept.append(i)
    if not rows:
        return {}, kept, failed
    columns = [c for c in metric_columns(metric) if rows[0][0].get(c) is not None]
    return {c: np.array([[r[c] for r in scene] for scene in rows], dtype=np.float64) for c in columns}, kept, failed


def no_skill_choices(modes: np.ndarray) -> dict[str, np.ndarray]:
    """(N,) mode indices of the rules that know nothing of the scene: 'shortest' (least distance travelled at the
    last pose) and 'medoid' (smallest mean xy distance to the other modes)."""
    travelled = np.linalg.norm(modes[:, :, -1, :2], axis=-1)
    spread = np.linalg.norm(modes[:, :, None, :, :2] - modes[:, None, :, :, :2], axis=-1).mean(axis=(2, 3))
    return {"shortest": travelled.argmin(axis=1), "medoid": spread.argmin(axis=1)}


def mode_report(scores: Mapping[str, np.ndarray], selected: np.ndarray, modes: np.ndarray,
                predicted: Mapping[str, np.ndarray] | None = None) -> dict:
    """The report (see the module docstring) from per-mode real scores (columns -> (N, K)), the selected indices
    (N,), the modes (N, K, T, 3) and optionally the predicted sub-scores (columns -> (N, K))."""
    total = scores["score"]
    n = np.arange(len(total))
    oracle = total.argmax(axis=1)
    sub = [c for c in scores if c != "score"]
    report: dict = {"scenes": int(len(total)), "modes": int(total.shape[1]),
                    "score": {"selected": total[n, selected].mean(), "oracle": total[n, oracle].mean(),
                              "mode mean": total.mean()},
                    "sub_scores": {c: {"selected": scores[c][n, selected].mean(), "oracle": scores[c][n, oracle].mean(),
                                       "mode mean": scores[c].mean()} for c in sub}}
    report["no_skill"] = {name: total[n, idx].mean() for name, idx in no_skill_choices(modes).items()}
    lost = total[n, oracle] - total[n, selected]
    causes, open_ = {}, lost > 0
    for column in (*GATES, *SOFT_FAILURES):
        if column in scores:
            failing = open_ & (scores[column][n, selected] < 1.0)
            causes[column] = {"scenes": int(failing.sum()), "points": 100.0 * lost[failing].sum() / len(total)}
            open_ &= ~failing
    causes["progress and the rest"] = {"scenes": int(open_.sum()), "points": 100.0 * lost[open_].sum() / len(total)}
    report["lost_to_oracle"] = causes
    if predicted:
        report["head_correlation"] = {c: _correlation(predicted[c], scores[c]) for c in predicted if c in scores}
    return report


def _correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    a, b = np.ravel(a), np.ravel(b)
    if a.std() == 0 or b.std() == 0:
        return None  # constant: no correlation defined
    return float(np.corrcoef(a, b)[0, 1])


def format_mode_report(report: dict) -> str:
    """The report as the text the tool prints (scores x 100)."""
    s = report["score"]
    lines = [f"{report['scenes']} scenes x {report['modes']} modes: selected {100 * s['selected']:.1f}, oracle "
             f"(best mode) {100 * s['oracle']:.1f}, mean over modes {100 * s['mode mean']:.1f}",
             "rules that do not look at the scene: " + ", ".join(f"{k} {100 * v:.1f}"
                                                                for k, v in report["no_skill"].items()),
             f"{'sub-score':34s} {'selected':>9s} {'best mode':>9s} {'mode mean':>9s}"]
    lines += [f"{c:34s} {100 * v['selected']:9.1f} {100 * v['oracle']:9.1f} {100 * v['mode mean']:9.1f}"
              for c, v in report["sub_scores"].items()]
    lines.append("points lost to the oracle, by the first failing sub-score of the selected mode:")
    lines += [f"  {c:34s} {v['scenes']:4d} scenes {v['points']:6.1f} points"
              for c, v in report["lost_to_oracle"].items()]
    if "head_correlation" in report:
        lines.append("predicted vs real sub-score, correlation over all modes: " + ", ".join(
            f"{c} {'n/a' if v is None else f'{v:.2f}'}" for c, v in report["head_correlation"].items()))
    return "\n".join(lines)
