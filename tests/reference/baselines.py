"""Independent reference values for the ForgeVLA-style baseline's adaptive aggregation
(FedAdp: Wu & Wang, "Fast-convergent federated learning with adaptive weighting", 2021).
Run:

    python3 tests/reference/baselines.py > tests/reference/baselines.out

The Rust test `adaptive_weights_match_the_reference` in
crates/robofl-federation/src/fedavg.rs hard-codes these inputs and compares against the
printed values.
"""
import numpy as np

ALPHA = 5.0


def gompertz(theta):
    return ALPHA * (1.0 - np.exp(-np.exp(-ALPHA * (theta - 1.0))))


def fedadp(global_old, locals_, frames, smoothed, counts):
    deltas = [global_old - x for x in locals_]
    n = np.array(frames, dtype=np.float64)
    g = sum(w * d for w, d in zip(n / n.sum(), deltas))
    angles = []
    for k, d in enumerate(deltas):
        cos = np.dot(g, d) / (np.linalg.norm(g) * np.linalg.norm(d))
        theta = np.arccos(np.clip(cos, -1.0, 1.0))
        t = counts[k] + 1
        angles.append(((t - 1) / t) * smoothed[k] + theta / t)
    angles = np.array(angles)
    w = n * np.exp(gompertz(angles))
    w = w / w.sum()
    new_global = sum(wk * x for wk, x in zip(w, locals_))
    return angles, w, new_global


GLOBAL = np.array([0.5, -0.25, 1.0, 0.0])
LOCALS = [np.array([0.4, -0.2, 0.9, 0.1]), np.array([0.45, -0.3, 1.2, -0.1]), np.array([0.7, 0.1, 0.6, 0.3])]
FRAMES = [10, 30, 20]

# Round 1: nobody has a history.
a1, w1, g1 = fedadp(GLOBAL, LOCALS, FRAMES, [0.0, 0.0, 0.0], [0, 0, 0])
print("round1_angles", a1.tolist())
print("round1_weights", w1.tolist())
print("round1_global", g1.tolist())
# Round 2 from the new global, same locals shifted: clients 0 and 2 only (client 1 silent).
L2 = [LOCALS[0] + 0.05, LOCALS[2] - 0.1]
a2, w2, g2 = fedadp(g1, L2, [FRAMES[0], FRAMES[2]], [a1[0], a1[2]], [1, 1])
print("round2_angles", a2.tolist())
print("round2_weights", w2.tolist())
print("round2_global", g2.tolist())
