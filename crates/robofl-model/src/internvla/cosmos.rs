//! The encoder of NVIDIA's Cosmos continuous image tokenizer (CI8x8), frozen, which turns
//! each camera frame into the generation path's latents: bilinear resize to 256 × 256,
//! `[0, 1] → [−1, 1]`, a Haar wavelet patcher (log2 p levels, each halving both sides and
//! quadrupling channels), a convolutional encoder (GroupNorm-SiLU-conv residual blocks,
//! self-attention, stride-2 downsampling), and the 1 × 1 `quant_conv` to 16 latent
//! channels (the AE formulation: no sampling).

use burn::module::{Module, Param};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{activation, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{at_most, MAX_BASE_PARAMS, MAX_LAYERS, MAX_SIZE};

const GROUP_NORM_EPS: f64 = 1e-6;
const GROUPS: usize = 32;
/// 1/√2 rounded to bf16: the Haar tap upstream's tokenizer computes with.
pub const HAAR_TAP_BF16: f32 = 0.70703125;

/// Upstream's `continuous_image` network config for the CI8x8 checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CosmosConfig {
    /// Base channels (128).
    pub channels: usize,
    /// Channel multiplier per resolution level ([2, 4, 4]).
    pub channels_mult: Vec<usize>,
    /// Residual blocks per level (2).
    pub num_res_blocks: usize,
    /// Levels whose nominal resolution is listed get attention after each block ([32]).
    pub attn_resolutions: Vec<usize>,
    /// The nominal input resolution the levels are counted from (1024).
    pub resolution: usize,
    /// Haar patch size (4).
    pub patch_size: usize,
    /// Total spatial compression (8).
    pub spatial_compression: usize,
    /// Encoder output channels (16).
    pub z_channels: usize,
    /// Side every image is resized to before encoding (256).
    pub image_size: usize,
}

impl CosmosConfig {
    pub fn validate(&self, latent_dim: usize) -> Result<(), (&'static str, String)> {
        let sizes = [
            ("backbone.cosmos.channels", self.channels),
            ("backbone.cosmos.num_res_blocks", self.num_res_blocks),
            ("backbone.cosmos.resolution", self.resolution),
            ("backbone.cosmos.z_channels", self.z_channels),
            ("backbone.cosmos.image_size", self.image_size),
        ];
        if let Some((field, _)) = sizes.iter().find(|(_, n)| *n == 0) {
            return Err((field, "must be at least 1".into()));
        }
        if self.channels_mult.is_empty() || self.channels_mult.contains(&0) {
            return Err(("backbone.cosmos.channels_mult", "needs one positive multiplier per level".into()));
        }
        let powers = [
            ("backbone.cosmos.patch_size", self.patch_size),
            ("backbone.cosmos.spatial_compression", self.spatial_compression),
        ];
        for (field, n) in sizes.into_iter().chain(powers) {
            at_most(field, n, MAX_SIZE)?;
        }
        at_most("backbone.cosmos.num_res_blocks", self.num_res_blocks, MAX_LAYERS)?;
        at_most("backbone.cosmos.channels_mult", self.channels_mult.len(), MAX_LAYERS)?;
        let widest = self.channels_mult.iter().map(|m| (*m).min(MAX_SIZE) * self.channels).max().unwrap_or(0);
        at_most("backbone.cosmos.channels", widest, MAX_SIZE)?;
        // 3 × 3 convolutions, two per residual block, at each level's width.
        let weights: f64 = self
            .channels_mult
            .iter()
            .map(|m| ((self.channels * m) as f64).powi(2) * 9.0 * 2.0 * self.num_res_blocks as f64)
            .sum();
        if weights > MAX_BASE_PARAMS as f64 {
            return Err((
                "backbone.cosmos.channels",
                format!("the encoder would hold ≈ {weights:.3e} weights"),
            ));
        }
        if !self.channels_mult.iter().all(|m| (self.channels * m).is_multiple_of(GROUPS)) {
            return Err((
                "backbone.cosmos.channels",
                format!("every level's width must divide into {GROUPS} groups"),
            ));
        }
        if !self.patch_size.is_power_of_two() || !self.spatial_compression.is_power_of_two() {
            return Err((
                "backbone.cosmos.patch_size",
                "patch_size and spatial_compression must be powers of 2".into(),
            ));
        }
        if self.spatial_compression < self.patch_size || self.downsamples() > self.channels_mult.len() {
            return Err((
                "backbone.cosmos.spatial_compression",
                "needs patch_size ≤ spatial_compression and at most one downsampling per level".into(),
            ));
        }
        if !self.image_size.is_multiple_of(self.spatial_compression) {
            return Err(("backbone.cosmos.image_size", "must be a multiple of spatial_compression".into()));
        }
        if self.z_channels != latent_dim {
            return Err(("backbone.cosmos.z_channels", format!("must equal latent_dim = {latent_dim}")));
        }
        Ok(())
    }

    fn downsamples(&self) -> usize {
        (self.spatial_compression.trailing_zeros() - self.patch_size.trailing_zeros()) as usize
    }

    /// The latent grid's side for an image of `image_size`.
    pub fn latent_side(&self) -> usize {
        self.image_size / self.spatial_compression
    }
}

/// A 2-D convolution with PyTorch's weight layout `(out, in, k, k)`.
#[derive(Module, Debug)]
pub struct Conv {
    pub weight: Param<Tensor<4>>,
    pub bias: Param<Tensor<1>>,
    #[module(skip)]
    pub stride: usize,
    #[module(skip)]
    pub padding: usize,
}

impl Conv {
    fn new(c_in: usize, c_out: usize, k: usize, stride: usize, padding: usize, device: &Device) -> Self {
        Conv {
            weight: Param::from_tensor(Tensor::zeros([c_out, c_in, k, k], device)),
            bias: Param::from_tensor(Tensor::zeros([c_out], device)),
            stride,
            padding,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let options = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        conv2d(x, self.weight.val(), Some(self.bias.val()), options)
    }
}

#[derive(Module, Debug)]
pub struct GroupNorm {
    pub weight: Param<Tensor<1>>,
    pub bias: Param<Tensor<1>>,
}

impl GroupNorm {
    fn new(c: usize, device: &Device) -> Self {
        GroupNorm {
            weight: Param::from_tensor(Tensor::ones([c], device)),
            bias: Param::from_tensor(Tensor::zeros([c], device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let grouped = x.reshape([b, GROUPS, (c / GROUPS) * h * w]);
        let mean = grouped.clone().mean_dim(2);
        let centred = grouped - mean;
        let var = centred.clone().square().mean_dim(2);
        let normed = (centred / var.add_scalar(GROUP_NORM_EPS).sqrt()).reshape([b, c, h, w]);
        normed * self.weight.val().reshape([1, c, 1, 1]) + self.bias.val().reshape([1, c, 1, 1])
    }
}

#[derive(Module, Debug)]
pub struct ResnetBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv,
    pub norm2: GroupNorm,
    pub conv2: Conv,
    pub nin_shortcut: Option<Conv>,
}

impl ResnetBlock {
    fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        ResnetBlock {
            norm1: GroupNorm::new(c_in, device),
            conv1: Conv::new(c_in, c_out, 3, 1, 1, device),
            norm2: GroupNorm::new(c_out, device),
            conv2: Conv::new(c_out, c_out, 3, 1, 1, device),
            nin_shortcut: (c_in != c_out).then(|| Conv::new(c_in, c_out, 1, 1, 0, device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.conv1.forward(activation::silu(self.norm1.forward(x.clone())));
        let h = self.conv2.forward(activation::silu(self.norm2.forward(h)));
        let x = match &self.nin_shortcut {
            Some(conv) => conv.forward(x),
            None => x,
        };
        x + h
    }
}

/// Single-head self-attention over all positions, 1 × 1 convolutions for q, k, v, out.
#[derive(Module, Debug)]
pub struct AttnBlock {
    pub norm: GroupNorm,
    pub q: Conv,
    pub k: Conv,
    pub v: Conv,
    pub proj_out: Conv,
}

impl AttnBlock {
    fn new(c: usize, device: &Device) -> Self {
        AttnBlock {
            norm: GroupNorm::new(c, device),
            q: Conv::new(c, c, 1, 1, 0, device),
            k: Conv::new(c, c, 1, 1, 0, device),
            v: Conv::new(c, c, 1, 1, 0, device),
            proj_out: Conv::new(c, c, 1, 1, 0, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let n = self.norm.forward(x.clone());
        let flat = |t: Tensor<4>| t.reshape([b, c, h * w]);
        let q = flat(self.q.forward(n.clone())).swap_dims(1, 2);
        let k = flat(self.k.forward(n.clone()));
        let v = flat(self.v.forward(n));
        let weights = activation::softmax(q.matmul(k).mul_scalar(1.0 / (c as f64).sqrt()), 2);
        let out = v.matmul(weights.swap_dims(1, 2)).reshape([b, c, h, w]);
        x + self.proj_out.forward(out)
    }
}

#[derive(Module, Debug)]
pub struct DownLevel {
    pub block: Vec<ResnetBlock>,
    pub attn: Vec<AttnBlock>,
    /// Stride-2 3 × 3 convolution after zero-padding one row and column at the end.
    pub downsample: Option<Conv>,
}

#[derive(Module, Debug)]
pub struct Middle {
    pub block_1: ResnetBlock,
    pub attn_1: AttnBlock,
    pub block_2: ResnetBlock,
}

#[derive(Module, Debug)]
pub struct CosmosEncoder {
    pub conv_in: Conv,
    pub down: Vec<DownLevel>,
    pub mid: Middle,
    pub norm_out: GroupNorm,
    pub conv_out: Conv,
    pub quant_conv: Conv,
    /// The Haar filter tap `a` of `[a, a]` / `[a, −a]`. Upstream always casts the tokenizer
    /// to bf16, which turns its 1/√2 buffer into 0.70703125, and computes with that.
    #[module(skip)]
    pub wavelet: f32,
    #[module(skip)]
    pub config: CosmosConfig,
}

impl CosmosEncoder {
    pub fn new(config: &CosmosConfig, device: &Device) -> Self {
        let c = config.channels;
        let levels = config.channels_mult.len();
        let mut res = config.resolution / config.patch_size;
        let mut block_in = c;
        let mut down = Vec::with_capacity(levels);
        let mut in_mult = 1;
        for (level, &mult) in config.channels_mult.iter().enumerate() {
            block_in = c * in_mult;
            let block_out = c * mult;
            let mut block = Vec::new();
            let mut attn = Vec::new();
            for _ in 0..config.num_res_blocks {
                block.push(ResnetBlock::new(block_in, block_out, device));
                block_in = block_out;
                if config.attn_resolutions.contains(&res) {
                    attn.push(AttnBlock::new(block_in, device));
                }
            }
            let downsample =
                (level < config.downsamples()).then(|| Conv::new(block_in, block_in, 3, 2, 0, device));
            if downsample.is_some() {
                res /= 2;
            }
            down.push(DownLevel { block, attn, downsample });
            in_mult = mult;
        }
        let patch_channels = 3 * config.patch_size * config.patch_size;
        CosmosEncoder {
            conv_in: Conv::new(patch_channels, c, 3, 1, 1, device),
            down,
            mid: Middle {
                block_1: ResnetBlock::new(block_in, block_in, device),
                attn_1: AttnBlock::new(block_in, device),
                block_2: ResnetBlock::new(block_in, block_in, device),
            },
            norm_out: GroupNorm::new(block_in, device),
            conv_out: Conv::new(block_in, config.z_channels, 3, 1, 1, device),
            quant_conv: Conv::new(config.z_channels, config.z_channels, 1, 1, 0, device),
            wavelet: HAAR_TAP_BF16,
            config: config.clone(),
        }
    }

    /// Latents `(N, z, s, s)` of images `(N, 3, H, W)` with values in `[0, 1]`.
    pub fn encode(&self, images: Tensor<4>) -> Tensor<4> {
        let size = self.config.image_size;
        let x = super::image::resize_bilinear(images, size, size).mul_scalar(2.0).sub_scalar(1.0);
        self.encode_prepared(x)
    }

    /// Latents of images already at `image_size` and in `[−1, 1]`.
    pub fn encode_prepared(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for _ in 0..self.config.patch_size.trailing_zeros() {
            x = self.haar_level(x);
        }
        let mut h = self.conv_in.forward(x);
        for level in &self.down {
            for (i, block) in level.block.iter().enumerate() {
                h = block.forward(h);
                if let Some(attn) = level.attn.get(i) {
                    h = attn.forward(h);
                }
            }
            if let Some(conv) = &level.downsample {
                h = conv.forward(pad_end(h));
            }
        }
        h = self.mid.block_2.forward(self.mid.attn_1.forward(self.mid.block_1.forward(h)));
        let h = self.conv_out.forward(activation::silu(self.norm_out.forward(h)));
        self.quant_conv.forward(h)
    }

    /// One Haar level: `[ll | lh | hl | hh]` per channel group, halved sides, divided by 2.
    /// For even sides upstream's reflect padding is never read.
    fn haar_level(&self, x: Tensor<4>) -> Tensor<4> {
        let a = self.wavelet;
        let pairs = |t: Tensor<4>, axis: usize| {
            let dims = t.dims();
            // (…, n/2, 2) along `axis`, with the pair last
            let t = if axis == 3 {
                t.reshape([dims[0], dims[1], dims[2], dims[3] / 2, 2])
            } else {
                t.reshape([dims[0], dims[1], dims[2] / 2, 2, dims[3]]).swap_dims(3, 4)
            };
            let first = t.clone().narrow(4, 0, 1);
            let second = t.narrow(4, 1, 1);
            let shape = if axis == 3 {
                [dims[0], dims[1], dims[2], dims[3] / 2]
            } else {
                [dims[0], dims[1], dims[2] / 2, dims[3]]
            };
            let low = (first.clone() + second.clone()).reshape(shape);
            let high = (first - second).reshape(shape);
            (low, high)
        };
        let (xl, xh) = pairs(x, 3);
        let (ll, lh) = pairs(xl, 2);
        let (hl, hh) = pairs(xh, 2);
        // each output is a² (x₀ ± x₁ ± …); the level divides by 2
        Tensor::cat(vec![ll, lh, hl, hh], 1).mul_scalar(a * a / 2.0)
    }
}

/// `F.pad(x, (0, 1, 0, 1))`: one zero row at the bottom and one zero column at the right.
fn pad_end(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let x = Tensor::cat(vec![x, Tensor::zeros([b, c, h, 1], &device)], 3);
    Tensor::cat(vec![x, Tensor::zeros([b, c, 1, w + 1], &device)], 2)
}
