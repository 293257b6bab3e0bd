"""robofl against its PyTorch replica (tiny_model.py), side by side on this machine.

    python compare.py check CASE_DIR            # outputs and losses agree (≤ 1e-5)
    python compare.py time CASE_DIR ROBOFL_BIN  # both, alternating, ratios and peak memory

CASE_DIR holds what `torch_parity export` wrote (robofl's weights, one batch, the flow
times and noise, and robofl's outputs); ROBOFL_BIN is the `torch_parity` example binary
(release). `bench/torch/run.sh` builds both and runs the two in order.
"""

import argparse
import json
import pathlib
import resource
import statistics
import subprocess
import sys
import time
import tomllib

import torch
from safetensors import safe_open
from safetensors.torch import load_file

import tiny_model

CASES = ("pretrain", "lora", "experts")
TOLERANCE = 1e-5


def load_case(case_dir: pathlib.Path, case: str):
    file = case_dir / f"{case}.safetensors"
    tensors = load_file(str(file))
    with safe_open(str(file), "pt") as f:
        meta = f.metadata()
    config = tomllib.loads(meta["model_config"])
    adapter = json.loads(meta["adapter"])
    model = tiny_model.WorldActionModel(config, adapter)
    weights = {k[len("weight.") :]: v for k, v in tensors.items() if k.startswith("weight.")}
    model.load_state_dict(weights, strict=True)
    batch = {k[len("batch.") :]: v for k, v in tensors.items() if k.startswith("batch.")}
    expected = {k[len("expected.") :]: v for k, v in tensors.items() if k.startswith("expected.")}
    return model, batch, expected


def check(case_dir: pathlib.Path) -> int:
    worst = 0.0
    for case in CASES:
        model, batch, expected = load_case(case_dir, case)
        model.eval()
        with torch.no_grad():
            t, noise, actions = batch["t"], batch["noise"], batch["actions"]
            tt = t.view(-1, 1, 1)
            velocity, future = model(batch, actions * (1 - tt) + noise * tt, t)
            loss_action, loss_gen = model.losses(batch, noise, t)
            chunk = model.sample(batch, batch["x1"])
        got = {
            "velocity": velocity,
            "future_latents": future,
            "loss_action": loss_action.reshape(1),
            "loss_gen": loss_gen.reshape(1),
            "chunk": chunk,
        }
        for name, value in got.items():
            diff = (value - expected[name].reshape(value.shape)).abs().max().item()
            worst = max(worst, diff)
            print(f"{case:<9} {name:<15} max |torch - robofl| = {diff:.2e}")
    verdict = "agree" if worst <= TOLERANCE else "DISAGREE"
    print(f"{verdict}: largest difference {worst:.2e} (tolerance {TOLERANCE:.0e})")
    return 0 if worst <= TOLERANCE else 1


def time_torch(case_dir: pathlib.Path, case: str, reps: int, compiled: bool) -> dict:
    """One case in this process: median ms of `reps` steps after 3 warm-up steps."""
    torch.manual_seed(0)
    name = "lora" if case == "sample" else case
    model, batch, _ = load_case(case_dir, name)
    times = []
    if case == "sample":
        model.eval()
        sample = torch.compile(model.sample) if compiled else model.sample
        with torch.no_grad():
            for i in range(reps + 3):
                x1 = torch.randn_like(batch["x1"])
                start = time.perf_counter()
                sample(batch, x1)
                if i >= 3:
                    times.append((time.perf_counter() - start) * 1e3)
    else:
        model.train()
        params = []
        for n, p in model.named_parameters():
            p.requires_grad_(tiny_model.trainable(n, case))
            if p.requires_grad:
                params.append(p)
        # robofl's AdamW defaults (robofl_model::optim::OptimConfig), clipping at 1.0.
        opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.01)
        losses = torch.compile(model.losses) if compiled else model.losses
        beta = torch.distributions.Beta(1.5, 1.0)
        for i in range(reps + 3):
            start = time.perf_counter()
            noise = torch.randn_like(batch["actions"])
            t = beta.sample((noise.shape[0],)) * 0.999 + 0.001
            loss_action, loss_gen = losses(batch, noise, t)
            loss = loss_action + tiny_model.LAMBDA_GEN * loss_gen
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            if i >= 3:
                times.append((time.perf_counter() - start) * 1e3)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"case": case, "median_ms": statistics.median(times), "peak_rss_mib": peak}


def run_json(args: list) -> dict:
    done = subprocess.run([str(a) for a in args], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def time_all(case_dir: pathlib.Path, robofl_bin: pathlib.Path, rounds: int, reps: int, compiled: bool) -> None:
    cases = CASES + ("sample",)
    results = {c: {"robofl": [], "eager": [], "compile": []} for c in cases}
    for r in range(rounds):
        for case in cases:
            # Each side in a fresh process, alternating, so that neither warms the other's caches
            # and each reports its own peak memory.
            results[case]["robofl"].append(run_json([robofl_bin, "time", case, reps]))
            me = [sys.executable, __file__, "time-one", case_dir, case, reps]
            results[case]["eager"].append(run_json(me))
            if compiled:
                results[case]["compile"].append(run_json(me + ["--compile"]))
        print(f"round {r + 1} of {rounds} done", file=sys.stderr)
    print(f"tiny preset, batch 32, torch {torch.__version__} with {torch.get_num_threads()} threads; "
          f"medians of {reps} steps per process, median over {rounds} alternating rounds")
    header = "| case | robofl ms | PyTorch eager ms | ratio | robofl peak MiB | PyTorch peak MiB |"
    if compiled:
        header += " torch.compile ms | ratio to compile |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for case in cases:
        rs = results[case]
        ms = {k: statistics.median(x["median_ms"] for x in v) for k, v in rs.items() if v}
        peak = {k: max(x["peak_rss_mib"] for x in v) for k, v in rs.items() if v}
        row = (f"| {case} | {ms['robofl']:.1f} | {ms['eager']:.1f} | {ms['robofl'] / ms['eager']:.2f}× | "
               f"{peak['robofl']:.0f} | {peak['eager']:.0f} |")
        if compiled:
            row += f" {ms['compile']:.1f} | {ms['robofl'] / ms['compile']:.2f}× |"
        print(row)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check")
    c.add_argument("case_dir", type=pathlib.Path)
    t = sub.add_parser("time")
    t.add_argument("case_dir", type=pathlib.Path)
    t.add_argument("robofl_bin", type=pathlib.Path)
    t.add_argument("--rounds", type=int, default=3)
    t.add_argument("--reps", type=int, default=30)
    t.add_argument("--compile", action="store_true", help="also time torch.compile")
    one = sub.add_parser("time-one")
    one.add_argument("case_dir", type=pathlib.Path)
    one.add_argument("case", choices=CASES + ("sample",))
    one.add_argument("reps", type=int)
    one.add_argument("--compile", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.command == "check":
        return check(args.case_dir)
    if args.command == "time-one":
        print(json.dumps(time_torch(args.case_dir, args.case, args.reps, args.compile)))
        return 0
    if args.rounds < 1 or args.reps < 1:
        parser.error("--rounds and --reps must be at least 1")
    time_all(args.case_dir, args.robofl_bin, args.rounds, args.reps, args.compile)
    return 0


if __name__ == "__main__":
    sys.exit(main())
