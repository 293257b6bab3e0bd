"""seed_change.py: a training repeat against a run directory or a published report."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import paired  # noqa: E402
import seed_change  # noqa: E402

REPORT = """# a report

## Per task (success %)

| task | owner | base | fedavg |
|---|---|---|---|
| t0 | a | 50 | 75 |
| t1 | b | 100 | 100 |

## Per round
"""


def source(path):
    return seed_change.source_of(str(path))


def report_source(tmp_path):
    path = tmp_path / "report.md"
    path.write_text(REPORT)
    return source(path)


def write_run(out, row, outcomes):
    folder = out / "eval" / row
    folder.mkdir(parents=True)
    for task, o in outcomes.items():
        (folder / f"{task}.json").write_text(json.dumps({"task": task, "outcomes": o}))


def test_report_table_is_read_per_row_and_task():
    assert seed_change.report_rates(REPORT) == {"base": {"t0": 0.5, "t1": 1.0}, "fedavg": {"t0": 0.75, "t1": 1.0}}
    with pytest.raises(ValueError):
        seed_change.report_rates("# no table")


def test_independent_interval_by_hand():
    # A = [0.5, 1.0], B = [0.75, 1.0], 4 trials: B − A = 12.5 points;
    # Var = (0.25/4 + 0.1875/4) / 2² = 0.02734375, half-width 1.96 · 0.16536 · 100 = 32.41.
    d, lo, hi = seed_change.independent_interval([0.5, 1.0], [0.75, 1.0], 4)
    assert d == pytest.approx(12.5)
    assert (lo, hi) == (pytest.approx(-19.911, abs=1e-3), pytest.approx(44.911, abs=1e-3))


def test_two_run_directories_are_compared_paired(tmp_path):
    a = {"t0": [1, 0, 1, 0], "t1": [1, 1, 1, 1]}
    b = {"t0": [1, 1, 1, 0], "t1": [1, 1, 1, 1]}
    write_run(tmp_path / "A", "fedavg", a)
    write_run(tmp_path / "B", "fedavg", b)
    line = seed_change.compare(source(tmp_path / "A"), source(tmp_path / "B"), ["fedavg"], replicates=2000)[2]
    tasks = ["t0", "t1"]
    d, lo, hi = paired.paired_bootstrap(
        paired.outcome_matrix([{"task": t, "outcomes": b[t]} for t in tasks], tasks),
        paired.outcome_matrix([{"task": t, "outcomes": a[t]} for t in tasks], tasks), replicates=2000)
    assert line == f"| fedavg | 75.0 % | 87.5 % | {d:+.1f} | [{lo:+.1f}, {hi:+.1f}] | paired bootstrap |"


def test_a_report_against_a_run_directory_uses_rates(tmp_path):
    write_run(tmp_path / "B", "fedavg", {"t0": [1, 1, 1, 1], "t1": [1, 1, 1, 0]})
    line = seed_change.compare(report_source(tmp_path), source(tmp_path / "B"), ["fedavg"])[2]
    d, lo, hi = seed_change.independent_interval([0.75, 1.0], [1.0, 0.75], 4)
    assert np.isclose(d, 0.0)
    assert line == f"| fedavg | 87.5 % | 87.5 % | {d:+.1f} | [{lo:+.1f}, {hi:+.1f}] | independent, 4 trials per task |"


def test_mismatched_tasks_and_missing_rows_are_refused(tmp_path):
    write_run(tmp_path / "B", "fedavg", {"t0": [1, 1, 1, 1]})
    with pytest.raises(ValueError, match="different tasks"):
        seed_change.compare(report_source(tmp_path), source(tmp_path / "B"), ["fedavg"])
    with pytest.raises(ValueError, match="no evaluation"):
        seed_change.compare(report_source(tmp_path), source(tmp_path / "B"), ["centralized"])
    with pytest.raises(ValueError, match="no evaluation"):
        seed_change.compare(source(tmp_path / "B"), source(tmp_path / "B"), ["base"])


def test_a_published_trials_file_pairs_like_its_run_directory(tmp_path):
    a = {"t0": [1, 0, 1, 0], "t1": [0, 1, 1, 1]}
    b = {"t0": [1, 1, 1, 0], "t1": [1, 1, 1, 1]}
    write_run(tmp_path / "A", "fedavg", a)
    write_run(tmp_path / "B", "fedavg", b)
    paired.write_trials(tmp_path / "A", tmp_path / "A-trials.json")
    assert paired.read_trials(tmp_path / "A-trials.json") == {"fedavg": a}
    from_dir = seed_change.compare(source(tmp_path / "A"), source(tmp_path / "B"), ["fedavg"], replicates=500)
    from_file = seed_change.compare(source(tmp_path / "A-trials.json"), source(tmp_path / "B"), ["fedavg"],
                                    replicates=500)
    assert from_file == from_dir and from_file[2].endswith("| paired bootstrap |")


@pytest.mark.parametrize("value, reason", [
    ({"rows": {"fedavg": {"t0": [1]}}}, "not a trials file"),
    ({"format": paired.TRIALS_FORMAT, "rows": []}, "'rows' must map"),
    ({"format": paired.TRIALS_FORMAT, "rows": {"fedavg": {}}}, "must map tasks"),
    ({"format": paired.TRIALS_FORMAT, "rows": {"fedavg": {"t0": [1, 2]}}}, "0/1"),
    ({"format": paired.TRIALS_FORMAT, "rows": {"fedavg": {"t0": [True]}}}, "0/1"),
    ({"format": paired.TRIALS_FORMAT, "rows": {"fedavg": {"t0": []}}}, "0/1"),
])
def test_a_damaged_trials_file_is_refused_naming_what_is_wrong(tmp_path, value, reason):
    path = tmp_path / "bad-trials.json"
    path.write_text(json.dumps(value))
    with pytest.raises(ValueError, match=reason):
        seed_change.source_of(str(path))


def test_runs_with_different_trial_counts_are_not_paired(tmp_path):
    write_run(tmp_path / "A", "fedavg", {"t0": [1, 0, 1, 0]})
    write_run(tmp_path / "B", "fedavg", {"t0": [1, 0]})
    with pytest.raises(ValueError, match="different numbers of trials"):
        seed_change.compare(source(tmp_path / "A"), source(tmp_path / "B"), ["fedavg"])


def test_nothing_evaluated_publishes_nothing(tmp_path):
    with pytest.raises(ValueError, match="no evaluated row"):
        paired.write_trials(tmp_path, tmp_path / "trials.json")
    assert not (tmp_path / "trials.json").exists()
