"""Draw an agent's plans on the front cameras and in BEV, for chosen tokens or the best/worst of an evaluation.

  python tools/render_plans.py checkpoint=exp/demo_e2e_cpu/checkpoints/best.pt \
      scores=exp/demo_e2e_cpu/eval/demo_e2e/pdm_score.csv count=4
  python tools/render_plans.py checkpoint=exp/x/checkpoints/last.pt tokens=[tok1,tok2] out=exp/x/renders_manual
  python tools/render_plans.py agent=constant_velocity scores=exp/demo_e2e_cpu/eval/constant_velocity/pdm_score.csv

Each token gives one PNG: the L0|F0|R0 stitch the model sees and CAM_F0 with the predicted trajectory projected
onto the ground (all modes of a multi-modal planner faded orange, the chosen plan bold red, the ground truth green),
and a BEV plot with map polygons, lanes, boxes and the same trajectories. `report.png` tiles them, captioned with
the token's PDM score and sub-scores when `scores=` is given. With neither `tokens=` nor `scores=`, the first
`count` tokens of the split are drawn.
"""

from __future__ import annotations

from pathlib import Path

from demo_cli import run_command
from e2e.render import render_report, select_best_worst
from e2e.agents import agent_from_checkpoint
from navsim_io.agents_basic import build_agent as build_basic_agent
from navsim_io.config import ConfigError, dump_config, parse_tool_args
from navsim_io.dataset import merged_sensor_config, open_split, resolve_paths
from navsim_io.pdm.score_csv import read_score_csv
from navsim_io.scene import SensorConfig
from navsim_io.splits import read_split

DEFAULTS = {
    "checkpoint": None,  # a trained agent (checkpoints/*.pt written by tools/train_e2e.py)
    "agent": None,  # or a non-learned agent by name: constant_velocity | human | pdm_closed
    "split": "navtest",
    "tokens": None,  # explicit token list
    "scores": None,  # a pdm_score.csv: render its `count` best and `count` worst tokens, captioned with scores
    "metric": "v1.1",  # metric of the scores CSV
    "count": 4,
    "out": None,  # default <exp_root>/renders/<agent name>
    "map": True,  # draw map polygons in the BEV (needs the maps)
    "stitch_width": 1024,
    "columns": 2,
    "data_root": None,
    "maps_root": None,
    "exp_root": None,
    "splits_dir": None,
    "max_scenes": None,
}


def _agent(cfg: dict):
    if (cfg["checkpoint"] is None) == (cfg["agent"] is None):
        raise ConfigError("give exactly one of checkpoint=<trained agent .pt> or agent=<name>")
    return agent_from_checkpoint(cfg["checkpoint"]) if cfg["checkpoint"] else build_basic_agent(cfg["agent"])


def _sensor_config(agent, current: int) -> SensorConfig:
    """The agent's sensors plus the three front cameras of the current frame (what the panels show)."""
    front = SensorConfig(cam_f0=[current], cam_l0=[current], cam_l1=False, cam_l2=False, cam_r0=[current],
                         cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=False)
    return merged_sensor_config([agent.get_sensor_config(), front])


def _selection(cfg: dict, loader) -> list[tuple[str, str, dict | None]]:
    rows = {}
    if cfg["scores"]:
        scored, _ = read_score_csv(cfg["scores"], cfg["metric"])
        rows = {r["token"]: r for r in scored}
    if cfg["tokens"]:
        tokens = cfg["tokens"] if isinstance(cfg["tokens"], list) else [cfg["tokens"]]
        unknown = [t for t in tokens if t not in set(loader.tokens)]
        if unknown:
            raise ConfigError(f"tokens not in split '{cfg['split']}': {unknown}")
        return [("token", str(t), rows.get(str(t))) for t in tokens]
    if rows:
        best, worst = select_best_worst(rows.values(), int(cfg["count"]))
        missing = [r["token"] for r in best + worst if r["token"] not in set(loader.tokens)]
        if missing:
            raise ConfigError(f"{cfg['scores']}: tokens {missing[:3]} are not in split '{cfg['split']}' "
                              f"(wrong split= or data_root=?)")
        return [("best", r["token"], r) for r in best] + [("worst", r["token"], r) for r in worst]
    return [("token", t, None) for t in loader.tokens[: int(cfg["count"])]]


def run(cfg: dict) -> int:
    agent = _agent(cfg)
    agent.initialize()
    paths = resolve_paths(cfg)
    _, scene_filter = read_split(paths.splits_dir, cfg["split"])
    _, loader = open_split(cfg, paths, _sensor_config(agent, scene_filter.num_history_frames - 1))
    selection = _selection(cfg, loader)
    out = Path(cfg["out"] or paths.exp_root / "renders" / agent.name())
    report = render_report(agent, loader, selection, out, columns=int(cfg["columns"]),
                           stitch_width=int(cfg["stitch_width"]), with_map=bool(cfg["map"]))
    print(f"{len(selection)} panels -> {out} (report: {report})")
    return 0


def parse_and_run(argv: list[str] | None) -> int:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__)
    print("resolved config:\n" + dump_config(cfg), flush=True)
    return run(cfg)


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: parse_and_run(argv), on_interrupt="rerun the same command")


if __name__ == "__main__":
    raise SystemExit(main())
