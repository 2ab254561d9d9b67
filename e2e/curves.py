"""curves.png: a run's per-epoch values drawn as one panel each, so a run can be judged at a glance, without a
TensorBoard server.

`fit` rewrites `<run>/curves.png` after every epoch; `python -m e2e.curves <run_dir>` draws it from
`logs/epochs.csv` for any run, finished or not. A train value and its val twin share a panel (train_loss with
val_loss, train/xy with val/xy); every other numeric column (val_pdms, lr, epoch_seconds, ...) gets its own.
Drawn with matplotlib's Agg canvas directly (no pyplot), so that plotting never touches the caller's backend.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from navsim_io.fileio import atomic_write_bytes

# Columns that are the x axis or a counter, not a curve.
NOT_CURVES = ("epoch", "step")
_SPLIT_PREFIX = re.compile(r"^(train|val)[_/]")


def curve_panels(records: Sequence[Mapping[str, Any]]) -> dict[str, list[str]]:
    """Panel title -> the record keys drawn in it, in first-seen order: a key's title is the key without its
    train/val prefix, so a train value and its val twin land in one panel."""
    panels: dict[str, list[str]] = {}
    for record in records:
        for key, value in record.items():
            if key in NOT_CURVES or not _is_number(value):
                continue
            keys = panels.setdefault(_SPLIT_PREFIX.sub("", key), [])
            if key not in keys:
                keys.append(key)
    return panels


def write_curves(records: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Draw `records` (epoch records as in logs/epochs.jsonl) to the PNG `path`, written atomically."""
    panels = curve_panels(records)
    if not panels:
        raise ValueError(f"no numeric per-epoch values to draw in {path}")
    columns = min(3, len(panels))
    rows = math.ceil(len(panels) / columns)
    width, height = 4.5 * columns, 3.2 * rows  # inches
    figure = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(figure)
    # fixed margins in inches: constrained layout would measure every label and double the drawing time
    figure.subplots_adjust(left=0.75 / width, right=1 - 0.15 / width, bottom=0.5 / height, top=1 - 0.7 / height,
                           wspace=0.3, hspace=0.45)
    if title:
        figure.suptitle(title)
    for index, (name, keys) in enumerate(panels.items()):
        axes = figure.add_subplot(rows, columns, index + 1)
        for key in keys:
            epochs, values = zip(*[(r["epoch"], r[key]) for r in records if _is_number(r.get(key))])
            axes.plot(epochs, values, marker="o", markersize=3, label=key)
        axes.set_title(name)
        axes.set_xlabel("epoch")
        axes.xaxis.set_major_locator(MaxNLocator(integer=True))
        axes.grid(alpha=0.3)
        axes.legend(fontsize="small")
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    atomic_write_bytes(Path(path), buffer.getvalue())
    return Path(path)


def read_epochs_csv(path: str | Path) -> list[dict[str, Any]]:
    """logs/epochs.csv as records: numbers parsed, empty cells (a value absent that epoch) dropped."""
    with open(path, newline="") as handle:
        return [{key: _parse(value) for key, value in row.items() if value != ""} for row in csv.DictReader(handle)]


def _parse(text: str) -> Any:
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m e2e.curves",
                                     description="Draw a run's curves.png from its logs/epochs.csv.")
    parser.add_argument("run_dir", type=Path, help="experiment directory (holds logs/epochs.csv)")
    parser.add_argument("--output", type=Path, help="PNG to write (default: <run_dir>/curves.png)")
    args = parser.parse_args(argv)
    source = args.run_dir / "logs" / "epochs.csv"
    if not source.is_file():
        parser.error(f"{source} does not exist (not a training run directory?)")
    print(write_curves(read_epochs_csv(source), args.output or args.run_dir / "curves.png", title=str(args.run_dir)))


if __name__ == "__main__":
    main()
