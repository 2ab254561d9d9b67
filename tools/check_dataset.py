r"""Check a NAVSIM-format split before a long job does: logs, sensor files, maps and routes, per token.

    python tools/check_dataset.py split=navtest                       # synthetic default / $OPENSCENE_DATA_ROOT
    python tools/check_dataset.py data_root=$OPENSCENE_DATA_ROOT split=navtrain sensors=all frames=history \
        splits_dir=$NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split
    python tools/check_dataset.py data_split=mini parse=false   # every scene window of a log folder, existence only

For every scene token of the split it checks that each required sensor file exists and parses (JPEG decodes, PCD
header and point block are valid, at most `max_nonfinite_lidar` of a cloud's points have a NaN/inf value), that the
scene's map resolves and that its route roadblock ids exist in that map. It also reports logs listed by the split
that are missing or unreadable (the log reader's checks: schema, finite numbers, increasing timestamps), a log whose
frame tokens already appear in another log of the folder, and split tokens found in no log. It prints a summary,
writes one CSV row per token (and per bad log) and exits 1 when anything is wrong.

LiDAR threshold: NAVSIM's merged point clouds contain no non-finite values at all, so a cloud with any is suspect;
the default allowance of 0.1% of the points (`max_nonfinite_lidar=0.001`) only tolerates a stray point from another
converter, while a cloud with more (a broken writer, a bit-flipped point block: typically a large share of NaN) is
reported as a corrupt sensor file. `max_nonfinite_lidar=0` refuses any.
"""

from __future__ import annotations

from pathlib import Path

from demo_cli import run_command
from navsim_io.check import DEFAULTS, OPTION_CHECKS, check_dataset, default_report_path, write_report
from navsim_io.config import ConfigError, parse_tool_args


def parse_args(argv: list[str] | None) -> dict:
    """The tool's options (all argument handling lives here)."""
    return parse_tool_args(argv, DEFAULTS, __doc__, checks=OPTION_CHECKS)


def print_summary(summary: dict, rows: list[dict], report: Path) -> None:
    s = summary
    print(f"check_dataset: split {s['split']} (logs {s['log_dir']}), {s['tokens']} tokens, "
          f"sensors {','.join(s['sensors']) or 'none'} at {s['frames']} frame(s); {s['map_note']}")
    print(f"  ok {s['ok']} | missing sensor files {s['missing_files']} ({s['missing_sensor']} tokens) | "
          f"corrupt sensor files {s['corrupt_files']} ({s['corrupt_sensor']} tokens) | map problems {s['map']} | "
          f"route problems {s['route']}")
    print(f"  bad logs {s['bad_log']} | missing logs {s['missing_log']} | split tokens not found "
          f"{s['missing_token']}")
    bad = [r for r in rows if r["status"] != "ok"]
    for row in bad[:10]:
        print(f"  {row['status']}: {row['token'] or row['log_name']}: {row['problems'][:300]}")
    if len(bad) > 10:
        print(f"  ... {len(bad) - 10} more in the report")
    print(f"report: {report}")


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 all good, 1 problems found (see the report), 2 the check itself could not run."""
    return run_command(lambda: run(argv), on_interrupt="rerun the same command")


def run(argv: list[str] | None) -> int:
    try:
        options = parse_args(argv)
        rows, summary = check_dataset(options)
    except (FileNotFoundError, ValueError) as exc:  # bad arguments, missing folders, unreadable split files
        raise ConfigError(f"check_dataset: {exc}") from None
    report = Path(options["report"]) if options["report"] else default_report_path(options, summary)
    write_report(report, rows)
    print_summary(summary, rows, report)
    return 0 if all(r["status"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
