//! The three-path Mixture-of-Transformers layer (paper, "Three-Path World-Action
//! Architecture"): each path has its own norms, Q/K/V, output projection and MLP; the Q/K/V
//! of all paths are concatenated along tokens, one masked attention runs, and the result
//! is split back for the path-specific output projections and MLPs.
//!
//! Block-causal mask over `U | G | state | actions`: a token attends to every valid key of
//! its own block and of preceding blocks; actions are bidirectional within the chunk.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use robofl_adapters::{AdaptedLinear, AdapterKind, ForwardContext, ModulePath, PathKind, Projection};

use crate::activation;
use crate::config::ModelConfig;
use crate::norm::RmsNorm;

/// Attention block of a token in the block-causal order `U | G | state | actions`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Block {
    Und = 0,
    Gen = 1,
    State = 2,
    Actions = 3,
}

#[derive(Module, Debug)]
pub struct SelfAttention {
    pub q_proj: AdaptedLinear,
    pub k_proj: AdaptedLinear,
    pub v_proj: AdaptedLinear,
    pub o_proj: AdaptedLinear,
    /// Qwen3's QK-norm (RMSNorm of each head's query and key); the real backbone has
    /// it, the stand-in presets do not.
    pub q_norm: Option<RmsNorm>,
    pub k_norm: Option<RmsNorm>,
}

/// Rotary tables `(cos, sin)` of the tokens a layer call adds, each `(B, 1, T, head_dim)`.
pub type Rotary<'a> = (&'a Tensor<4>, &'a Tensor<4>);

#[derive(Module, Debug)]
pub struct Mlp {
    pub gate_proj: AdaptedLinear,
    pub up_proj: AdaptedLinear,
    pub down_proj: AdaptedLinear,
}

impl Mlp {
    /// SwiGLU: `down(silu(gate(x)) ⊙ up(x))`.
    fn forward(&self, x: Tensor<3>, ctx: &mut ForwardContext) -> Tensor<3> {
        let g = activation::silu(self.gate_proj.forward(x.clone(), ctx));
        let u = self.up_proj.forward(x, ctx);
        self.down_proj.forward(g * u, ctx)
    }
}

/// One path's weights within a layer.
#[derive(Module, Debug)]
pub struct PathBlock {
    pub input_norm: RmsNorm,
    pub self_attn: SelfAttention,
    pub post_attention_norm: RmsNorm,
    pub mlp: Mlp,
}

impl PathBlock {
    fn new(
        config: &ModelConfig,
        layer: usize,
        path: PathKind,
        kind: &AdapterKind,
        seed: u64,
        device: &Device,
    ) -> Self {
        let d = config.path_dims(path);
        let lin = |projection| {
            let (d_in, d_out) = config.projection_shape(path, projection);
            let module = ModulePath::layer(layer, path, projection);
            if config.backbone.is_some() {
                // The real backbone's base always comes from a checkpoint.
                AdaptedLinear::zeroed(module, d_in, d_out, false, kind, seed, device)
            } else {
                AdaptedLinear::new(module, d_in, d_out, false, kind, seed, device)
            }
        };
        let qk_norm =
            || config.backbone.is_some().then(|| RmsNorm::new(config.head_dim, config.rms_eps, device));
        PathBlock {
            input_norm: RmsNorm::new(d.hidden, config.rms_eps, device),
            self_attn: SelfAttention {
                q_proj: lin(Projection::Q),
                k_proj: lin(Projection::K),
                v_proj: lin(Projection::V),
                o_proj: lin(Projection::O),
                q_norm: qk_norm(),
                k_norm: qk_norm(),
            },
            post_attention_norm: RmsNorm::new(d.hidden, config.rms_eps, device),
            mlp: Mlp {
                gate_proj: lin(Projection::Gate),
                up_proj: lin(Projection::Up),
                down_proj: lin(Projection::Down),
            },
        }
    }

    /// The block's adapted projections in [`Projection::ALL`] order.
    pub fn projections(&self) -> [&AdaptedLinear; 7] {
        let (a, m) = (&self.self_attn, &self.mlp);
        [&a.q_proj, &a.k_proj, &a.v_proj, &a.o_proj, &m.gate_proj, &m.up_proj, &m.down_proj]
    }

    pub fn projections_mut(&mut self) -> [&mut AdaptedLinear; 7] {
        let (a, m) = (&mut self.self_attn, &mut self.mlp);
        [
            &mut a.q_proj,
            &mut a.k_proj,
            &mut a.v_proj,
            &mut a.o_proj,
            &mut m.gate_proj,
            &mut m.up_proj,
            &mut m.down_proj,
        ]
    }
}

#[derive(Module, Debug)]
pub struct MotLayer {
    pub und: PathBlock,
    pub gen: PathBlock,
    pub act: PathBlock,
    #[module(skip)]
    pub num_heads: usize,
    #[module(skip)]
    pub num_kv_heads: usize,
    #[module(skip)]
    pub head_dim: usize,
}

/// Keys and values of earlier tokens of one layer, `(B, H_kv, T, D)` each.
#[derive(Clone, Debug)]
pub struct LayerKv {
    pub k: Tensor<4>,
    pub v: Tensor<4>,
}

impl MotLayer {
    pub fn new(config: &ModelConfig, layer: usize, kind: &AdapterKind, seed: u64, device: &Device) -> Self {
        MotLayer {
            und: PathBlock::new(config, layer, PathKind::Und, kind, seed, device),
            gen: PathBlock::new(config, layer, PathKind::Gen, kind, seed, device),
            act: PathBlock::new(config, layer, PathKind::Act, kind, seed, device),
            num_heads: config.num_heads,
            num_kv_heads: config.num_kv_heads,
            head_dim: config.head_dim,
        }
    }

    /// The blocks of the three paths in [`PathKind::ALL`] order.
    pub fn blocks(&self) -> [&PathBlock; 3] {
        [&self.und, &self.gen, &self.act]
    }

    pub fn blocks_mut(&mut self) -> [&mut PathBlock; 3] {
        [&mut self.und, &mut self.gen, &mut self.act]
    }

    fn block(&self, path: PathKind) -> &PathBlock {
        match path {
            PathKind::Und => &self.und,
            PathKind::Gen => &self.gen,
            PathKind::Act => &self.act,
        }
    }

    /// One layer over token segments, each `(path, (B, T_i, d_path))`, in mask order.
    /// `past` holds the keys/values of earlier tokens (the cached prefix); `bias` is the
    /// additive attention mask `(B, 1, ΣT_i, T_past + ΣT_i)`; `rotary`, when given, rotates
    /// the segments' queries and keys (keys are cached rotated). Returns the updated
    /// segments and this layer's keys/values of `past` plus the segments.
    pub fn forward(
        &self,
        segments: Vec<(PathKind, Tensor<3>)>,
        past: Option<&LayerKv>,
        bias: Tensor<4>,
        rotary: Option<Rotary<'_>>,
        ctx: &mut ForwardContext,
    ) -> (Vec<(PathKind, Tensor<3>)>, LayerKv) {
        let (h, hkv, dh) = (self.num_heads, self.num_kv_heads, self.head_dim);
        // 1. path-specific norm and Q/K/V: (B, T_i, H·D), (B, T_i, H_kv·D)
        let mut qs = Vec::new();
        let mut ks = Vec::new();
        let mut vs = Vec::new();
        let mut lengths = Vec::new();
        // (B, T, H·D) -> (B, T, H, D), QK-normed per head where the block has it
        let heads = |t: Tensor<3>, n: usize, norm: &Option<RmsNorm>| {
            let [bsz, tok, _] = t.dims();
            let t = t.reshape([bsz, tok, n, dh]);
            match norm {
                Some(norm) => norm.forward(t),
                None => t,
            }
        };
        for (path, x) in &segments {
            let b = self.block(*path);
            let a = &b.self_attn;
            let n = b.input_norm.forward(x.clone());
            qs.push(heads(a.q_proj.forward(n.clone(), ctx), h, &a.q_norm));
            ks.push(heads(a.k_proj.forward(n.clone(), ctx), hkv, &a.k_norm));
            vs.push(heads(a.v_proj.forward(n, ctx), hkv, &None));
            lengths.push(x.dims()[1]);
        }
        // 2. concatenate along tokens: (B, H, T, D)
        let mut q = Tensor::cat(qs, 1).swap_dims(1, 2);
        let mut k = Tensor::cat(ks, 1).swap_dims(1, 2);
        let mut v = Tensor::cat(vs, 1).swap_dims(1, 2);
        if let Some((cos, sin)) = rotary {
            q = crate::internvla::rope::rotate(q, cos.clone(), sin.clone());
            k = crate::internvla::rope::rotate(k, cos.clone(), sin.clone());
        }
        if let Some(p) = past {
            k = Tensor::cat(vec![p.k.clone(), k], 2);
            v = Tensor::cat(vec![p.v.clone(), v], 2);
        }
        let kv = LayerKv { k: k.clone(), v: v.clone() };
        // 3. grouped-query expansion: (B, H_kv, T, D) -> (B, H, T, D)
        let group = h / hkv;
        let expand = |t: Tensor<4>| {
            if group == 1 {
                return t;
            }
            let [bsz, _, tok, _] = t.dims();
            t.unsqueeze_dim::<5>(2).repeat_dim(2, group).reshape([bsz, h, tok, dh])
        };
        let (k, v) = (expand(k), expand(v));
        // 4. one masked attention over all tokens: (B, H, T_q, D)
        let scores = q.matmul(k.swap_dims(2, 3)).mul_scalar(1.0 / (dh as f64).sqrt()) + bias;
        let attn = activation::softmax(scores, 3).matmul(v);
        let [bsz, _, t_q, _] = attn.dims();
        let attn = attn.swap_dims(1, 2).reshape([bsz, t_q, h * dh]);
        // 5. split back; path-specific output projection, residual, MLP
        let mut out = Vec::with_capacity(segments.len());
        let mut start = 0;
        for ((path, x), len) in segments.into_iter().zip(lengths) {
            let b = self.block(path);
            let a = attn.clone().narrow(1, start, len);
            start += len;
            let x = x + b.self_attn.o_proj.forward(a, ctx);
            let m = b.mlp.forward(b.post_attention_norm.forward(x.clone()), ctx);
            out.push((path, x + m));
        }
        (out, kv)
    }
}

/// Large negative logit for masked keys: exp underflows to exactly 0 in f32, so masked
/// keys contribute nothing (bit-for-bit), and a fully masked row cannot produce NaN.
pub const MASKED: f32 = -1.0e9;

/// The additive block-causal attention bias `(B, 1, T_q, T_k)`.
///
/// `queries[b]` / `keys[b]`: each token's block; `key_valid[b]`: padding mask of keys.
/// Query `i` may attend key `j` iff `key_valid[j]` and `block(j) ≤ block(i)`.
pub fn attention_bias(
    query_blocks: &[Block],
    key_blocks: &[Block],
    key_valid: &[Vec<bool>],
    device: &Device,
) -> Tensor<4> {
    let (tq, tk, b) = (query_blocks.len(), key_blocks.len(), key_valid.len());
    let mut data = Vec::with_capacity(b * tq * tk);
    for valid in key_valid {
        debug_assert_eq!(valid.len(), tk);
        for qb in query_blocks {
            for (kb, ok) in key_blocks.iter().zip(valid) {
                data.push(if *ok && kb <= qb { 0.0 } else { MASKED });
            }
        }
    }
    Tensor::from_data(TensorData::new(data, [b, 1, tq, tk]), device)
}
