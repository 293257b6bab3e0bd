"""The Meta-World runner's statistics and configs (no simulator needed): paired.py's
stratified paired bootstrap against distributions worked out by hand, and run.py's
powered simulate config."""

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import paired  # noqa: E402
import run  # noqa: E402


def test_identical_methods_differ_by_nothing():
    a = np.array([[1, 0, 1], [0, 0, 1]], dtype=float)
    assert paired.paired_bootstrap(a, a.copy(), replicates=200) == (0.0, 0.0, 0.0)
    assert paired.discordance(a, a) == 0.0


def test_one_task_two_trials():
    # diff = [1, 0]: a resample of two trials has mean 0, 50 or 100 with probabilities
    # 1/4, 1/2, 1/4, so the 95 % interval spans [0, 100] around the estimate 50.
    a = np.array([[1, 0]], dtype=float)
    b = np.zeros_like(a)
    d, lo, hi = paired.paired_bootstrap(a, b, replicates=4000)
    assert d == pytest.approx(50.0)
    assert (lo, hi) == (0.0, 100.0)


def test_resampling_is_stratified_by_task():
    # Task 0 differs on every trial (no spread), task 1 on one of two: overall
    # 0.5 + {0, 0.5, 1} / 2 = {50, 75, 100} %. Pooling the four trials would also reach
    # 25 % (three of task 1's zero drawn), which a stratified bootstrap cannot.
    a = np.array([[1, 1], [1, 0]], dtype=float)
    b = np.zeros_like(a)
    d, lo, hi = paired.paired_bootstrap(a, b, replicates=4000)
    assert d == pytest.approx(75.0)
    assert (lo, hi) == (50.0, 100.0)


def test_pairing_removes_shared_failures():
    # Both methods fail the same hard trials; only the two discordant trials are noise.
    rng = np.random.default_rng(3)
    shared = (rng.random((50, 20)) < 0.4).astype(float)
    b = shared.copy()
    b[0, 0] = 1 - b[0, 0]
    b[1, 0] = 1 - b[1, 0]
    d, lo, hi = paired.paired_bootstrap(shared, b, replicates=2000)
    # Two flips among 1,000 trials move the overall by at most 0.2 points; unpaired, two
    # independent 40 % rates over 1,000 trials would give an interval about 8.6 points wide.
    assert abs(d) <= 0.2 + 1e-9 and hi - lo <= 1.0
    assert paired.discordance(shared, b) == pytest.approx(2 / 1000)


def test_comparison_marks_resolved_differences():
    tasks = ["t0", "t1"]
    results = {
        "good": [{"task": "t0", "outcomes": [1] * 10}, {"task": "t1", "outcomes": [1] * 10}],
        "bad": [{"task": "t1", "outcomes": [0] * 10}, {"task": "t0", "outcomes": [0] * 10}],
        "same": [{"task": "t0", "outcomes": [1] * 10}, {"task": "t1", "outcomes": [1] * 10}],
    }
    lines = paired.comparison_lines(results, tasks, "good", replicates=500)
    rows = {tuple(cell.strip() for cell in line.split("|")[1:3]): line for line in lines if line.startswith("| good")
            or line.startswith("| bad")}
    assert "**+100.0**" in rows[("good", "bad")]
    assert "| +0.0 |" in rows[("good", "same")]
    assert "**-100.0**" in rows[("bad", "same")]


def test_powered_config_sets_the_router_schedule(tmp_path):
    cfg, methods = run.PROFILES["powered"]
    path = run.simulate_config(tmp_path, cfg, methods)
    config = tomllib.loads(path.read_text())
    assert config["methods"] == methods
    assert (config["rounds"], config["local_steps"], config["server_steps"]) == (
        cfg["rounds"], cfg["local_steps"], cfg["server_steps"])
    assert config["routing"]["router_lr_scale"] == cfg["router_lr_scale"]
    assert config["mosaic"]["router_warmup_steps"] == cfg["router_warmup_steps"]
    full, full_methods = run.PROFILES["full"]
    plain = tomllib.loads(run.simulate_config(tmp_path, full, full_methods).read_text())
    assert "router_lr_scale" not in plain["routing"] and "router_warmup_steps" not in plain["mosaic"]


def test_held_out_table_reads_simulate_family_names():
    owners = [("button", ["a-v3"]), ("push/sweep", ["b-v3"]), ("server", ["c-v3"])]
    row = lambda name, v: {"method": name, "metric": "held_out_action_mse", "overall": v,  # noqa: E731
                           "per_family": {"client 0 (button)": v, "client 1 (push/sweep)": 2 * v, "server": 3 * v}}
    report = {"base": row("base", 0.5), "methods": [row("fedavg", 0.25)]}
    lines = paired.held_out_lines(report, owners)
    assert lines[0] == "| method | mean over tasks | button | push/sweep | server |"
    assert lines[2] == "| base | 0.5000 | 0.5000 | 1.0000 | 1.5000 |"
    assert lines[3] == "| fedavg | 0.2500 | 0.2500 | 0.5000 | 0.7500 |"
    assert paired.held_out_lines({"methods": [{"method": "x", "metric": "success"}]}, owners) == []


def test_routing_summary_reads_owner_slots():
    import coupling

    group = lambda e0, e1: [  # noqa: E731
        {"entropy": e0, "top1": [0.9, 0.1], "usage": [0.7, 0.3]},   # client 0, owner slot 0
        {"entropy": e1, "top1": [0.4, 0.6], "usage": [0.45, 0.55]},  # client 1, owner slot 1
        {"entropy": 1.0, "top1": [0.5, 0.5], "usage": [0.5, 0.5]},   # server task: no slot
    ]
    probe = {"mosaic": {"routing": {"experts": 2, "slots": [0, 1, None],
                                    "groups": {"layers.0.act": group(0.2, 0.4), "layers.0.und": group(0.8, 0.8)}},
                        "coupling": [{"probe": "instruction-swap", "action": 0.5,
                                      "route": {"layers.0.act": 0.25, "layers.1.act": 0.75, "layers.0.und": 9.0}}]}}
    ent, top1, usage, every = coupling.routing_summary(probe)["mosaic"]
    assert ent == pytest.approx(0.3) and top1 == pytest.approx(0.75) and usage == pytest.approx(0.625)
    assert every == pytest.approx((0.2 + 0.4 + 0.8 + 0.8) / 4)
    assert coupling.coupling_points(probe) == [("mosaic", "instruction-swap", 0.5, 0.5)]


def test_task_bootstrap_and_held_out_comparison():
    assert paired.task_bootstrap([0.5, 0.5, 0.5], replicates=100) == (0.5, 0.5, 0.5)
    # Two tasks, differences 0 and 1: resampled means 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4.
    d, lo, hi = paired.task_bootstrap([0.0, 1.0], replicates=4000)
    assert (d, lo, hi) == (0.5, 0.0, 1.0)
    row = lambda name, errs: {"method": name, "metric": "held_out_action_mse",  # noqa: E731
                              "per_task": [{"task": t, "action_mse": e} for t, e in errs.items()]}
    report = {"base": row("base", {"a": 0.9, "b": 0.9}),
              "methods": [row("ours", {"a": 0.2, "b": 0.4}), row("other", {"b": 0.4, "a": 0.2})]}
    lines = paired.held_out_comparison_lines(report, "ours", replicates=500)
    assert lines[2] == "| base | **-0.6000** | [-0.7000, -0.5000] |"
    assert lines[3] == "| other | +0.0000 | [+0.0000, +0.0000] |"
    assert paired.held_out_comparison_lines(report, "missing") == []


def test_router_assignment_reaches_the_mosaic_section_only_when_asked(tmp_path):
    cfg, methods = run.PROFILES["powered"]
    plain = tomllib.loads(run.simulate_config(tmp_path, cfg, methods).read_text())
    assert "router_assignment_steps" not in plain["mosaic"]
    study = tomllib.loads(run.simulate_config(tmp_path, dict(cfg, router_assignment_steps=50), methods).read_text())
    assert study["mosaic"]["router_assignment_steps"] == 50
    assert study["mosaic"]["router_warmup_steps"] == cfg["router_warmup_steps"]


def test_training_seed_reaches_the_simulate_config(tmp_path):
    cfg, methods = run.PROFILES["powered"]
    assert tomllib.loads(run.simulate_config(tmp_path, cfg, methods).read_text())["seed"] == 0
    assert tomllib.loads(run.simulate_config(tmp_path, cfg, methods, 5).read_text())["seed"] == 5
