"""Paired closed-loop evaluation on both cores, and the statistics that compare methods.

Every method meets the same trials: trial i of a task is variation i of
`MT1(task, seed=1000)`, and each trial opens a fresh connection to its own `robofl serve`,
whose per-connection noise stream starts from the same seed — so two methods differ on a
trial only through their weights. One job is one (method, task owner): a `robofl serve`
with the adapter that owner is deployed and `evaluate.py` on the owner's tasks; each task's
per-trial outcomes land in `DIR/eval/<method>/<task>.json` (written by rename) as soon as it
ends, so an interrupted evaluation resumes at the first unfinished task. Jobs run `workers`
at a time (one per core by default).

Method comparisons are paired, stratified bootstrap intervals of the difference in overall
success (the mean over tasks of per-task success): each replicate resamples, within every
task, the trial indices with replacement and applies the same indices to both methods.
"""

import json
import os
import subprocess
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def adapter_for(out, row, owner_index, owner_name):
    """The adapter `row` deploys to an owner: the client's own, the global for the server."""
    if row == "base":
        return []
    deployment = out / "run" / row / "deployment"
    own = deployment / f"client_{owner_index}.safetensors"
    return ["--adapter", str(own if owner_name != "server" and own.exists() else deployment / "server.safetensors")]


def write_json_atomic(path, value, indent=None):
    """Write `value` beside `path` and rename it over, so a reader never sees half a file."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=indent))
    os.replace(tmp, path)


def run_job(out, robofl, python, env, row, owner_index, owner_name, tasks, cfg, finished):
    """Serve `row`'s adapter for one owner and evaluate `tasks`; `finished(record)` is
    called as each task's record arrives, so a killed job keeps the tasks it finished."""
    server = subprocess.Popen([str(robofl), "serve", "--base", str(out / "base"),
                               *adapter_for(out, row, owner_index, owner_name), "--port", "0"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        first = server.stdout.readline().strip()
        if not first.startswith("listening on ws://"):
            raise RuntimeError(f"robofl serve for {row} / {owner_name} did not start: {first!r}")
        port = first.rsplit(":", 1)[1]
        errors = out / "eval" / row / f"{owner_name.replace('/', '-')}.stderr"
        with open(errors, "w") as err:
            evaluation = subprocess.Popen([str(python), str(HERE / "evaluate.py"), "--port", port, "--tasks",
                                           ",".join(tasks), "--trials", str(cfg["trials"]), "--max-steps",
                                           str(cfg["max_steps"]), "--reconnect"],
                                          stdout=subprocess.PIPE, stderr=err, text=True, env=env, cwd=HERE)
            for line in evaluation.stdout:
                record = json.loads(line)
                record["owner"] = owner_name
                finished(record)
        if evaluation.wait() != 0:
            raise RuntimeError(f"evaluate.py for {row} / {owner_name} failed; see {errors}")
    finally:
        server.kill()
        server.wait()


def evaluate_rows(out, robofl, python, env, rows, owners, cfg, workers, log):
    """{row: [per-task record]} for every row, running only the tasks not yet on disk.

    One job per (row, owner) with tasks left: one server start and one simulator import
    for all of that owner's tasks."""
    jobs = []
    for row in rows:
        (out / "eval" / row).mkdir(parents=True, exist_ok=True)
        for k, (name, tasks) in enumerate(owners):
            left = [t for t in tasks if not (out / "eval" / row / f"{t}.json").exists()]
            if left:
                jobs.append((row, k, name, left))
    lock = threading.Lock()
    total = sum(len(job[3]) for job in jobs)
    done = [0]

    def work(job):
        row, k, name, left = job

        def finished(record):
            write_json_atomic(out / "eval" / row / f"{record['task']}.json", record)
            with lock:
                done[0] += 1
                log(f"eval {done[0]}/{total}: {row} / {record['task']} {record['successes']}/{record['trials']}")

        run_job(out, robofl, python, env, row, k, name, left, cfg, finished)

    # Jobs start in row order, so the first rows finish (and can be compared) first.
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for _ in pool.map(work, jobs):
            pass
    return {row: [json.loads((out / "eval" / row / f"{t}.json").read_text()) for _, ts in owners for t in ts]
            for row in rows}


TRIALS_FORMAT = "robofl-metaworld-trials/1"


def run_trials(out):
    """{row: {task: 0/1 outcomes}} of every row a run directory has evaluated."""
    rows = {}
    folder = Path(out) / "eval"
    for row in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        records = [json.loads(p.read_text()) for p in sorted(row.glob("*.json"))]
        if records:
            rows[row.name] = {r["task"]: r["outcomes"] for r in records}
    return rows


def write_trials(out, path):
    """Publish a run's per-trial outcomes (a few kB), so that a later training can be compared
    with it trial for trial after its run directory is gone: trial i of a task is the same
    initial state in every run of the same evaluation protocol."""
    rows = run_trials(out)
    if not rows:
        raise ValueError(f"{out}: no evaluated row to publish")
    write_json_atomic(Path(path), {"format": TRIALS_FORMAT, "rows": rows})


def read_trials(path):
    """{row: {task: outcomes}} of a file `write_trials` wrote; anything else is refused."""
    value = json.loads(Path(path).read_text())
    if not isinstance(value, dict) or value.get("format") != TRIALS_FORMAT:
        raise ValueError(f"{path}: not a trials file (format {TRIALS_FORMAT!r})")
    rows = value.get("rows")
    if not isinstance(rows, dict):
        raise ValueError(f"{path}: 'rows' must map each row to its tasks")
    for row, tasks in rows.items():
        if not isinstance(tasks, dict) or not tasks:
            raise ValueError(f"{path}: row {row!r} must map tasks to outcomes")
        for task, outcomes in tasks.items():
            ok = isinstance(outcomes, list) and outcomes and all(o in (0, 1) and not isinstance(o, bool)
                                                               for o in outcomes)
            if not ok:
                raise ValueError(f"{path}: row {row!r}, task {task!r}: outcomes must be a non-empty list of 0/1")
    return rows


def outcome_matrix(records, tasks):
    """tasks × trials array of 0/1 outcomes (every task must have the same trial count)."""
    return outcome_array({r["task"]: r["outcomes"] for r in records}, tasks)


def outcome_array(by_task, tasks):
    """The same from {task: outcomes}."""
    return np.array([by_task[t] for t in tasks], dtype=float)


def paired_bootstrap(a, b, replicates=10000, seed=0):
    """(difference, low, high) of overall success a − b in points, 95 % percentile interval.

    `a` and `b` are tasks × trials outcome arrays over the same trials."""
    diff = a - b
    tasks, trials = diff.shape
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, trials, size=(replicates, tasks, trials))
    resampled = np.take_along_axis(np.broadcast_to(diff, (replicates, tasks, trials)), idx, axis=2)
    stats = resampled.mean(axis=(1, 2)) * 100
    low, high = np.percentile(stats, [2.5, 97.5])
    return diff.mean() * 100, low, high


def discordance(a, b):
    """Share of trials on which exactly one of the two methods succeeded."""
    return float(np.mean(a != b))


def comparison_lines(results, tasks, reference, replicates=10000):
    """Markdown: each method against `reference` and every other pair, with intervals."""
    rows = [r for r in results]
    mats = {r: outcome_matrix(results[r], tasks) for r in rows}
    trials = next(iter(mats.values())).shape[1]
    lines = [f"Paired over {len(tasks)} tasks × {trials} trials = {len(tasks) * trials} trials per method "
             "(the same variations and noise for every method). Difference = row − column in points of overall "
             f"success, 95 % paired stratified bootstrap interval ({replicates:,} replicates); **bold** where the "
             "interval excludes 0. Discordant: share of trials on which exactly one of the two succeeded.", "",
             "| method A | method B | A − B | 95 % interval | half-width | discordant |", "|---|---|---|---|---|---|"]
    pairs = [(reference, r) for r in rows if r != reference]
    pairs += [(a, b) for i, a in enumerate(rows) for b in rows[i + 1:] if reference not in (a, b)]
    for a, b in pairs:
        d, lo, hi = paired_bootstrap(mats[a], mats[b], replicates)
        mark = "**" if lo > 0 or hi < 0 else ""
        lines.append(f"| {a} | {b} | {mark}{d:+.1f}{mark} | [{lo:+.1f}, {hi:+.1f}] | {(hi - lo) / 2:.1f} | "
                     f"{100 * discordance(mats[a], mats[b]):.1f} % |")
    return lines


def held_out_rows(report):
    """The base's and each method's result in `robofl simulate`'s report.json that carries
    held-out action error (a run on a dataset)."""
    return [m for m in [report.get("base"), *report["methods"]] if m and m.get("metric") == "held_out_action_mse"]


def held_out_lines(report, owners):
    """Markdown: the base's and each method's held-out action MSE per silo (`robofl
    simulate --dataset` names client k's silo `client k (name)`, the server's `server`)."""
    methods = held_out_rows(report)
    if not methods:
        return []
    keys = [(name, "server" if name == "server" else f"client {k} ({name})") for k, (name, _) in enumerate(owners)]
    keys = [(name, key) for name, key in keys if any(key in m["per_family"] for m in methods)]
    lines = ["| method | mean over tasks | " + " | ".join(name for name, _ in keys) + " |",
             "|---|---|" + "---|" * len(keys)]
    for m in methods:
        lines.append(f"| {m['method']} | {m['overall']:.4f} | " +
                     " | ".join(f"{m['per_family'].get(key, float('nan')):.4f}" for _, key in keys) + " |")
    return lines


def task_bootstrap(diffs, replicates=10000, seed=0):
    """(mean, low, high) of per-task differences, 95 % percentile interval over tasks
    resampled with replacement."""
    diffs = np.asarray(diffs, dtype=float)
    rng = np.random.default_rng(seed)
    means = diffs[rng.integers(0, len(diffs), size=(replicates, len(diffs)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return diffs.mean(), low, high


def held_out_comparison_lines(report, reference, replicates=10000):
    """Markdown: `reference`'s held-out action MSE minus each other row's, paired by task,
    with a 95 % bootstrap interval over tasks (negative: `reference` is closer)."""
    rows = {m["method"]: {t["task"]: t["action_mse"] for t in m["per_task"] if t.get("action_mse") is not None}
            for m in held_out_rows(report)}
    if reference not in rows:
        return []
    lines = [f"| {reference} − method | per-task mean difference | 95 % interval over tasks |", "|---|---|---|"]
    for method, errors in rows.items():
        if method == reference:
            continue
        tasks = [t for t in rows[reference] if t in errors]
        d, lo, hi = task_bootstrap([rows[reference][t] - errors[t] for t in tasks], replicates)
        mark = "**" if lo > 0 or hi < 0 else ""
        lines.append(f"| {method} | {mark}{d:+.4f}{mark} | [{lo:+.4f}, {hi:+.4f}] |")
    return lines
