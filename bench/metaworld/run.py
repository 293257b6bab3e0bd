"""The Meta-World MT50 task-silo benchmark end to end, resumable stage by stage.

    python run.py --out DIR [--profile full|quick|powered] [--rows base,fedavg,...] [--workers N] [--seed S]

Stages (each skipped when its output is already in DIR, so an interrupted run loses at
most the stage it was in; `robofl simulate` itself resumes per round):

1. data   — clean expert demonstrations (training variations, seed 0) and the weaker
            pretraining corpus (action noise 0.5, seed 7), both LeRobot v3.0;
2. base   — `robofl pretrain` on the weaker corpus, every weight trainable, then frozen;
3. train  — `robofl simulate` on the clean data under the MT50 silo manifest, every method;
4. probe  — `robofl probe` of the MoSAIC methods' server MoE on held-out demonstrations;
5. eval   — for the base and every method, one `robofl serve` per task owner (client k's
            personalized adapter, or the global adapter) and `evaluate.py` on that owner's
            tasks, held-out variations (seed 1000);
6. report — DIR/results.md and its figures.

`--profile quick` (or `--quick`) keeps one task per silo (9 tasks) and shrinks episodes,
steps, rounds and trials to finish in minutes; `--profile powered` is the paired comparison
with power (longer schedule, selective routers, 20 paired trials per task, bootstrap
intervals; docs/results/metaworld-mt50-powered.md). The settings are listed in
DIR/results.md next to the results. Evaluation runs one job per (method, task owner), one
per core (`--workers`), and resumes at the first unfinished task (paired.py); its results
are DIR/eval/<method>/<task>.json (a run directory from before paired evaluation, with
DIR/eval/<method>.json, is evaluated again).
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import coupling
import paired

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
METHODS = ["centralized", "fedavg", "fedmoe", "fedvla", "forgevla", "mosaic", "mosaic-fard", "mosaic-fard-pcea"]

# Sized for this 2-core machine (bench/metaworld/README.md, "Sizing"): 75 min end to end here.
FULL = dict(tasks_per_silo=None, episodes=10, noisy_episodes=3, pretrain_steps=2000, rounds=4, local_steps=40,
            server_steps=40, trials=3, max_steps=150)
QUICK = dict(tasks_per_silo=1, episodes=5, noisy_episodes=3, pretrain_steps=300, rounds=2, local_steps=20,
             server_steps=20, trials=2, max_steps=120)
# The powered comparison (issue 18): experts trained long enough to differ, routers at 10x
# the experts' rate with a router-only warmup (docs/results/routing.md), and 20 paired
# trials per task; RoboFL (mosaic-fard-pcea) and the references first, the ablations last.
POWERED = dict(tasks_per_silo=None, episodes=10, noisy_episodes=3, pretrain_steps=2000, rounds=3, local_steps=200,
               server_steps=200, router_lr_scale=10.0, router_warmup_steps=100, trials=20, max_steps=150)
POWERED_METHODS = ["centralized", "fedavg", "fedmoe", "mosaic-fard-pcea", "mosaic", "mosaic-fard"]
PROFILES = {"full": (FULL, METHODS), "quick": (QUICK, METHODS), "powered": (POWERED, POWERED_METHODS)}


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def silos():
    """(owner name, tasks) of the MT50 manifest, clients first, server last."""
    text = (ROOT / "configs" / "manifests" / "metaworld-mt50.toml").read_text()
    out = []
    for block in re.split(r"\n(?=\[\[clients\]\]|\[server\])", text):
        tasks = re.findall(r'"([a-z-]+-v3)"', block)
        if block.startswith("[[clients]]"):
            out.append((re.search(r'name = "([^"]+)"', block).group(1), tasks))
        elif block.startswith("[server]"):
            out.append(("server", tasks))
    return out


COMMANDS = []


def run(cmd, **kw):
    line = " ".join(str(c) for c in cmd)
    log(line)
    COMMANDS.append(line)
    subprocess.run([str(c) for c in cmd], check=True, **kw)


def head_commit():
    """(HEAD commit, whether tracked files differ from it)."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return commit, bool(dirty)


def read_json(path, default):
    return json.loads(path.read_text()) if path.exists() else default


def write_json(path, value):
    paired.write_json_atomic(path, value, indent=1)


def timed(out, stage, fn, work):
    """Run `fn` and add its wall time to DIR/timings.json under `stage` (a resumed run keeps
    the time its earlier invocations spent). When `work` names what the call has left to
    do, DIR/provenance.json records which commit did it: a resumed run may mix commits,
    and the report says which stage came from which."""
    path = out / "timings.json"
    timings = read_json(path, {})
    # The commit that starts the work is the one that does it: a commit made while a long
    # stage runs must not be credited with it.
    commit, dirty = head_commit()
    started = time.time()
    result = fn()
    timings[stage] = timings.get(stage, 0.0) + time.time() - started
    write_json(path, timings)
    if work:
        prov_path = out / "provenance.json"
        provenance = read_json(prov_path, [])
        provenance.append({"stage": stage, "work": work, "commit": commit, "dirty": dirty,
                           "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "seconds": round(time.time() - started, 1)})
        write_json(prov_path, provenance)
    return result


def data_done(out, name):
    return (out / "data" / name / "meta" / "info.json").exists()


def stage_data(out, cfg, tasks, python, env, video=False):
    for name, extra, episodes in [("train", ["--video"] if video else [], cfg["episodes"]),
                                  ("noisy", ["--noise", "0.5", "--seed", "7", "--max-steps", "150"],
                                   cfg["noisy_episodes"])]:
        if data_done(out, name):
            continue
        run([python, HERE / "generate.py", "--out", out / "data" / name, "--tasks", ",".join(tasks), "--episodes", episodes,
             *extra], env=env)


def subset_manifest(out, owners):
    from generate import instruction

    lines = ['name = "metaworld-mt50-run"', 'benchmark = "Meta-World MT50"',
             f"task_count = {sum(len(t) for _, t in owners)}", ""]
    for name, tasks in owners:
        header = "[server]" if name == "server" else "[[clients]]"
        lines.append(header)
        if name != "server":
            lines.append(f"name = {json.dumps(name)}")
        lines.append("tasks = [" + ", ".join(json.dumps(instruction(t)) for t in tasks) + "]")
        lines.append("")
    path = out / "manifest.toml"
    path.write_text("\n".join(lines))
    return path


def simulate_config(out, cfg, methods, seed=0):
    text = (ROOT / "configs" / "simulate" / "builtin.toml").read_text()
    model = ROOT / "configs" / "models" / "tiny-metaworld.toml"
    text = re.sub(r'^model = .*$', f'model = {json.dumps(str(model))}', text, flags=re.M)
    text = re.sub(r'^methods = .*$', "methods = " + json.dumps(methods), text, flags=re.M)
    for key in ["rounds", "local_steps", "server_steps"]:
        text = re.sub(rf"^{key} = .*$", f"{key} = {cfg[key]}", text, flags=re.M)
    # Keys builtin.toml leaves at their defaults, placed in their sections.
    if "router_lr_scale" in cfg:
        text = re.sub(r"^(lambda_aux = .*)$", rf"\1\nrouter_lr_scale = {cfg['router_lr_scale']}", text, flags=re.M)
    if "router_warmup_steps" in cfg:
        warmup = f"router_warmup_steps = {cfg['router_warmup_steps']}"
        if cfg.get("router_assignment_steps"):
            warmup += f"\nrouter_assignment_steps = {cfg['router_assignment_steps']}"
        text = re.sub(r"^(fard_warmup_rounds = .*)$", rf"\1\n{warmup}", text, flags=re.M)
    text = re.sub(r"^seed = .*$", f"seed = {seed}", text, flags=re.M)
    text = re.sub(r"^min_participants = .*$", "min_participants = 8", text, flags=re.M)
    path = out / "simulate.toml"
    path.write_text(text)
    return path


def rounds_of(out, row):
    log_file = out / "run" / row / "rounds.jsonl"
    if not log_file.exists():
        return []
    return [json.loads(l) for l in log_file.read_text().splitlines() if l.strip()]


def note(record, key):
    for k, v in record.get("notes", []):
        if k == key:
            return v
    return None


def safetensors_arrays(path, suffix):
    """The f32 tensors of a safetensors file whose names end with `suffix` (numpy only)."""
    import struct

    import numpy as np

    blob = path.read_bytes()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8:8 + n])
    return {k: np.frombuffer(blob[8 + n + v["data_offsets"][0]:8 + n + v["data_offsets"][1]], dtype="<f4")
            for k, v in header.items() if k != "__metadata__" and k.endswith(suffix)}


def report(out, cfg, rows, owners, profile, video=False, seed=0, rows_flag=None):
    """DIR/results.md with success-coverage.png, success.png, curves.png, routing.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim = json.loads((out / "run" / "report.json").read_text())
    comm = {m["method"]: m for m in sim["methods"]}
    tasks = [t for _, ts in owners for t in ts]
    rate = {row: {r["task"]: r["successes"] / r["trials"] for r in res} for row, res in rows.items()}
    timings = read_json(out / "timings.json", {})
    commit, dirty = head_commit()
    provenance = read_json(out / "provenance.json", [])
    lines = ["# Meta-World MT50 under the task-silo protocol", ""]
    flags = (f" --profile {profile}" if profile != "full" else "") + (" --video" if video else "")
    if cfg.get("router_assignment_steps"):
        flags += f" --router-assignment-steps {cfg['router_assignment_steps']}"
    if seed:
        flags += f" --seed {seed}"
    if rows_flag:
        flags += f" --rows {rows_flag}"
    lines += [f"Produced by `MUJOCO_GL=osmesa python bench/metaworld/run.py --out DIR{flags}` at "
              f"commit `{commit}`{' (with uncommitted changes)' if dirty else ''}; "
              f"wall time {sum(timings.values()) / 60:.1f} min (" +
              ", ".join(f"{k} {v / 60:.1f}" for k, v in timings.items()) + " min).", ""]
    if provenance:
        lines += ["Which commit produced each stage (`provenance.json` of the run directory; a resumed run "
                  "lists every invocation that did work):", "", "| stage | work | commit | finished | seconds |",
                  "|---|---|---|---|---|"]
        lines += [f"| {p['stage']} | {p['work']} | `{p['commit'][:10]}`{' (dirty)' if p['dirty'] else ''} | "
                  f"{p['finished']} | {p['seconds']:.0f} |" for p in provenance]
        lines += [""]
    lines += ["Settings: " + ", ".join(f"{k} = {v}" for k, v in cfg.items()) + ".", "",
              f"Reductions from the paper's schedule (RoboTwin 2.0 protocol): {cfg['rounds']} rounds instead of 100, "
              f"{cfg['local_steps']} local and {cfg['server_steps']} server steps per round instead of 500, LoRA rank "
              f"{sim['config']['lora']['rank']} on the tiny world-action model "
              "(`configs/models/tiny-metaworld.toml`) instead of InternVLA-A1-3B, 64×64 views, "
              f"{cfg['trials']} trials per task instead of 100, episodes cut at {cfg['max_steps']} steps; "
              f"{cfg['episodes']} clean demonstrations per task (training variations, seed 0) and "
              f"{cfg['noisy_episodes']} noisy ones (action noise 0.5, seed 7) for the base.", "",
              "Seeds: demonstrations 0 (clean) and 7 (noisy corpus), simulation config seed "
              f"{sim['config'].get('seed')}, evaluation variations `MT1(task, seed=1000)` (disjoint from the "
              "generator's), one training run per method.", ""]
    def overall(row):
        rs = [rate[row].get(t, 0.0) for t in tasks]
        return 100 * sum(rs) / len(rs)

    thresholds = (0.8, 0.9, 0.95, 1.0)
    lines += ["## Overall", "",
              "| method | overall | tasks ≥80 % | ≥90 % | ≥95 % | 100 % | MiB / round / client | trainable client params | train s |",
              "|---|---|---|---|---|---|---|---|---|"]
    coverage = {}
    for row in rows:
        rs = [rate[row].get(t, 0.0) for t in tasks]
        coverage[row] = [sum(r >= th for r in rs) for th in thresholds]
        c = comm.get(row, {})
        lines.append(f"| {row} | {overall(row):.1f} % | " + " | ".join(map(str, coverage[row])) +
                     f" | {c.get('mib_per_round', 0):.3f} | {c.get('trainable_client_params', 0):,} | "
                     f"{c.get('train_seconds', 0):.0f} |")
    peak = sim.get("peak_rss_mib")
    lines += ["", f"Peak resident memory of the whole simulation process (every method, one after another): "
              f"{peak:.0f} MiB." if peak else "", "",
              "![success](success.png) ![coverage](success-coverage.png)", ""]
    # RoboFL is the row every other is compared with, in the paired and the held-out tables.
    reference = "mosaic-fard-pcea" if "mosaic-fard-pcea" in rows else None
    if len(rows) > 1 and all("outcomes" in r for res in rows.values() for r in res):
        lines += ["## Paired comparison", "", *paired.comparison_lines(rows, tasks, reference or next(iter(rows))), ""]
    if (out / "probe" / "probe.json").exists():
        lines += ["## Routing probe", "", "`robofl probe` on each MoSAIC method's last server MoE checkpoint, on every "
                  "task's held-out demonstrations (the whole report, with per-layer usage heatmaps, forced-expert losses, "
                  "FARD reliability and PCEA weights per round: [probe.md](probe/probe.md)).", "",
                  *coupling.report_lines(out / "probe" / "probe.json", out / "coupling.png")]
    held = paired.held_out_lines(sim, owners)
    if held:
        lines += ["## Held-out action error per silo (offline)", "",
                  "Mean squared error of the sampled action chunk against the recorded one on each task's held-out "
                  "clean demonstrations (training variations, never trained on), in normalized action units, with the "
                  "adapter each owner is deployed; `robofl simulate --dataset`. Lower is better; no simulator noise.",
                  "", *held, ""]
        versus = paired.held_out_comparison_lines(sim, reference) if reference else []
        if versus:
            lines += ["Paired by task (each task's error under RoboFL minus under the other row; negative: RoboFL's "
                      "actions are closer), 95 % bootstrap interval over the tasks; **bold** where it excludes 0:", "",
                      *versus, ""]
    ablation = [r for r in ["fedavg", "fedmoe", "mosaic", "mosaic-fard", "mosaic-fard-pcea"] if r in rows]
    lines += ["## MoSAIC ablation", "", "| method | FARD | PCEA | overall | tasks ≥80 % |", "|---|---|---|---|---|"]
    for row in ablation:
        fard = "yes" if row.startswith("mosaic-fard") else ("—" if not row.startswith("mosaic") else "no")
        pcea = "yes" if row == "mosaic-fard-pcea" else ("—" if not row.startswith("mosaic") else "no")
        lines.append(f"| {row} | {fard} | {pcea} | {overall(row):.1f} | {coverage[row][0]} |")

    def owner_rate(row, name):
        ts = dict(owners)[name]
        return 100 * sum(rate[row].get(t, 0) for t in ts) / len(ts)

    names = [n for n, _ in owners]
    lines += ["", "## Per silo (success %)", "", "| method | " + " | ".join(names) + " |",
              "|---|" + "---|" * len(names)]
    for row in rows:
        lines.append(f"| {row} | " + " | ".join(f"{owner_rate(row, n):.0f}" for n in names) + " |")
    lines += ["", "## Per task (success %)", "", "| task | owner | " + " | ".join(rows) + " |",
              "|---|---|" + "---|" * len(rows)]
    for name, ts in owners:
        for t in ts:
            lines.append(f"| {t} | {name} | " + " | ".join(f"{100 * rate[r].get(t, 0):.0f}" for r in rows) + " |")

    # Per-round curves and the routing evidence of the MoSAIC server.
    recs = {row: rounds_of(out, row) for row in rows}
    lines += ["", "## Per round", "", "| method | round | participants | mean client action loss | server loss |",
              "|---|---|---|---|---|"]
    for row, rs in recs.items():
        for r in rs:
            client = sum(m["mean_action_loss"] for _, m in r["client_metrics"]) / max(1, len(r["client_metrics"]))
            lines.append(f"| {row} | {r['round']} | {len(r['participants'])} | {client:.4f} | {r['server_mean_loss']:.4f} |")
    routing = {row: [(r["round"], json.loads(note(r, "routing_entropy")), json.loads(note(r, "expert_usage")))
                     for r in rs if note(r, "routing_entropy")] for row, rs in recs.items()}
    routing = {k: v for k, v in routing.items() if v}
    if routing:
        groups = sorted(next(iter(routing.values()))[-1][1])
        lines += ["", "## Routing evidence (MoSAIC server, last round)", "",
                  "Mean token entropy of the dense router distribution divided by ln E (1: uniform over the E "
                  "experts, 0: one expert), per layer and path, over the server's refinement steps:", "",
                  "| method | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
        for row, rs in routing.items():
            lines.append(f"| {row} | " + " | ".join(f"{rs[-1][1].get(g, float('nan')):.3f}" for g in groups) + " |")
        lines += ["", "Expert usage (mean dense probability per expert slot = client) in the last round:", ""]
        for row, rs in routing.items():
            usage = rs[-1][2]
            k = len(next(iter(usage.values())))
            lines += [f"{row}:", "", "| group | " + " | ".join(f"e{e}" for e in range(k)) + " |",
                      "|---|" + "---|" * k]
            for g in groups:
                lines.append(f"| {g} | " + " | ".join(f"{v:.3f}" for v in usage[g]) + " |")
            lines.append("")
        fig, ax = plt.subplots(figsize=(5, 3))
        for row, rs in routing.items():
            ax.plot([r for r, _, _ in rs], [sum(h.values()) / len(h) for _, h, _ in rs], marker="o", label=row)
        ax.set_xlabel("round")
        ax.set_ylabel("mean normalized routing entropy")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "routing.png", dpi=120)
        lines += ["![routing entropy per round](routing.png)", ""]
    weights = [(r["round"], note(r, "adaptive_weights")) for r in recs.get("forgevla", []) if note(r, "adaptive_weights")]
    if weights:
        lines += ["ForgeVLA-style adaptive aggregation weights (client:weight, smoothed angle):", ""]
        lines += [f"- round {r}: {w}" for r, w in weights] + [""]
    gate_rows = []
    for row in ["fedmoe", "fedvla"]:
        for r in recs.get(row, []):
            usage = note(r, "client_expert_usage")
            if usage:
                per_client = [sum(float(x) for x in part.split(":")[1].split("/")) for part in usage.split()]
                gate_rows.append((row, r["round"], sum(per_client) / len(per_client), min(per_client), max(per_client)))
    if gate_rows:
        lines += ["Experts a routed client's tokens activate (sum over its experts of the share of tokens that used "
                  "each; FedMoE: top-k of the experts it holds, fedvla: dual gate admitting 1 to k of all E), mean over clients "
                  "(min–max):", "", "| method | round | experts per token | min | max |", "|---|---|---|---|---|"]
        lines += [f"| {row} | {rnd} | {m:.2f} | {lo:.2f} | {hi:.2f} |" for row, rnd, m, lo, hi in gate_rows] + [""]
    deployed = out / "run" / "fedvla" / "deployment" / "server.safetensors"
    if deployed.exists():
        import numpy as np

        gates = safetensors_arrays(deployed, ".experts.router.expert_gate")
        if gates:
            tau = 1.0 / (1.0 + np.exp(-np.concatenate(list(gates.values()))))
            lines += [f"Dual-gate thresholds τ = σ(g) of the deployed fedvla adapter ({tau.size} thresholds, "
                      f"{len(gates)} modules × {tau.size // len(gates)} experts; they start at 1/E = "
                      f"{1 / (tau.size // len(gates)):.4f}): min {tau.min():.4f}, mean {tau.mean():.4f}, "
                      f"max {tau.max():.4f}.", ""]
    curves = {row: [(r["round"], sum(m["mean_action_loss"] for _, m in r["client_metrics"]) /
                     max(1, len(r["client_metrics"])), r["server_mean_loss"]) for r in rs] for row, rs in recs.items() if rs}
    if curves:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3))
        for row, pts in curves.items():
            a1.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=row)
            a2.plot([p[0] for p in pts], [p[2] for p in pts], marker="o", label=row)
        a1.set_title("mean client action loss")
        a2.set_title("server loss")
        for a in (a1, a2):
            a.set_xlabel("round")
        a2.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "curves.png", dpi=120)
        lines += ["![per-round curves](curves.png)", ""]
    lines += ["## Commands", "", "Run by this invocation (earlier invocations of a resumed run are in their logs):", "",
              "```", *COMMANDS, "```", ""]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.bar(list(rows), [overall(r) for r in rows])
    ax.set_ylabel("success %")
    ax.set_title("Meta-World MT50 task silos: overall success")
    plt.xticks(rotation=30, ha="right")
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=120)
    fig, ax = plt.subplots(figsize=(9, 3))
    width = 0.8 / len(thresholds)
    for i, th in enumerate(thresholds):
        ax.bar([j + i * width for j in range(len(rows))], [coverage[r][i] for r in rows], width,
               label=f"≥{int(th * 100)} %")
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(rows))], list(rows), rotation=30, ha="right")
    ax.set_ylabel("tasks")
    ax.set_title("success-threshold coverage")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "success-coverage.png", dpi=120)


def publish(out, stem):
    """Copy the report, its figures and its per-trial outcomes to docs/results/STEM*."""
    import shutil
    target = ROOT / "docs" / "results"
    target.mkdir(parents=True, exist_ok=True)
    text = (out / "results.md").read_text()
    for png in ["success.png", "success-coverage.png", "curves.png", "routing.png", "coupling.png"]:
        if (out / png).exists():
            shutil.copy(out / png, target / f"{stem}-{png}")
            text = text.replace(f"({png})", f"({stem}-{png})")
    probe = out / "probe" / "probe.md"
    if probe.exists():
        probe_text = probe.read_text()
        for png in sorted((out / "probe").glob("*.png")):
            shutil.copy(png, target / f"{stem}-probe-{png.name}")
            probe_text = probe_text.replace(f"({png.name})", f"({stem}-probe-{png.name})")
        (target / f"{stem}-probe.md").write_text(probe_text)
        text = text.replace("(probe/probe.md)", f"({stem}-probe.md)")
    (target / f"{stem}.md").write_text(text)
    paired.write_trials(out, target / f"{stem}-trials.json")
    log(f"published {target / f'{stem}.md'} and its per-trial outcomes, {stem}-trials.json")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--profile", choices=sorted(PROFILES), default="full")
    ap.add_argument("--quick", action="store_true", help="the same as --profile quick")
    ap.add_argument("--robofl", default=str(ROOT / "target" / "release" / "robofl"))
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="evaluation jobs at a time (default: one per core)")
    ap.add_argument("--rows", help="comma-separated rows to train, evaluate and report (default: base and every method)")
    ap.add_argument("--seed", type=int, default=0,
                    help="the training seed (simulate's `seed`: client initialisation, batches, dropout, noise); "
                         "another seed in another DIR repeats the training to measure its variance; only seed 0 publishes")
    ap.add_argument("--router-assignment-steps", type=int, default=0,
                    help="a study outside the paper: of each round's router warm-up steps, this many first add "
                         "router assignment (simulate's mosaic.router_assignment_steps; powered profile only; "
                         "such a run never publishes)")
    ap.add_argument("--no-publish", action="store_true", help="do not copy a full run's report to docs/results/")
    ap.add_argument("--video", action="store_true",
                    help="write the clients' training data with AV1 video cameras (lerobot's default) and train from it")
    args = ap.parse_args()
    profile = "quick" if args.quick else args.profile
    cfg, methods = PROFILES[profile]
    rows_wanted = ["base", *methods]
    if args.rows:
        rows_wanted = [r.strip() for r in args.rows.split(",") if r.strip()]
        unknown = [r for r in rows_wanted if r not in ["base", *methods]]
        if unknown:
            ap.error(f"--rows: {', '.join(unknown)} not among base, {', '.join(methods)}")
        if not any(r in methods for r in rows_wanted):
            ap.error("--rows: name at least one method (the report reads the training's report.json)")
    if args.seed < 0:
        ap.error("--seed must be at least 0")
    if args.workers < 1:
        ap.error("--workers must be at least 1")
    if args.router_assignment_steps:
        warmup = cfg.get("router_warmup_steps", 0)
        if not 0 < args.router_assignment_steps <= warmup:
            ap.error(f"--router-assignment-steps must be between 1 and the profile's router warm-up "
                     f"({warmup} steps{'' if warmup else ': use --profile powered'})")
        cfg = dict(cfg, router_assignment_steps=args.router_assignment_steps)
    out = Path(args.out).resolve()
    (out / "eval").mkdir(parents=True, exist_ok=True)
    python = sys.executable
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    owners = [(n, ts[: cfg["tasks_per_silo"]] if cfg["tasks_per_silo"] else ts) for n, ts in silos()]
    tasks = [t for _, ts in owners for t in ts]
    log(f"stage data: {len(tasks)} tasks")
    missing_data = [n for n in ["train", "noisy"] if not data_done(out, n)]
    timed(out, "data", lambda: stage_data(out, cfg, tasks, python, env, args.video), ", ".join(missing_data))
    log("stage base")
    if not (out / "base" / "base.safetensors").exists():
        timed(out, "base", lambda: run([args.robofl, "pretrain", "--model", ROOT / "configs" / "models" / "tiny-metaworld.toml",
                                        "--out", out / "base", "--dataset", out / "data" / "noisy", "--steps",
                                        cfg["pretrain_steps"]]), "base")
    log("stage train")
    manifest = subset_manifest(out, owners)
    # Train what the report will show: the methods among --rows (all of them by default),
    # and those an earlier invocation trained, so report.json keeps them. Each method's
    # outcome depends on its own name and the config only, so a subset trains alike.
    trained = [m for m in methods if m in rows_wanted or (out / "run" / m / "result.json").exists()]
    untrained = [m for m in trained if not (out / "run" / m / "result.json").exists()]
    if trained and (untrained or not (out / "run" / "report.json").exists()):
        timed(out, "train", lambda: run([args.robofl, "simulate", "--config", simulate_config(out, cfg, trained, args.seed),
                                         "--dataset", out / "data" / "train", "--manifest", manifest, "--base",
                                         out / "base", "--out", out / "run"]), ", ".join(untrained))
    if any(m.startswith("mosaic") for m in trained) and not (out / "probe" / "probe.md").exists():
        log("stage probe")
        timed(out, "probe", lambda: run([args.robofl, "probe", out / "run", "--out", out / "probe"]), "probe")
    log("stage eval")
    pending = [r for r in rows_wanted if any(not (out / "eval" / r / f"{t}.json").exists() for t in tasks)]
    rows = timed(out, "eval", lambda: paired.evaluate_rows(out, args.robofl, python, env, rows_wanted, owners, cfg,
                                                           args.workers, log), ", ".join(pending))
    log("stage report")
    report(out, cfg, rows, owners, profile, args.video, args.seed, args.rows)
    if (profile != "quick" and not args.no_publish and not args.rows and args.seed == 0
            and not args.router_assignment_steps):
        publish(out, "metaworld-mt50" if profile == "full" else f"metaworld-mt50-{profile}")
    print((out / "results.md").read_text())


if __name__ == "__main__":
    main()
