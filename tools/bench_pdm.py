"""Benchmark the PDM evaluator: scoring throughput per core, many proposals of one scene, metric-cache build rate.

  python tools/bench_pdm.py                       # v1.1 and v2 on tests/data/scenarios + the default dataset
  python tools/bench_pdm.py metric=v2 repeats=9 proposals=1000
  python tools/bench_pdm.py build_scenes=0        # skip the metric-cache build measurement
  python tools/bench_pdm.py clock=wall            # wall-clock instead of this process's CPU time

Figures (medians over `repeats`, one process = one core: BLAS/OpenMP pools are limited to 1 thread, and the
default clock is the process CPU time, which a machine shared with other jobs distorts far less than wall time):
  1. scoring one trajectory from a built cache: per scene, load its .npz entry and score the scenario's candidate
     with its cached reference (simulation + scoring of agent and reference, as NAVSIM's 2-proposal batch);
     also the scoring part alone, and PDM-Closed planning where a scenario has no reference.
  2. `proposals` proposals of one scene in one batched call.
  3. metric-cache build rate (scene -> PDMWorld incl. PDM-Closed -> file) on `build_scenes` scenes of `split`.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy is imported
    os.environ.setdefault(_var, "1")

import statistics  # noqa: E402

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from demo_cli import run_command
from navsim_io.config import ConfigError, parse_tool_args  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULTS = {
    "scenarios": str(REPO / "tests" / "data" / "scenarios"),
    "metric": "both",  # v1.1 | v2 | both
    "clock": "process",  # process (CPU time of this process) | wall
    "repeats": 5,
    "proposals": 1000,
    "build_scenes": 20,
    "split": "navtest",
    "data_root": None,
    "maps_root": None,
    "splits_dir": None,
    "seed": 0,
}


# The official NAVSIM devkit on the synthetic navtest, one thread (ms per scene; measured next to ours by a user with
# navsim v1.1 / v2.2 and nuplan-devkit 1.2), and our targets: at least 10x faster.
OFFICIAL_MS = {"v1.1": {"score": (30.0, 42.0), "pdm_closed": (85.0, 85.0), "metric_cache": (390.0, 390.0)},
               "v2": {"score": (81.0, 102.0), "pdm_closed": (85.0, 85.0), "metric_cache": (390.0, 390.0)}}
TARGET_MS = {"v1.1": {"score": 2.5, "pdm_closed": 8.5}, "v2": {"score": 6.0, "pdm_closed": 8.5}}
CLOCKS = {"process": time.process_time, "wall": time.perf_counter}
clock = time.process_time


def _median_ms(samples: list[float]) -> float:
    return 1e3 * statistics.median(samples)


def bench_scoring(scenario_dir: Path, metric: str, repeats: int) -> dict:
    """Per-scene medians (ms) of load+score, score only, and PDM-Closed for scenes without a reference."""
    from navsim_io.pdm.metric_cache import MetricCache, save_world
    from navsim_io.pdm.scenario import load_scenario
    from navsim_io.pdm.scorer import score_proposals

    scenarios = [load_scenario(p, metric) for p in sorted(scenario_dir.glob("*.json"))]
    with_ref = [s for s in scenarios if s.world.reference_poses is not None]
    without_ref = [s for s in scenarios if s.world.reference_poses is None]
    out = {"scenes": len(with_ref)}
    with tempfile.TemporaryDirectory() as tmp:
        cache = MetricCache(tmp)
        for s in with_ref:
            save_world(cache.path_for("bench", s.world.token), s.world, "bench", metric)
        cache.refresh()
        for s in with_ref:  # warm-up: imports, scipy/shapely first-call costs
            score_proposals(cache.load(s.world.token), s.candidate[None], metric, s.candidate_interval_s)
        total, scoring, loading = [], [], []
        for _ in range(repeats):
            for s in with_ref:
                t0 = clock()
                world = cache.load(s.world.token)
                t1 = clock()
                score_proposals(world, s.candidate[None], metric, s.candidate_interval_s)
                t2 = clock()
                loading.append(t1 - t0)
                scoring.append(t2 - t1)
                total.append(t2 - t0)
    out.update(load_and_score_ms=_median_ms(total), score_ms=_median_ms(scoring), load_ms=_median_ms(loading))
    out["scenes_per_s_per_core"] = 1e3 / out["load_and_score_ms"]
    planning = []
    try:
        from navsim_io.pdm.closed_planner import plan
    except ImportError as exc:
        out["pdm_closed"] = f"unavailable ({exc})"
        return out
    for s in without_ref:  # warm-up: the scene context (drivable map, observation) is built once per world
        plan(s.world, metric)
    for _ in range(repeats):
        for s in without_ref:
            t0 = clock()
            plan(s.world, metric)
            planning.append(clock() - t0)
    out["pdm_closed_ms"] = _median_ms(planning) if planning else float("nan")
    out["pdm_closed_scenes"] = len(without_ref)
    return out


def bench_proposals(scenario_dir: Path, metric: str, repeats: int, count: int, seed: int) -> dict:
    """Median seconds to score `count` proposals of one scene (candidate + smooth lateral/speed perturbations)."""
    from navsim_io.pdm.scenario import load_scenario
    from navsim_io.pdm.scorer import score_proposals

    scenario = next(s for s in (load_scenario(p, metric) for p in sorted(scenario_dir.glob("*.json")))
                    if s.world.reference_poses is not None)
    rng = np.random.default_rng(seed)
    n = len(scenario.candidate)
    ramp = np.linspace(1.0 / n, 1.0, n)
    proposals = np.repeat(scenario.candidate[None], count, axis=0)
    proposals[:, :, 0] *= rng.uniform(0.5, 1.5, (count, 1))
    proposals[:, :, 1] += rng.uniform(-3.0, 3.0, (count, 1)) * ramp
    proposals[:, :, 2] += rng.uniform(-0.3, 0.3, (count, 1)) * ramp
    score_proposals(scenario.world, proposals[:2], metric, scenario.candidate_interval_s)  # warm-up
    times = []
    for _ in range(repeats):
        scenario.world.cache.clear()  # every repeat starts from a freshly loaded world
        t0 = clock()
        rows = score_proposals(scenario.world, proposals, metric, scenario.candidate_interval_s)
        times.append(clock() - t0)
    assert len(rows) == count
    return {"scene": scenario.path.name, "proposals": count, "seconds": statistics.median(times),
            "ms_per_proposal": 1e3 * statistics.median(times) / count}


def bench_build(cfg: dict, metric: str) -> dict:
    """Scenes per second of the metric-cache build (one worker) on the first `build_scenes` scenes of the split."""
    from dataclasses import replace

    from navsim_io.dataset import LoaderSpec, ensure_synthetic_dataset
    from navsim_io.paths import DatasetPaths
    from navsim_io.pdm.cache_builder import build_metric_cache
    from navsim_io.pdm.metric_cache import MetricCache
    from navsim_io.splits import read_split

    paths = DatasetPaths.resolve(cfg["split"], data_root=cfg["data_root"], maps_root=cfg["maps_root"],
                                 splits_dir=cfg["splits_dir"])
    if paths.uses_default_data:
        ensure_synthetic_dataset(paths.data_root)
    data_split, scene_filter = read_split(paths.splits_dir, cfg["split"])
    spec = LoaderSpec.of(paths.for_split(data_split), replace(scene_filter, max_scenes=int(cfg["build_scenes"])))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = clock()
        report = build_metric_cache(spec, MetricCache(tmp, metric=metric), workers=1, progress=False)
        seconds = clock() - t0
    return {"data_root": str(paths.data_root), "built": report.built, "failed": len(report.failed),
            "seconds": seconds, "scenes_per_s": report.built / seconds if seconds else 0.0,
            "first_failure": next(iter(report.failed.values()), None)}


def _versus(metric: str, what: str, ours_ms: float) -> str:
    """'official 30-42 ms (13-18x), target <= 2.5 ms: met' for one figure."""
    low, high = OFFICIAL_MS[metric][what]
    official = f"{low:.0f} ms" if low == high else f"{low:.0f}-{high:.0f} ms"
    speedup = f"{low / ours_ms:.1f}x" if low == high else f"{low / ours_ms:.1f}-{high / ours_ms:.1f}x"
    target = TARGET_MS[metric][what]
    return (f"official {official} ({speedup} faster), target <= {target} ms: "
            + ("met" if ours_ms <= target else "NOT met"))


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: run(argv), on_interrupt="rerun the same command")


def run(argv: list[str] | None) -> int:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__)
    global clock
    if cfg["clock"] not in CLOCKS or cfg["metric"] not in ("v1.1", "v2", "both"):
        raise ConfigError(f"clock must be one of {sorted(CLOCKS)} and metric v1.1, v2 or both")
    clock = CLOCKS[cfg["clock"]]
    metrics = ("v1.1", "v2") if cfg["metric"] == "both" else (cfg["metric"],)
    for metric in metrics:
        bench_metric(cfg, metric)
    return 0


def bench_metric(cfg: dict, metric: str) -> None:
    scenario_dir, repeats = Path(cfg["scenarios"]), int(cfg["repeats"])
    print(f"metric={metric} repeats={repeats} clock={cfg['clock']} (medians; one process = one core)")
    s = bench_scoring(scenario_dir, metric, repeats)
    print(f"[1] scoring one trajectory from a built cache, {s['scenes']} scenes: {s['load_and_score_ms']:.2f} ms/scene "
          f"(load {s['load_ms']:.2f} + score {s['score_ms']:.2f}) = {s['scenes_per_s_per_core']:.0f} scenes/s/core; "
          + _versus(metric, "score", s["load_and_score_ms"]))
    if "pdm_closed_ms" in s:
        print(f"    PDM-Closed planning ({s['pdm_closed_scenes']} scenes without reference): "
              f"{s['pdm_closed_ms']:.2f} ms/scene; " + _versus(metric, "pdm_closed", s["pdm_closed_ms"]))
    else:
        print(f"    PDM-Closed planning: {s['pdm_closed']}")
    p = bench_proposals(scenario_dir, metric, repeats, int(cfg["proposals"]), int(cfg["seed"]))
    print(f"[2] {p['proposals']} proposals of {p['scene']}: {p['seconds']:.3f} s ({p['ms_per_proposal']:.3f} ms each)")
    if int(cfg["build_scenes"]) > 0:
        try:
            b = bench_build(cfg, metric)
            print(f"[3] metric-cache build on {b['data_root']}: {b['built']} scenes in {b['seconds']:.2f} s = "
                  f"{b['scenes_per_s']:.1f} scenes/s/core ({b['failed']} failed"
                  + (f"; first: {b['first_failure']})" if b["failed"] else ")")
                  + (f"; {1e3 / b['scenes_per_s']:.0f} ms/scene vs official "
                     f"{OFFICIAL_MS[metric]['metric_cache'][0]:.0f} ms" if b["scenes_per_s"] else ""))
        except Exception as exc:
            print(f"[3] metric-cache build: not measured ({type(exc).__name__}: {exc})")


if __name__ == "__main__":
    raise SystemExit(main())
