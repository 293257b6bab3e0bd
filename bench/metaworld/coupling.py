"""What the report draws from `robofl probe`'s probe.json: routing by owner in brief, and
the paper's route-to-action coupling scatter (route displacement of the action routers
against action displacement, per method and probe)."""

import json


def mean(values):
    values = list(values)
    return sum(values) / len(values) if values else float("nan")


def routing_summary(probe):
    """{method: (action entropy, action owner top-1, action owner usage, all-path entropy)}
    over the client families, mean over the action-path groups (every path for the last)."""
    out = {}
    for method, p in probe.items():
        routing = p["routing"]
        clients = [(i, slot) for i, slot in enumerate(routing["slots"]) if slot is not None]
        act = [g for name, g in routing["groups"].items() if name.endswith(".act")]
        every = list(routing["groups"].values())
        out[method] = (mean(g[i]["entropy"] for g in act for i, _ in clients),
                       mean(g[i]["top1"][slot] for g in act for i, slot in clients),
                       mean(g[i]["usage"][slot] for g in act for i, slot in clients),
                       mean(g[i]["entropy"] for g in every for i, _ in clients))
    return out


def coupling_points(probe):
    """[(method, probe name, action-router route displacement, action displacement)]."""
    points = []
    for method, p in probe.items():
        for c in p["coupling"]:
            act = [v for k, v in c["route"].items() if k.endswith(".act")]
            points.append((method, c["probe"], mean(act), c["action"]))
    return points


def report_lines(probe_path, figure_path):
    """Markdown for results.md, and the scatter written to `figure_path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probe = json.loads(probe_path.read_text())
    experts = next(iter(probe.values()))["routing"]["experts"]
    lines = [f"Over the client families' held-out frames, mean over the action-path routers (E = {experts}; "
             f"uniform: entropy 1, owner share 1/E = {1 / experts:.3f}):", "",
             "| method | action entropy | owner top-1 | owner usage | entropy, every path |", "|---|---|---|---|---|"]
    for method, (ent, top1, usage, every) in routing_summary(probe).items():
        lines.append(f"| {method} | {ent:.3f} | {top1:.3f} | {usage:.3f} | {every:.3f} |")
    points = coupling_points(probe)
    lines += ["", "Coupling probes (route displacement: mean total-variation distance of the action routers' "
              "mixing weights; action displacement: RMS difference of the sampled chunk, same noise):", "",
              "| method | probe | route displacement | action displacement |", "|---|---|---|---|"]
    lines += [f"| {m} | {name} | {route:.3f} | {action:.3f} |" for m, name, route, action in points]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    markers = {"instruction-swap": "o", "uniform-action-router": "s", "scrambled-action-router": "^"}
    colours = {m: f"C{i}" for i, m in enumerate(probe)}
    for m, name, route, action in points:
        ax.scatter(route, action, marker=markers.get(name, "x"), color=colours[m])
    for m, c in colours.items():
        ax.scatter([], [], color=c, label=m)
    for name, marker in markers.items():
        ax.scatter([], [], marker=marker, color="grey", label=name)
    ax.set_xlabel("action-router route displacement (TV)")
    ax.set_ylabel("action displacement (RMS)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(figure_path, dpi=120)
    plt.close(fig)
    lines += ["", f"![route-to-action coupling]({figure_path.name})", ""]
    return lines
