"""Independent reference values for FARD, the load-balancing loss and PCEA
(paper, Method §FARD, §PCEA, MoSAIC objective). Run:

    python3 tests/reference/federation.py > tests/reference/federation.out

The Rust tests in crates/robofl-adapters/tests/federation_math.rs hard-code these inputs
and compare against the printed values.
"""
import numpy as np

np.set_printoptions(precision=10, suppress=False)
FLOOR = 1e-8


def ln(x):
    return np.log(np.maximum(x, FLOOR))


def entropy(p):
    return -(p * ln(p)).sum(-1)


def js(p, q):
    m = 0.5 * (p + q)
    return 0.5 * (p * (ln(p) - ln(m))).sum(-1) + 0.5 * (q * (ln(q) - ln(m))).sum(-1)


def teacher(qu, qg):
    root = np.sqrt(qu * qg)
    a = root.sum(-1)
    t = root / a[:, None]
    e = qu.shape[-1]
    r = a * np.maximum(0.0, 1.0 - entropy(t) / np.log(e))
    return t, a, r


QU = np.array([[0.70, 0.10, 0.10, 0.10], [0.25, 0.25, 0.25, 0.25], [0.05, 0.05, 0.60, 0.30]])
QG = np.array([[0.60, 0.20, 0.10, 0.10], [0.40, 0.30, 0.20, 0.10], [0.10, 0.10, 0.50, 0.30]])
QA = np.array([[0.10, 0.20, 0.30, 0.40], [0.25, 0.25, 0.25, 0.25], [0.20, 0.10, 0.40, 0.30]])

t, a, r = teacher(QU, QG)
j = js(t, QA)
print("teacher", t.flatten().tolist())
print("agreement", a.tolist())
print("reliability", r.tolist())
print("js", j.tolist())
terms = r * j
print("terms", terms.tolist())
# triplet 1 valid [1,1,0]; triplet 2 valid [0,0,0] (skipped); triplet 3 valid [1,0,1]
m1 = terms[[0, 1]].mean()
m3 = terms[[0, 2]].mean()
print("fard_loss", (m1 + m3) / 2)

# Switch load balancing: probs (B=2, T=3, E=4), token mask, top-k 2
P = np.array(
    [
        [[0.4, 0.3, 0.2, 0.1], [0.1, 0.2, 0.3, 0.4], [0.25, 0.35, 0.15, 0.25]],
        [[0.7, 0.1, 0.1, 0.1], [0.2, 0.5, 0.22, 0.08], [0.3, 0.3, 0.2, 0.2]],
    ]
)
V = np.array([[1, 1, 0], [1, 1, 1]], dtype=bool)
rows = P.reshape(-1, 4)[V.reshape(-1)]
mean_prob = rows.mean(0)
k = 2
counts = np.zeros(4)
for row in rows:
    counts[np.argsort(-row, kind="stable")[:k]] += 1
share = counts / (len(rows) * k)
print("load_balance", 4 * (share * mean_prob).sum())

# PCEA: two observed triplets, one empty
def g(qu, qg, qa):
    return ((np.sqrt(qu) + np.sqrt(qg) + np.sqrt(qa)) / 3.0) ** 2

s1 = g(QU[0], QG[0], QA[0]) + g(QU[1], QG[1], QA[1])
s2 = g(QU[2], QG[2], QA[2])
n1, n2 = 2, 1
w1, w2 = s1 / s1.sum(), s2 / s2.sum()
a1, a2 = s1.sum() / n1, s2.sum() / n2
wbar = (a1 * w1 + a2 * w2) / (a1 + a2)
def mid(w):
    raw = (np.sqrt(w) + np.sqrt(wbar)) ** 2
    return raw / raw.sum()
print("pcea_sums_1", s1.tolist())
print("pcea_agreement", [float(a1), float(a2)])
print("pcea_global", wbar.tolist())
print("pcea_tilde_1", mid(w1).tolist())
print("pcea_tilde_2", mid(w2).tolist())
