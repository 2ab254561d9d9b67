"""NAVSIM-style navtest selection with the PDM score: drop scenes a constant-velocity planner already solves.

NAVSIM's test split leaves out scenes where the ego barely moves and scenes that driving straight on at the
current speed handles; here the second test is the real thing, PDMS v1.1 of `ConstantVelocityAgent` scored by
`navsim_io.pdm` on the written logs and maps (so the filter sees exactly what the evaluator will see).
"""

from __future__ import annotations

from pathlib import Path

from navsim_io.agents_basic import ConstantVelocityAgent
from navsim_io.parallel import pool_context
from navsim_io.paths import logs_dir, sensor_blobs_dir
from navsim_io.pdm.world_builder import build_world
from navsim_io.pdm.scorer import score_proposals
from navsim_io.scene import SceneFilter, SceneLoader

CV_SOLVED_PDMS = 0.8  # constant velocity at or above this PDMS = "already solved"


def _log_scores(args: tuple[str, str, str, list[str], int, int]) -> dict[str, float | None]:
    """CV PDMS of the given tokens of one log (None when the scene cannot be scored)."""
    root, split, log_name, tokens, num_history, num_future = args
    root = Path(root)
    scene_filter = SceneFilter(num_history_frames=num_history, num_future_frames=num_future, frame_interval=1,
                               log_names=[log_name], tokens=tokens)
    loader = SceneLoader(logs_dir(root, split), sensor_blobs_dir(root, split), scene_filter,
                         maps_root=root / "maps")
    agent = ConstantVelocityAgent()
    out: dict[str, float | None] = {}
    for token in tokens:
        try:
            scene = loader.get_scene_from_token(token)
            world = build_world(scene)
            plan = agent.compute_trajectory(loader.get_agent_input_from_token(token)).poses
            out[token] = float(score_proposals(world, plan[None])[0]["score"])
        except (ValueError, KeyError) as exc:  # unscorable scene: keep it, the evaluator will report it
            print(f"[synthetic] navtest filter: token {token} of {log_name} not scored ({exc})")
            out[token] = None
    return out


def constant_velocity_scores(root, split: str, tokens_per_log: dict[str, list[str]], num_history: int,
                             num_future: int, workers: int = 1) -> dict[str, float | None]:
    """token -> constant-velocity PDMS (v1.1) for the listed scenes, logs scored in parallel."""
    jobs = [(str(root), split, log, toks, num_history, num_future) for log, toks in sorted(tokens_per_log.items())]
    scores: dict[str, float | None] = {}
    if workers <= 1:
        results = map(_log_scores, jobs)
    else:
        ctx = pool_context(inherit=True)
        with ctx.Pool(workers) as pool:
            results = pool.map(_log_scores, jobs)
    for part in results:
        scores.update(part)
    return scores
