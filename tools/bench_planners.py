"""The honest comparison of planners: the main job once per training seed, then mean ± std over the seeds of every
agent's PDM score and sub-scores on the validation and the test split, and the paired per-token difference of the
trained agent to the matched TransFuser with a bootstrap 95 % interval.

  python tools/bench_planners.py                          # seeds 0,1,2 of the embedded default (~30 min per seed)
  python tools/bench_planners.py seeds=0,1 train.epochs=2 eval.max_scenes=50     # a quick look
  python tools/bench_planners.py name=ablation_no_mamba agent.planner.temporal_mixer=attention

Every other key=value is a main-job key (tools/train_e2e.py --help), applied to every seed; seed s runs as
<name>_seed<s> under exp_root, so a rerun reuses finished seeds and resumes an interrupted one. The report goes to
<exp_root>/<name>_protocol/{protocol.txt, protocol.json}. Choices are made on the validation rows; the test rows
are for reporting.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from demo_cli import run_command
from e2e.experiment import experiment_root, safe_experiment_name
from e2e.job import job_config, run_job
from navsim_io.comparison import compare_score_files, comparison_table, report_payload
from navsim_io.config import ConfigError, dump_config
from navsim_io.fileio import atomic_write_bytes

PROTOCOL_KEYS = {"seeds": "0,1,2", "reference": "transfuser", "resamples": 10000, "bootstrap_seed": 0}


def _split_options(argv: list[str]) -> tuple[dict, list[str]]:
    """The protocol's own options (PROTOCOL_KEYS) and the rest, which are main-job options."""
    own, rest = dict(PROTOCOL_KEYS), []
    for arg in argv:
        key, _, value = arg.partition("=")
        if key in PROTOCOL_KEYS:
            own[key] = type(PROTOCOL_KEYS[key])(value) if not isinstance(PROTOCOL_KEYS[key], str) else value
        else:
            rest.append(arg)
    try:
        own["seeds"] = [int(s) for s in str(own["seeds"]).split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"seeds must be a comma-separated list of integers, got {own['seeds']!r}") from None
    if not own["seeds"]:
        raise ConfigError("seeds is empty: give at least one training seed, e.g. seeds=0,1,2")
    return own, rest


def _training_minutes(run_dir: Path) -> dict[str, float]:
    """Minutes each learned agent of a seed's run trained, from its logs/epochs.csv (a rerun that reuses the
    finished training reports 0 s in its own timings, so they are read from the logs)."""
    logs = {"agent": run_dir / "logs" / "epochs.csv",
            **{p.parent.parent.name: p for p in sorted(run_dir.glob("baselines/*/logs/epochs.csv"))}}
    out = {}
    for agent, path in logs.items():
        if path.is_file():
            with path.open() as handle:
                out[agent] = sum(float(r.get("epoch_seconds") or 0.0) for r in csv.DictReader(handle)) / 60.0
    return out


def run(argv: list[str] | None) -> int:
    own, rest = _split_options(list(sys.argv[1:] if argv is None else argv))
    base = job_config(rest, __doc__)
    name = base["name"]
    root = Path(base["exp_root"] or experiment_root())
    summaries = []
    for seed in own["seeds"]:
        cfg = json.loads(json.dumps(base))
        cfg["name"], cfg["train"]["seed"] = safe_experiment_name(f"{name}_seed{seed}", root), seed
        code = run_job(cfg)
        if code:
            return code
        summaries.append(json.loads((root / cfg["name"] / "comparison.json").read_text()))
    metric = base["eval"]["metric"]
    report: dict = {"seeds": own["seeds"], "metric": metric, "config": base, "splits": {}}
    texts = []
    for role, key in (("val", "val_agents"), ("test", "agents")):
        if key not in summaries[0]:
            continue
        runs = {agent: [s[key][agent]["csv"] for s in summaries] for agent in summaries[0][key]}
        reference = own["reference"] if own["reference"] in runs else None
        compared = compare_score_files(runs, metric=metric, reference=reference, resamples=own["resamples"],
                                       seed=own["bootstrap_seed"])
        split = summaries[0]["val_split" if role == "val" else "test_split"]
        report["splits"][role] = {"split": split, **report_payload(compared)}
        texts.append(f"{role} split {split}, PDM score {metric}, seeds {own['seeds']} (mean ± std over seeds):\n"
                     f"{comparison_table(compared)}")
    texts.append("training minutes per seed (sum of logged epoch times): " + "; ".join(
        f"seed {seed}: " + ", ".join(f"{agent} {minutes:.1f}"
                                     for agent, minutes in _training_minutes(root / f"{name}_seed{seed}").items())
        for seed in own["seeds"]))
    out = root / f"{name}_protocol"
    out.mkdir(parents=True, exist_ok=True)
    text = "\n\n".join(texts)
    atomic_write_bytes(out / "protocol.txt", (text + "\n").encode())
    atomic_write_bytes(out / "protocol.json", (json.dumps(report, indent=1, default=float) + "\n").encode())
    (out / "config.yaml").write_text(dump_config(base))
    print(text)
    print(f"outputs: {out} (protocol.txt, protocol.json), per seed: {root}/{name}_seed<s>/")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: run(argv), on_interrupt="rerun the same command: finished seeds are reused")


if __name__ == "__main__":
    raise SystemExit(main())
