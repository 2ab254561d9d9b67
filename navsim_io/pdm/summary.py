"""NAVSIM Table-1 style text of evaluation results."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from navsim_io.pdm.rows import metric_columns

if TYPE_CHECKING:
    from navsim_io.pdm.evaluation import EvaluationResult

SHORT_NAMES = {"no_at_fault_collisions": "NC", "drivable_area_compliance": "DAC", "ego_progress": "EP",
               "time_to_collision_within_bound": "TTC", "comfort": "C", "driving_direction_compliance": "DDC",
               "traffic_light_compliance": "TLC", "lane_keeping": "LK", "history_comfort": "HC",
               "two_frame_extended_comfort": "EC", "score": "score"}


def summary_table(results: dict[str, EvaluationResult]) -> str:
    """NAVSIM Table-1 style text: one line per agent, sub-scores and score x100, valid/failed counts."""
    if not results:
        return ""
    metric = next(iter(results.values())).metric
    columns = [c for c in metric_columns(metric) if c != "score"] + ["score"]
    head = f"{'agent':<20}" + "".join(f"{SHORT_NAMES[c]:>8}" for c in columns) + f"{'valid':>8}{'failed':>8}"
    lines = [f"metric={metric}", head, "-" * len(head)]
    for name, result in results.items():
        cells = "".join(f"{'nan' if math.isnan(result.average[c]) else f'{100 * result.average[c]:.1f}':>8}"
                        for c in columns)
        valid = sum(r["valid"] for r in result.rows)
        lines.append(f"{name:<20}{cells}{valid:>8}{len(result.rows) - valid:>8}")
    for name, result in results.items():
        for row in result.failed[:5]:
            lines.append(f"  failed [{name}] {row['token']}: {row['error']}")
        if len(result.failed) > 5:
            lines.append(f"  ... {len(result.failed) - 5} more failures in {result.failures_path}")
        if result.not_found:
            lines.append(f"  not found [{name}] {len(result.not_found)} split tokens are in no scene of the logs "
                         f"(not scored, not in the average; listed in {result.failures_path})")
    return "\n".join(lines)
