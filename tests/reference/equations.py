"""Independent reference values for robofl's equation tests (numpy only).

Run: python3 tests/reference/equations.py  (numpy >= 1.26)
The printed values are pasted into the Rust tests that cite this script; the inputs
below are the same literals those tests use.
"""
import numpy as np

np.set_printoptions(precision=9, floatmode="unique")

# --- Router: renormalised top-k (paper, "Routed Expert Integration") -------------------
p = np.array([[0.1, 0.4, 0.2, 0.3], [0.25, 0.25, 0.3, 0.2]])
k = 2
pi = np.zeros_like(p)
for i, row in enumerate(p):
    idx = np.argsort(-row, kind="stable")[:k]
    pi[i, idx] = row[idx] / row[idx].sum()
print("topk_pi", pi.tolist())

# --- Routed expert integration h(z) = W0 z + gamma sum_e pi_e B_e A_e z ----------------
z = np.array([[0.5, -1.0, 2.0], [1.5, 0.25, -0.5]])            # (N=2, d_in=3)
W0 = np.array([[0.1, 0.2, 0.3], [-0.3, 0.1, 0.0]])             # (d_out=2, d_in=3)
A = np.array([[[0.1, 0.0, -0.2], [0.3, 0.1, 0.0]],
              [[0.0, 0.2, 0.1], [-0.1, 0.0, 0.4]],
              [[0.2, -0.3, 0.0], [0.0, 0.1, 0.1]]])            # (E=3, r=2, d_in=3)
B = np.array([[[1.0, 0.5], [0.0, -1.0]],
              [[0.5, 0.5], [1.0, 0.0]],
              [[-1.0, 0.0], [0.5, 2.0]]])                      # (E=3, d_out=2, r=2)
Wr = np.array([[0.2, -0.1, 0.3], [0.0, 0.4, -0.2], [-0.3, 0.1, 0.1]])  # (E, d_in)
gamma = 32.0 / 2.0
logits = z @ Wr.T
probs = np.exp(logits - logits.max(1, keepdims=True)); probs /= probs.sum(1, keepdims=True)
pi = np.zeros_like(probs)
for i, row in enumerate(probs):
    idx = np.argsort(-row, kind="stable")[:2]
    pi[i, idx] = row[idx] / row[idx].sum()
h = z @ W0.T + gamma * sum(pi[:, e:e+1] * (z @ A[e].T @ B[e].T) for e in range(3))
print("routed_probs", probs.tolist())
print("routed_h", h.tolist())

# --- Router exploration: straight-through Gumbel-softmax top-1 (Jang et al., 2017) ------
# forward: one-hot of argmax(ln p + g); backward: the gradient of y = softmax((ln p + g)/T)
logits = np.array([[0.3, -0.2, 0.9, 0.1], [1.2, 0.4, -0.5, 0.0]])
g = np.array([[0.5, 1.4, -0.3, 0.2], [-0.6, 0.1, 0.4, 0.1]])
T = 0.5
c = np.array([[1.0, -0.5, 2.0, 0.3], [-1.0, 0.7, 0.2, 1.5]])   # L = sum(weights * c)
p = np.exp(logits - logits.max(1, keepdims=True)); p /= p.sum(1, keepdims=True)
s = (np.log(p) + g) / T
y = np.exp(s - s.max(1, keepdims=True)); y /= y.sum(1, keepdims=True)
hard = np.eye(4)[np.argmax(y, 1)]
dL_ds = y * (c - (y * c).sum(1, keepdims=True))                  # softmax Jacobian
dL_dlnp = dL_ds / T
dL_dlogits = dL_dlnp - p * dL_dlnp.sum(1, keepdims=True)           # through ln softmax
print("sampled_top1_hard", hard.tolist())
print("sampled_top1_grad", dL_dlogits.tolist())

# --- Flow matching ------------------------------------------------------------------------
a = np.array([[[0.5, -0.5], [1.0, 0.0]]])                       # (B=1, H=2, A=2)
eps = np.array([[[0.1, 0.2], [-0.3, 0.4]]])
t = 0.25
x_t = (1 - t) * a + t * eps
u = eps - a
pred = np.array([[[0.0, 1.0], [-1.0, 0.5]]])
mask = np.array([[[1.0, 0.0], [1.0, 0.0]]])                     # 1 real action dim
mse = ((pred - u) ** 2 * mask).sum() / mask.sum()
print("fm_x_t", x_t.tolist()); print("fm_u", u.tolist()); print("fm_mse", mse)

# --- Sinusoidal time embedding (pi0 posemb_sincos, min 4e-3, max 4.0) ---------------------
def posemb(t, dim, min_p=4e-3, max_p=4.0):
    frac = np.linspace(0.0, 1.0, dim // 2)
    period = min_p * (max_p / min_p) ** frac
    x = np.outer(t, 1.0 / period * 2 * np.pi)
    return np.concatenate([np.sin(x), np.cos(x)], -1)
print("time_emb", posemb(np.array([0.3, 0.9]), 8).tolist())

# --- Time distribution Beta(1.5, 1) * 0.999 + 0.001 ---------------------------------------
al, be = 1.5, 1.0
mean = al / (al + be); var = al * be / ((al + be) ** 2 * (al + be + 1))
print("time_mean", mean * 0.999 + 0.001, "time_var", var * 0.999 ** 2)

# --- LR schedule: openpi CosineDecaySchedule (optax warmup_cosine_decay_schedule) --------
def lr_at(step, peak=1e-4, end=1e-5, warmup=10, decay=100):
    if step < warmup:
        init = peak / (warmup + 1)
        return init + (peak - init) * step / warmup
    prog = min((step - warmup) / (decay - warmup), 1.0)
    return end + (peak - end) * 0.5 * (1 + np.cos(np.pi * prog))
print("lr", [lr_at(s) for s in [0, 5, 10, 55, 100, 150]])

# --- AdamW (torch.optim.AdamW semantics), two steps ---------------------------------------
pp = np.array([0.5, -1.0, 2.0]); m = np.zeros(3); v = np.zeros(3)
lr, b1, b2, eps_, wd = 1e-2, 0.9, 0.95, 1e-8, 0.01
for step, g in enumerate([np.array([0.1, -0.2, 0.3]), np.array([-0.05, 0.4, 0.1])], start=1):
    pp = pp * (1 - lr * wd)
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    denom = np.sqrt(v) / np.sqrt(1 - b2 ** step) + eps_
    pp = pp - (lr / (1 - b1 ** step)) * m / denom
print("adamw", pp.tolist())

# --- Global-norm clipping (torch.nn.utils.clip_grad_norm_) --------------------------------
g = [np.array([3.0, 0.0]), np.array([[0.0], [4.0]])]
norm = np.sqrt(sum((x ** 2).sum() for x in g))
print("clip_norm", norm, "clip_factor", min(1.0, 1.0 / (norm + 1e-6)))

# --- RMSNorm ------------------------------------------------------------------------------
x = np.array([[[1.0, -2.0, 3.0, 0.5]]]); w = np.array([1.0, 0.5, 2.0, -1.0])
print("rmsnorm", (x / np.sqrt((x ** 2).mean(-1, keepdims=True) + 1e-6) * w).tolist())
