"""How much a method's overall success moves between two trainings (training variance).

    python seed_change.py A B --rows fedavg,mosaic-fard-pcea,centralized

A and B are each a run directory of run.py (per-trial outcomes in DIR/eval/<row>/<task>.json),
a published trials file (docs/results/*-trials.json, the same outcomes) or a published
report (the "Per task (success %)" table of docs/results/*.md). For every row it prints A's
and B's overall success (the mean over tasks), B − A, and a 95 % interval:

- per-trial outcomes on both sides: the paired, stratified bootstrap of paired.py — their
  trials meet the same initial states and noise, so the interval is paired like a method
  comparison;
- otherwise only per-task rates are known, and the interval is the normal approximation
  with the two trainings' trials independent within each task,
  `Var = Σ_t [p_A(1 − p_A) + p_B(1 − p_B)] / n / T²` (n trials per task, T tasks), which
  is wider than the paired one would be.
"""

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import paired  # noqa: E402


def report_rates(text):
    """{row: {task: success fraction}} from a report's per-task table."""
    if "## Per task (success %)" not in text:
        raise ValueError("no '## Per task (success %)' table")
    section = text.split("## Per task (success %)", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rates = {row: {} for row in header[2:]}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        for row, cell in zip(header[2:], cells[2:]):
            rates[row][cells[0]] = float(cell) / 100
    return rates


def independent_interval(rates_a, rates_b, trials):
    """(B − A, low, high) in points from per-task rates, trials independent within a task."""
    a, b = np.asarray(rates_a, dtype=float), np.asarray(rates_b, dtype=float)
    diff = (b.mean() - a.mean()) * 100
    var = np.sum(a * (1 - a) / trials + b * (1 - b) / trials) / len(a) ** 2
    half = 1.96 * math.sqrt(var) * 100
    return diff, diff - half, diff + half


def compare(source_a, source_b, rows, replicates=10000):
    """Markdown lines: each row's overall success under A and B and the change B − A."""
    lines = ["| row | A | B | B − A | 95 % interval | interval |", "|---|---|---|---|---|---|"]
    for row in rows:
        sides = []
        for name, (kind, rows_of_source) in (source_a, source_b):
            if row not in rows_of_source:
                raise ValueError(f"{name}: no evaluation of row {row!r}")
            sides.append((kind, rows_of_source[row]))
        tasks = sorted(sides[0][1])
        if sorted(sides[1][1]) != tasks:
            raise ValueError(f"row {row!r}: A and B evaluated different tasks")
        if sides[0][0] == sides[1][0] == "trials":
            if any(len(sides[0][1][t]) != len(sides[1][1][t]) for t in tasks):
                raise ValueError(f"row {row!r}: A and B ran different numbers of trials on a task")
            a, b = (paired.outcome_array(side, tasks) for _, side in sides)
            diff, low, high = paired.paired_bootstrap(b, a, replicates=replicates)
            kind = "paired bootstrap"
        else:
            trial_counts = {len(o) for kind_, side in sides if kind_ == "trials" for o in side.values()}
            if len(trial_counts) != 1:
                raise ValueError(f"row {row!r}: the run directory's tasks have different trial counts")
            trials = trial_counts.pop()
            rate = [{t: float(np.mean(o)) for t, o in side.items()} if kind_ == "trials" else side
                    for kind_, side in sides]
            diff, low, high = independent_interval([rate[0][t] for t in tasks], [rate[1][t] for t in tasks], trials)
            kind = f"independent, {trials} trials per task"
        overall = [100 * np.mean([float(np.mean(v)) for v in side.values()]) for _, side in sides]
        lines.append(f"| {row} | {overall[0]:.1f} % | {overall[1]:.1f} % | {diff:+.1f} | "
                     f"[{low:+.1f}, {high:+.1f}] | {kind} |")
    return lines


def source_of(arg):
    """(arg, (kind, {row: {task: …}})): "trials" (per-trial outcomes of a run directory or a
    trials file) or "rates" (a report's per-task success fractions)."""
    path = Path(arg)
    if path.is_dir():
        return arg, ("trials", paired.run_trials(path))
    try:
        if path.suffix == ".json":
            return arg, ("trials", paired.read_trials(path))
        return arg, ("rates", report_rates(path.read_text()))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"{arg}: neither a run directory, a trials file nor a report ({e})") from e


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="run directory or published report (the reference training)")
    ap.add_argument("b", help="run directory or published report (the repeat)")
    ap.add_argument("--rows", required=True, help="comma-separated rows present in both")
    args = ap.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    if not rows:
        ap.error("--rows: name at least one row")
    try:
        print("\n".join(compare(source_of(args.a), source_of(args.b), rows)))
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"seed_change.py: {e}")


if __name__ == "__main__":
    main()
