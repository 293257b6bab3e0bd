"""A PyTorch replica of robofl's world-action model (the `tiny` preset and any stand-in
preset of the same architecture), written from robofl_model's source for the
side-by-side benchmark: the same module tree and parameter names (so robofl's
safetensors weights load with strict=True), the same three-path Mixture-of-Transformers
layer with one block-causal attention, LoRA and routed LoRA experts (top-k, renormalized),
the flow-matching losses and the cached-prefix Euler sampler.

Each class names the robofl item it mirrors."""

import math

import torch
import torch.nn.functional as F
from torch import nn

MASKED = -1.0e9  # robofl_model::mot::MASKED
LAMBDA_GEN = 0.01  # robofl_model::model::LAMBDA_GEN
ACTION_HEAD = ("action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out")
UND, GEN, STATE, ACTIONS = 0, 1, 2, 3  # robofl_model::mot::Block


class Dense(nn.Module):
    """robofl_adapters::Dense: `x Wᵀ + b`, W `(d_out, d_in)`."""

    def __init__(self, d_in, d_out, bias=True):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(d_out, d_in))
        self.bias = nn.Parameter(torch.zeros(d_out)) if bias else None

    def forward(self, x):
        return F.linear(x, self.weight, self.bias)


class RmsNorm(nn.Module):
    """robofl_model::norm::RmsNorm: `x / sqrt(mean(x²) + ε) ⊙ w`."""

    def __init__(self, d, eps):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(d))
        self.eps = eps

    def forward(self, x):
        return x / torch.sqrt(x.square().mean(-1, keepdim=True) + self.eps) * self.weight


class Lora(nn.Module):
    """robofl_adapters::lora::Lora: `γ · dropout(x) Aᵀ Bᵀ`."""

    def __init__(self, d_in, d_out, rank, scale, dropout):
        super().__init__()
        self.lora_a = nn.Parameter(torch.zeros(rank, d_in))
        self.lora_b = nn.Parameter(torch.zeros(d_out, rank))
        self.scale, self.dropout = scale, dropout

    def forward(self, x):
        x = F.dropout(x, self.dropout, self.training)
        return (x @ self.lora_a.t()) @ self.lora_b.t() * self.scale


class Router(nn.Module):
    """robofl_adapters::router::Router with top-k gating: softmax over experts, the top k
    kept and renormalized."""

    def __init__(self, d_in, experts, top_k):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(experts, d_in))
        self.top_k = top_k

    def forward(self, z):
        probs = torch.softmax(z @ self.weight.t(), dim=-1)
        if self.top_k >= probs.shape[-1]:
            return probs
        idx = probs.detach().topk(self.top_k, dim=-1).indices
        mask = torch.zeros_like(probs).scatter_(-1, idx, 1.0)
        kept = probs * mask
        return kept / kept.sum(-1, keepdim=True)


class ExpertBank(nn.Module):
    """robofl_adapters::expert_bank::ExpertBank: `γ Σ_e w_e(z) B_e A_e dropout(z)`, the
    router reading z before dropout."""

    def __init__(self, d_in, d_out, rank, scale, dropout, experts, top_k):
        super().__init__()
        self.lora_a = nn.Parameter(torch.zeros(experts, rank, d_in))
        self.lora_b = nn.Parameter(torch.zeros(experts, d_out, rank))
        self.router = Router(d_in, experts, top_k)
        self.scale, self.dropout = scale, dropout

    def forward(self, z):
        e, r, d_in = self.lora_a.shape
        d_out = self.lora_b.shape[1]
        weights = self.router(z)
        z = F.dropout(z, self.dropout, self.training)
        h = (z @ self.lora_a.reshape(e * r, d_in).t()).reshape(-1, e, r) * weights.unsqueeze(-1)
        b_all = self.lora_b.transpose(1, 2).reshape(e * r, d_out)
        return h.reshape(-1, e * r) @ b_all * self.scale


class AdaptedLinear(nn.Module):
    """robofl_adapters::AdaptedLinear: a frozen-able base plus a LoRA or an expert bank."""

    def __init__(self, d_in, d_out, bias, adapter):
        super().__init__()
        self.base = Dense(d_in, d_out, bias)
        self.lora = None
        self.experts = None
        if adapter["kind"] == "lora":
            self.lora = Lora(d_in, d_out, adapter["rank"], adapter["alpha"] / adapter["rank"], adapter["dropout"])
        elif adapter["kind"] == "experts":
            self.experts = ExpertBank(
                d_in, d_out, adapter["rank"], adapter["alpha"] / adapter["rank"], adapter["dropout"],
                adapter["experts"], adapter["top_k"],
            )

    def forward(self, z):
        out = self.base(z)
        if self.lora is None and self.experts is None:
            return out
        rows = z.reshape(-1, z.shape[-1])
        delta = (self.lora or self.experts)(rows)
        return out + delta.reshape(*z.shape[:-1], -1)


class SelfAttention(nn.Module):
    def __init__(self, d, heads, kv_heads, head_dim, adapter):
        super().__init__()
        self.q_proj = AdaptedLinear(d, heads * head_dim, False, adapter)
        self.k_proj = AdaptedLinear(d, kv_heads * head_dim, False, adapter)
        self.v_proj = AdaptedLinear(d, kv_heads * head_dim, False, adapter)
        self.o_proj = AdaptedLinear(heads * head_dim, d, False, adapter)


class Mlp(nn.Module):
    """SwiGLU: `down(silu(gate(x)) ⊙ up(x))`."""

    def __init__(self, d, hidden, adapter):
        super().__init__()
        self.gate_proj = AdaptedLinear(d, hidden, False, adapter)
        self.up_proj = AdaptedLinear(d, hidden, False, adapter)
        self.down_proj = AdaptedLinear(hidden, d, False, adapter)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class PathBlock(nn.Module):
    def __init__(self, c, path, adapter):
        super().__init__()
        d, hidden = c[path]["hidden"], c[path]["mlp"]
        self.input_norm = RmsNorm(d, c["rms_eps"])
        self.self_attn = SelfAttention(d, c["num_heads"], c["num_kv_heads"], c["head_dim"], adapter)
        self.post_attention_norm = RmsNorm(d, c["rms_eps"])
        self.mlp = Mlp(d, hidden, adapter)


class MotLayer(nn.Module):
    """robofl_model::mot::MotLayer: per-path norms, Q/K/V, output projections and MLPs around
    one masked attention over every path's tokens."""

    def __init__(self, c, adapter):
        super().__init__()
        self.und = PathBlock(c, "und", adapter)
        self.gen = PathBlock(c, "gen", adapter)
        self.act = PathBlock(c, "act", adapter)
        self.h, self.hkv, self.dh = c["num_heads"], c["num_kv_heads"], c["head_dim"]

    def forward(self, segments, past, bias):
        h, hkv, dh = self.h, self.hkv, self.dh
        qs, ks, vs = [], [], []
        for path, x in segments:
            a = getattr(self, path).self_attn
            n = getattr(self, path).input_norm(x)
            b, t, _ = x.shape
            qs.append(a.q_proj(n).reshape(b, t, h, dh))
            ks.append(a.k_proj(n).reshape(b, t, hkv, dh))
            vs.append(a.v_proj(n).reshape(b, t, hkv, dh))
        q = torch.cat(qs, 1).transpose(1, 2)
        k = torch.cat(ks, 1).transpose(1, 2)
        v = torch.cat(vs, 1).transpose(1, 2)
        if past is not None:
            k = torch.cat([past[0], k], 2)
            v = torch.cat([past[1], v], 2)
        kv = (k, v)
        group = h // hkv
        if group > 1:
            k, v = k.repeat_interleave(group, 1), v.repeat_interleave(group, 1)
        scores = q @ k.transpose(2, 3) * (1.0 / math.sqrt(dh)) + bias
        attn = torch.softmax(scores, -1) @ v
        b, _, tq, _ = attn.shape
        attn = attn.transpose(1, 2).reshape(b, tq, h * dh)
        out, start = [], 0
        for path, x in segments:
            block = getattr(self, path)
            t = x.shape[1]
            x = x + block.self_attn.o_proj(attn[:, start : start + t])
            start += t
            out.append((path, x + block.mlp(block.post_attention_norm(x))))
        return out, kv


def attention_bias(query_blocks, key_blocks, key_valid):
    """robofl_model::mot::attention_bias: `(B, 1, T_q, T_k)`, 0 where key j is valid and its
    block does not come after query i's, MASKED elsewhere."""
    qb = torch.tensor(query_blocks).view(-1, 1)
    kb = torch.tensor(key_blocks).view(1, -1)
    allowed = (kb <= qb).unsqueeze(0) & key_valid.bool().unsqueeze(1)
    return torch.where(allowed, 0.0, MASKED).unsqueeze(1)


def time_embedding(t, dim):
    """robofl_model::flow_matching::time_embedding: sin then cos of `2π t / period`, periods
    log-spaced in [4e-3, 4], computed in float64 as robofl does."""
    half = dim // 2
    frac = torch.arange(half, dtype=torch.float64) / max(half - 1, 1)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    x = 2.0 * math.pi / period * t.to(torch.float64).unsqueeze(-1)
    return torch.cat([x.sin(), x.cos()], -1).to(torch.float32)


class WorldActionModel(nn.Module):
    """robofl_model::model::WorldActionModel."""

    def __init__(self, c, adapter):
        super().__init__()
        self.c = c
        du, dg, da = c["und"]["hidden"], c["gen"]["hidden"], c["act"]["hidden"]
        views, latents = len(c["views"]), c["latent_grid"] ** 2
        patches = (c["image_size"] // c["patch_size"]) ** 2
        self.t_u = c["max_instruction_tokens"] + views * patches
        self.t_g = 2 * views * latents
        self.current = (views * latents, views * latents)
        self.und_token_embed = nn.Parameter(torch.zeros(c["vocab_size"], du))
        self.und_patch_proj = Dense(3 * c["patch_size"] ** 2, du)
        self.und_pos_embed = nn.Parameter(torch.zeros(self.t_u, du))
        self.gen_latent_proj = Dense(c["latent_dim"], dg)
        self.gen_pos_embed = nn.Parameter(torch.zeros(self.t_g, dg))
        self.state_proj = AdaptedLinear(c["state_dim"], da, True, adapter)
        self.action_in_proj = Dense(c["action_dim"], da)
        self.action_time_mlp_in = Dense(2 * da, da)
        self.action_time_mlp_out = Dense(da, da)
        self.action_out_proj = Dense(da, c["action_dim"])
        self.layers = nn.ModuleList(MotLayer(c, adapter) for _ in range(c["num_layers"]))
        self.gen_norm = RmsNorm(dg, c["rms_eps"])
        self.act_norm = RmsNorm(da, c["rms_eps"])
        self.gen_head = Dense(dg, c["latent_dim"])

    def prefix(self, batch):
        words = self.und_token_embed[batch["token_ids"].long()]
        und = torch.cat([words, self.und_patch_proj(batch["patches"])], 1) + self.und_pos_embed
        gen = self.gen_latent_proj(batch["gen_latents"]) + self.gen_pos_embed
        state = self.state_proj(batch["state"].unsqueeze(1))
        blocks = [UND] * self.t_u + [GEN] * self.t_g + [STATE]
        ones = torch.ones(state.shape[0], 1)
        valid = torch.cat([batch["und_valid"], batch["gen_valid"], ones], 1)
        return [("und", und), ("gen", gen), ("act", state)], blocks, valid

    def embed_actions(self, x_t, t):
        h, da = x_t.shape[1], self.c["act"]["hidden"]
        time = time_embedding(t, da).unsqueeze(1).expand(-1, h, -1)
        fused = self.action_time_mlp_in(torch.cat([self.action_in_proj(x_t), time], -1))
        return self.action_time_mlp_out(F.silu(fused))

    def velocity_head(self, tokens):
        return self.action_out_proj(self.act_norm(tokens))

    def forward(self, batch, x_t, t):
        """`(velocity, future latents)` of one joint forward (training)."""
        h = self.c["chunk_size"]
        segments, blocks, valid = self.prefix(batch)
        path, state = segments.pop()
        segments.append((path, torch.cat([state, self.embed_actions(x_t, t)], 1)))
        blocks = blocks + [ACTIONS] * h
        valid = torch.cat([valid, torch.ones(valid.shape[0], h)], 1)
        bias = attention_bias(blocks, blocks, valid)
        for layer in self.layers:
            segments = layer(segments, None, bias)[0]
        start, n = self.current
        current = segments[1][1][:, start : start + n]
        velocity = self.velocity_head(segments[2][1][:, 1 : 1 + h])
        return velocity, self.gen_head(self.gen_norm(current))

    def losses(self, batch, noise, t):
        """`(L_action, L_gen)`: masked MSE of the velocity against `noise − actions` at
        `x_t = (1 − t) a + t ε`, and of the predicted future latents."""
        actions = batch["actions"]
        tt = t.view(-1, 1, 1)
        x_t = actions * (1 - tt) + noise * tt
        velocity, future = self(batch, x_t, t)
        return masked_mse(velocity, noise - actions, batch["action_mask"]), masked_mse(
            future, batch["future_latents"], batch["future_mask"]
        )

    def sample(self, batch, x1):
        """The cached-prefix Euler sampler from t = 1 to 0 in `inference_steps` steps."""
        segments, blocks, valid = self.prefix(batch)
        bias = attention_bias(blocks, blocks, valid)
        kv = []
        for layer in self.layers:
            segments, layer_kv = layer(segments, None, bias)
            kv.append(layer_kv)
        h = x1.shape[1]
        keys = blocks + [ACTIONS] * h
        key_valid = torch.cat([valid, torch.ones(valid.shape[0], h)], 1)
        suffix_bias = attention_bias([ACTIONS] * h, keys, key_valid)
        steps = self.c["inference_steps"]
        # robofl steps in f32: dt = -1/steps, t = 1 + i·dt, each rounded to f32.
        dt = torch.tensor(-1.0 / steps, dtype=torch.float32)
        x = x1
        for i in range(steps):
            t = (1.0 + torch.tensor(float(i), dtype=torch.float32) * dt).expand(x.shape[0])
            segs = [("act", self.embed_actions(x, t))]
            for layer, layer_kv in zip(self.layers, kv):
                segs = layer(segs, layer_kv, suffix_bias)[0]
            x = x + self.velocity_head(segs[0][1]) * dt
        return x


def masked_mse(pred, target, mask):
    return ((pred - target).square() * mask).sum() / mask.sum().clamp_min(1.0)


def trainable(name, case):
    """robofl_model::TrainScope: every weight for pretraining; adapters and the shared action
    head otherwise."""
    if case == "pretrain":
        return True
    return ".lora." in name or ".experts." in name or name.split(".")[0] in ACTION_HEAD
