//! Qwen3-VL's vision tower as InternVLA-A1 uses it: patch embedding (a Conv3d whose kernel
//! equals its stride, so one linear map of each flattened patch), learned position
//! embeddings bilinearly interpolated to the image's patch grid, 2-D rotary attention
//! within each image, and the patch merger that turns each 2 × 2 block of patches into
//! one language-width token. Deepstack mergers run on their blocks' outputs as upstream
//! does; InternVLA-A1 drops their features.

use burn::module::{Module, Param};
use burn::tensor::{activation, Device, Int, Tensor, TensorData};
use robofl_adapters::Dense;

use super::config::VisionConfig;
use super::rope;
use crate::norm::LayerNorm;

const VISION_NORM_EPS: f64 = 1e-6;

#[derive(Module, Debug)]
pub struct VisionBlock {
    pub norm1: LayerNorm,
    pub qkv: Dense,
    pub proj: Dense,
    pub norm2: LayerNorm,
    pub fc1: Dense,
    pub fc2: Dense,
}

/// Each `merge²` consecutive patches → one token: LayerNorm (per patch, or over the merged
/// vector for deepstack mergers), Linear, exact GELU, Linear.
#[derive(Module, Debug)]
pub struct PatchMerger {
    pub norm: LayerNorm,
    pub fc1: Dense,
    pub fc2: Dense,
    #[module(skip)]
    pub norm_after_merge: bool,
}

#[derive(Module, Debug)]
pub struct VisionTower {
    /// `(hidden, 3 · T · P · P)`: upstream's Conv3d weight, flattened.
    pub patch_embed: Dense,
    /// `(num_position_embeddings, hidden)`.
    pub pos_embed: Param<Tensor<2>>,
    pub blocks: Vec<VisionBlock>,
    pub merger: PatchMerger,
    pub deepstack_mergers: Vec<PatchMerger>,
    #[module(skip)]
    pub config: VisionConfig,
}

/// The tower's outputs: merged tokens of every image in order, and the deepstack features.
pub struct VisionFeatures {
    pub tokens: Tensor<2>,
    pub deepstack: Vec<Tensor<2>>,
}

impl PatchMerger {
    fn new(config: &VisionConfig, out: usize, norm_after_merge: bool, device: &Device) -> Self {
        let merged = config.hidden * config.spatial_merge_size.pow(2);
        let norm_width = if norm_after_merge { merged } else { config.hidden };
        PatchMerger {
            norm: LayerNorm::new(norm_width, VISION_NORM_EPS, device),
            fc1: Dense::zeros(merged, merged, true, device),
            fc2: Dense::zeros(merged, out, true, device),
            norm_after_merge,
        }
    }

    fn forward(&self, patches: Tensor<2>) -> Tensor<2> {
        let [n, d] = patches.dims();
        let merged = self.fc1.d_in();
        let x = if self.norm_after_merge {
            self.norm.forward(patches.reshape([n * d / merged, merged]))
        } else {
            self.norm.forward(patches).reshape([n * d / merged, merged])
        };
        self.fc2.forward(activation::gelu(self.fc1.forward(x)))
    }
}

impl VisionTower {
    /// A tower of the configured shape with zero weights (a checkpoint overwrites them).
    pub fn new(config: &VisionConfig, out: usize, device: &Device) -> Self {
        let (d, m) = (config.hidden, config.mlp);
        let blocks = (0..config.depth)
            .map(|_| VisionBlock {
                norm1: LayerNorm::new(d, VISION_NORM_EPS, device),
                qkv: Dense::zeros(d, 3 * d, true, device),
                proj: Dense::zeros(d, d, true, device),
                norm2: LayerNorm::new(d, VISION_NORM_EPS, device),
                fc1: Dense::zeros(d, m, true, device),
                fc2: Dense::zeros(m, d, true, device),
            })
            .collect();
        VisionTower {
            patch_embed: Dense::zeros(config.patch_values(), d, true, device),
            pos_embed: Param::from_tensor(Tensor::zeros([config.num_position_embeddings, d], device)),
            blocks,
            merger: PatchMerger::new(config, out, false, device),
            deepstack_mergers: config
                .deepstack_layers
                .iter()
                .map(|_| PatchMerger::new(config, out, true, device))
                .collect(),
            config: config.clone(),
        }
    }

    /// `pixel_values: (Σ patches, 3·T·P·P)` in the Qwen3-VL processor's patch order, and
    /// each image's patch grid `(t, h, w)`.
    pub fn forward(&self, pixel_values: Tensor<2>, grids: &[[usize; 3]]) -> VisionFeatures {
        let device = pixel_values.device();
        let mut x = self.patch_embed.forward(pixel_values) + self.interpolated_positions(grids, &device);
        let (cos, sin) =
            rope::vision_tables(grids, self.config.spatial_merge_size, self.config.head_dim(), &device);
        let lengths: Vec<usize> = grids.iter().map(|[t, h, w]| t * h * w).collect();
        let mut deepstack = Vec::new();
        for (i, block) in self.blocks.iter().enumerate() {
            x = self.block_forward(block, x, &cos, &sin, &lengths);
            if let Some(k) = self.config.deepstack_layers.iter().position(|&l| l == i) {
                deepstack.push(self.deepstack_mergers[k].forward(x.clone()));
            }
        }
        VisionFeatures { tokens: self.merger.forward(x), deepstack }
    }

    fn block_forward(
        &self,
        block: &VisionBlock,
        x: Tensor<2>,
        cos: &Tensor<2>,
        sin: &Tensor<2>,
        lengths: &[usize],
    ) -> Tensor<2> {
        let (heads, dh) = (self.config.num_heads, self.config.head_dim());
        let [n, d] = x.dims();
        let qkv = block.qkv.forward(block.norm1.forward(x.clone())).reshape([n, 3, heads, dh]);
        let part = |i: usize| qkv.clone().narrow(1, i, 1).reshape([n, heads, dh]);
        // (n, heads, dh) with the rotary tables broadcast over heads
        let (cos, sin) = (cos.clone().unsqueeze_dim::<3>(1), sin.clone().unsqueeze_dim::<3>(1));
        let q = rope::rotate(part(0), cos.clone(), sin.clone());
        let k = rope::rotate(part(1), cos, sin);
        let v = part(2);
        let scale = 1.0 / (dh as f64).sqrt();
        let mut outputs = Vec::with_capacity(lengths.len());
        let mut start = 0;
        // Attention never crosses images (upstream's cu_seqlens).
        for &len in lengths {
            let take = |t: &Tensor<3>| t.clone().narrow(0, start, len).swap_dims(0, 1);
            let scores = take(&q).matmul(take(&k).swap_dims(1, 2)).mul_scalar(scale);
            let attn = activation::softmax(scores, 2).matmul(take(&v));
            outputs.push(attn.swap_dims(0, 1).reshape([len, d]));
            start += len;
        }
        let x = x + block.proj.forward(Tensor::cat(outputs, 0));
        let h = block
            .fc2
            .forward(activation::gelu_approximate(block.fc1.forward(block.norm2.forward(x.clone()))));
        x + h
    }

    /// The learned position grid, bilinearly interpolated to each image's patch grid and
    /// laid out in the processor's merge-block order (block row, block column, row in
    /// block, column in block).
    fn interpolated_positions(&self, grids: &[[usize; 3]], device: &Device) -> Tensor<2> {
        let side = self.config.position_grid();
        let merge = self.config.spatial_merge_size;
        let mut index = Vec::new();
        let mut weight = Vec::new();
        for &[t, h, w] in grids {
            let (hs, ws) = (linspace_f32(side, h), linspace_f32(side, w));
            let mut corners = Vec::with_capacity(h * w);
            for (bh, bw, ih, iw) in merge_block_order(h, w, merge) {
                let (r, c) = (hs[bh * merge + ih], ws[bw * merge + iw]);
                let (r0, c0) = (r as usize, c as usize);
                let (r1, c1) = ((r0 + 1).min(side - 1), (c0 + 1).min(side - 1));
                let (dr, dc) = (r - r0 as f32, c - c0 as f32);
                corners.push([
                    (r0 * side + c0, (1.0 - dr) * (1.0 - dc)),
                    (r0 * side + c1, (1.0 - dr) * dc),
                    (r1 * side + c0, dr * (1.0 - dc)),
                    (r1 * side + c1, dr * dc),
                ]);
            }
            for _ in 0..t {
                for patch in &corners {
                    for (i, wgt) in patch {
                        index.push(*i as i64);
                        weight.push(*wgt);
                    }
                }
            }
        }
        let n = weight.len() / 4;
        let d = self.config.hidden;
        let idx = Tensor::<1, Int>::from_data(TensorData::new(index, [4 * n]), device);
        let rows = self.pos_embed.val().select(0, idx).reshape([n, 4, d]);
        let wgt = Tensor::<3>::from_data(TensorData::new(weight, [n, 4, 1]), device);
        (rows * wgt).sum_dim(1).reshape([n, d])
    }
}

/// Patch coordinates in merge-block order: `(block row, block column, row, column)`.
pub fn merge_block_order(h: usize, w: usize, merge: usize) -> Vec<(usize, usize, usize, usize)> {
    let mut out = Vec::with_capacity(h * w);
    for bh in 0..h / merge {
        for bw in 0..w / merge {
            for ih in 0..merge {
                for iw in 0..merge {
                    out.push((bh, bw, ih, iw));
                }
            }
        }
    }
    out
}

/// `torch.linspace(0, side − 1, steps)` in f32, with PyTorch's two-sided evaluation.
fn linspace_f32(side: usize, steps: usize) -> Vec<f32> {
    let end = (side - 1) as f32;
    if steps == 1 {
        return vec![0.0];
    }
    let step = end / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps).map(|i| if i < half { i as f32 * step } else { end - (steps - 1 - i) as f32 * step }).collect()
}
