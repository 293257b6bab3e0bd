"""The Meta-World MT50 task-silo benchmark end to end, resumable stage by stage.

    python run.py --out DIR [--quick] [--robofl target/release/robofl]

Stages (each skipped when its output is already in DIR, so an interrupted run loses at
most the stage it was in; `robofl simulate` itself resumes per round):

1. data   — clean expert demonstrations (training variations, seed 0) and the weaker
            pretraining corpus (action noise 0.5, seed 7), both LeRobot v3.0;
2. base   — `robofl pretrain` on the weaker corpus, every weight trainable, then frozen;
3. train  — `robofl simulate` on the clean data under the MT50 silo manifest, every method;
4. eval   — for the base and every method, one `robofl serve` per task owner (client k's
            personalized adapter, or the global adapter) and `evaluate.py` on that owner's
            tasks, held-out variations (seed 1000);
5. report — DIR/results.md and DIR/success.png.

`--quick` keeps one task per silo (9 tasks) and shrinks episodes, steps, rounds and trials
to finish in minutes; the full settings are listed in DIR/results.md next to the results.
"""

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
METHODS = ["centralized", "fedavg", "fedmoe", "fedvla", "forgevla", "mosaic", "mosaic-fard", "mosaic-fard-pcea"]

FULL = dict(tasks_per_silo=None, episodes=20, noisy_episodes=5, pretrain_steps=2000, rounds=4, local_steps=40,
            server_steps=40, trials=10, max_steps=200)
QUICK = dict(tasks_per_silo=1, episodes=5, noisy_episodes=3, pretrain_steps=300, rounds=2, local_steps=20,
             server_steps=20, trials=2, max_steps=120)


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


def run(cmd, **kw):
    log(" ".join(str(c) for c in cmd))
    subprocess.run([str(c) for c in cmd], check=True, **kw)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stage_data(out, cfg, tasks, python, env):
    for name, extra, episodes in [("train", [], cfg["episodes"]),
                                  ("noisy", ["--noise", "0.5", "--seed", "7", "--max-steps", "150"],
                                   cfg["noisy_episodes"])]:
        target = out / "data" / name
        if (target / "meta" / "info.json").exists():
            continue
        run([python, HERE / "generate.py", "--out", target, "--tasks", ",".join(tasks), "--episodes", episodes,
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


def simulate_config(out, cfg):
    text = (ROOT / "configs" / "simulate" / "builtin.toml").read_text()
    model = ROOT / "configs" / "models" / "tiny-metaworld.toml"
    text = re.sub(r'^model = .*$', f'model = {json.dumps(str(model))}', text, flags=re.M)
    text = re.sub(r'^methods = .*$', "methods = " + json.dumps(METHODS), text, flags=re.M)
    for key in ["rounds", "local_steps", "server_steps"]:
        text = re.sub(rf"^{key} = .*$", f"{key} = {cfg[key]}", text, flags=re.M)
    text = re.sub(r"^min_participants = .*$", "min_participants = 8", text, flags=re.M)
    path = out / "simulate.toml"
    path.write_text(text)
    return path


def evaluate(out, robofl, python, env, row, owners, cfg):
    target = out / "eval" / f"{row}.json"
    if target.exists():
        return json.loads(target.read_text())
    results = []
    for k, (name, tasks) in enumerate(owners):
        adapter = []
        if row != "base":
            deployment = out / "run" / row / "deployment"
            own = deployment / f"client_{k}.safetensors"
            adapter = ["--adapter", own if name != "server" and own.exists() else deployment / "server.safetensors"]
        port = free_port()
        server = subprocess.Popen([str(robofl), "serve", "--base", str(out / "base"), *map(str, adapter),
                                   "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            server.stdout.readline()
            proc = subprocess.run([str(python), str(HERE / "evaluate.py"), "--port", str(port), "--tasks",
                                   ",".join(tasks), "--trials", str(cfg["trials"]), "--max-steps", str(cfg["max_steps"])],
                                  check=True, capture_output=True, text=True, env=env, cwd=HERE)
        finally:
            server.kill()
            server.wait()
        for line in proc.stdout.splitlines():
            r = json.loads(line)
            r["owner"] = name
            results.append(r)
        log(f"{row} / {name}: " + ", ".join(f"{r['task']} {r['successes']}/{r['trials']}" for r in results[-len(tasks):]))
    tmp = target.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1))
    tmp.rename(target)
    return results


def report(out, cfg, rows, owners, seconds):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim = json.loads((out / "run" / "report.json").read_text())
    comm = {m["method"]: m for m in sim["methods"]}
    tasks = [t for _, ts in owners for t in ts]
    rate = {row: {r["task"]: r["successes"] / r["trials"] for r in res} for row, res in rows.items()}
    lines = ["# Meta-World MT50 under the task-silo protocol", ""]
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    lines += [f"Produced by `python bench/metaworld/run.py --out {out}{' --quick' if cfg is QUICK else ''}` at commit "
              f"`{commit}`; wall time {seconds / 60:.1f} min.", "",
              "Settings: " + ", ".join(f"{k} = {v}" for k, v in cfg.items()) +
              " (paper: 100 rounds of 500 local and 500 server steps, 100 trials per task).", ""]
    lines += ["| method | overall | ≥80 % | ≥90 % | ≥95 % | 100 % | MiB / round | client params | train s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        rs = [rate[row].get(t, 0.0) for t in tasks]
        overall = 100 * sum(rs) / len(rs)
        cov = [sum(r >= th for r in rs) for th in (0.8, 0.9, 0.95, 1.0)]
        c = comm.get(row, {})
        lines.append(f"| {row} | {overall:.1f} % | " + " | ".join(map(str, cov)) +
                     f" | {c.get('mib_per_round', 0):.3f} | {c.get('trainable_client_params', 0)} | {c.get('train_seconds', 0):.0f} |")
    lines += ["", "Per task (success %):", "", "| task | owner | " + " | ".join(rows) + " |",
              "|---|---|" + "---|" * len(rows)]
    for name, ts in owners:
        for t in ts:
            lines.append(f"| {t} | {name} | " + " | ".join(f"{100 * rate[r].get(t, 0):.0f}" for r in rows) + " |")
    # Per task owner (silo), and the MoSAIC ablation next to FedAvg and FedMoE.
    def owner_rate(row, name):
        ts = dict(owners)[name]
        return 100 * sum(rate[row].get(t, 0) for t in ts) / len(ts)

    names = [n for n, _ in owners]
    lines += ["", "Per silo (success %):", "", "| method | " + " | ".join(names) + " |",
              "|---|" + "---|" * len(names)]
    for row in rows:
        lines.append(f"| {row} | " + " | ".join(f"{owner_rate(row, n):.0f}" for n in names) + " |")
    ablation = [r for r in ["fedavg", "fedmoe", "mosaic", "mosaic-fard", "mosaic-fard-pcea"] if r in rows]
    lines += ["", "MoSAIC ablation (overall success %, FARD, PCEA):", "", "| method | FARD | PCEA | overall |",
              "|---|---|---|---|"]
    for row in ablation:
        rs = [rate[row].get(t, 0.0) for t in tasks]
        fard = "yes" if row.startswith("mosaic-fard") else ("—" if not row.startswith("mosaic") else "no")
        pcea = "yes" if row == "mosaic-fard-pcea" else ("—" if not row.startswith("mosaic") else "no")
        lines.append(f"| {row} | {fard} | {pcea} | {100 * sum(rs) / len(rs):.1f} |")
    # Per-round training curves from each method's rounds.jsonl.
    curves = {}
    for row in rows:
        log_file = out / "run" / row / "rounds.jsonl"
        if log_file.exists():
            recs = [json.loads(l) for l in log_file.read_text().splitlines() if l.strip()]
            curves[row] = [(r["round"], sum(m["mean_action_loss"] for _, m in r["client_metrics"]) /
                            max(1, len(r["client_metrics"])), r["server_mean_loss"]) for r in recs]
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
        lines += ["", "Per-round curves: `curves.png` (mean client action loss, server loss)."]
    peak = sim.get("peak_rss_mib")
    lines += ["", f"Peak resident memory of the simulation: {peak:.0f} MiB." if peak else ""]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(8, 3))
    overall = [100 * sum(rate[r].get(t, 0) for t in tasks) / len(tasks) for r in rows]
    ax.bar(list(rows), overall)
    ax.set_ylabel("success %")
    ax.set_title("Meta-World MT50 task silos")
    plt.xticks(rotation=30, ha="right")
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--robofl", default=str(ROOT / "target" / "release" / "robofl"))
    args = ap.parse_args()
    started = time.time()
    cfg = QUICK if args.quick else FULL
    out = Path(args.out).resolve()
    (out / "eval").mkdir(parents=True, exist_ok=True)
    python = sys.executable
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    owners = [(n, ts[: cfg["tasks_per_silo"]] if cfg["tasks_per_silo"] else ts) for n, ts in silos()]
    tasks = [t for _, ts in owners for t in ts]
    log(f"stage data: {len(tasks)} tasks")
    stage_data(out, cfg, tasks, python, env)
    log("stage base")
    if not (out / "base" / "base.safetensors").exists():
        run([args.robofl, "pretrain", "--model", ROOT / "configs" / "models" / "tiny-metaworld.toml", "--out",
             out / "base", "--dataset", out / "data" / "noisy", "--steps", cfg["pretrain_steps"]])
    log("stage train")
    manifest = subset_manifest(out, owners)
    if not (out / "run" / "report.json").exists():
        run([args.robofl, "simulate", "--config", simulate_config(out, cfg), "--dataset", out / "data" / "train",
             "--manifest", manifest, "--base", out / "base", "--out", out / "run"])
    log("stage eval")
    rows = {row: evaluate(out, args.robofl, python, env, row, owners, cfg) for row in ["base", *METHODS]}
    log("stage report")
    report(out, cfg, rows, owners, time.time() - started)
    print((out / "results.md").read_text())


if __name__ == "__main__":
    main()
