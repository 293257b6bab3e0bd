//! Rotary position embeddings of the real architecture.
//!
//! - Vision: 2-D rotary, half the frequencies on a patch's row, half on its column.
//! - Text (all three paths): interleaved M-RoPE. Each token has a (time, height, width)
//!   position; rotary frequency `j` reads the height position when `j ≡ 1 (mod 3)` and
//!   `j < 3·section_h`, the width position when `j ≡ 2 (mod 3)` and `j < 3·section_w`,
//!   and the time position otherwise.
//! - [`rope_index`]: Qwen3-VL's `get_rope_index`, the positions of a prompt with images.

use burn::tensor::{Device, Tensor, TensorData};

/// `x · cos + rotate_half(x) · sin`, `rotate_half([a | b]) = [−b | a]` on the last axis.
pub fn rotate<const D: usize>(x: Tensor<D>, cos: Tensor<D>, sin: Tensor<D>) -> Tensor<D> {
    let d = x.dims()[D - 1];
    let first = x.clone().narrow(D - 1, 0, d / 2);
    let second = x.clone().narrow(D - 1, d / 2, d / 2);
    let rotated = Tensor::cat(vec![second.neg(), first], D - 1);
    x * cos + rotated * sin
}

/// `1 / θ^(2i / dim)` for `i < dim / 2`, in f32 as PyTorch computes it.
fn inverse_frequencies(dim: usize, theta: f32) -> Vec<f32> {
    (0..dim / 2).map(|i| 1.0 / theta.powf((2 * i) as f32 / dim as f32)).collect()
}

/// `(cos, sin)`, each `(Σ patches, head_dim)`, for patches in merge-block order.
pub fn vision_tables(
    grids: &[[usize; 3]],
    merge: usize,
    head_dim: usize,
    device: &Device,
) -> (Tensor<2>, Tensor<2>) {
    let inv = inverse_frequencies(head_dim / 2, 10000.0);
    let mut angles = Vec::new();
    for &[t, h, w] in grids {
        let block = super::vision::merge_block_order(h, w, merge);
        for _ in 0..t {
            for &(bh, bw, ih, iw) in &block {
                let (row, col) = ((bh * merge + ih) as f32, (bw * merge + iw) as f32);
                let half: Vec<f32> = inv.iter().map(|f| row * f).chain(inv.iter().map(|f| col * f)).collect();
                angles.extend_from_slice(&half);
                angles.extend_from_slice(&half);
            }
        }
    }
    tables(angles, head_dim, device)
}

fn tables(angles: Vec<f32>, head_dim: usize, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let n = angles.len() / head_dim;
    let cos: Vec<f32> = angles.iter().map(|a| a.cos()).collect();
    let sin: Vec<f32> = angles.iter().map(|a| a.sin()).collect();
    (
        Tensor::from_data(TensorData::new(cos, [n, head_dim]), device),
        Tensor::from_data(TensorData::new(sin, [n, head_dim]), device),
    )
}

/// M-RoPE positions `(3, B, T)`: axis-major, then batch, then token.
#[derive(Clone, Debug, PartialEq)]
pub struct MropePositions {
    pub batch: usize,
    pub len: usize,
    pub ids: Vec<i64>,
}

impl MropePositions {
    pub fn get(&self, axis: usize, b: usize, t: usize) -> i64 {
        self.ids[(axis * self.batch + b) * self.len + t]
    }

    /// The largest position of each axis and sample, `[axis][b]`.
    pub fn max_per_axis(&self) -> [Vec<i64>; 3] {
        std::array::from_fn(|axis| {
            (0..self.batch).map(|b| (0..self.len).map(|t| self.get(axis, b, t)).max().unwrap_or(0)).collect()
        })
    }

    /// `offset[axis][b] + 1 ..= offset[axis][b] + len` on every axis: how upstream numbers
    /// the tokens that follow a cached prefix at inference.
    pub fn following(offset: &[Vec<i64>; 3], len: usize) -> Self {
        let batch = offset[0].len();
        let mut ids = Vec::with_capacity(3 * batch * len);
        for axis_offset in offset {
            for &o in axis_offset {
                ids.extend((1..=len as i64).map(|i| o + i));
            }
        }
        MropePositions { batch, len, ids }
    }

    /// Text-path rotary tables `(cos, sin)`, each `(B, 1, T, head_dim)`.
    pub fn tables(
        &self,
        head_dim: usize,
        theta: f64,
        section: [usize; 3],
        device: &Device,
    ) -> (Tensor<4>, Tensor<4>) {
        let inv = inverse_frequencies(head_dim, theta as f32);
        let axis_of = |j: usize| match j % 3 {
            1 if j < 3 * section[1] => 1,
            2 if j < 3 * section[2] => 2,
            _ => 0,
        };
        let mut angles = Vec::with_capacity(self.batch * self.len * head_dim);
        for b in 0..self.batch {
            for t in 0..self.len {
                let half: Vec<f32> =
                    inv.iter().enumerate().map(|(j, f)| self.get(axis_of(j), b, t) as f32 * f).collect();
                angles.extend_from_slice(&half);
                angles.extend_from_slice(&half);
            }
        }
        let (cos, sin) = tables(angles, head_dim, device);
        let shape = [self.batch, 1, self.len, head_dim];
        (cos.reshape(shape), sin.reshape(shape))
    }
}

/// The special tokens that shape the positions of a prompt.
#[derive(Clone, Copy, Debug)]
pub struct VisionTokens {
    pub image: i64,
    pub video: i64,
    pub vision_start: i64,
}

/// Qwen3-VL's `get_rope_index` for images (no video): tokens whose `mask` is 0 are skipped
/// when numbering and get position 1; text runs count up on all three axes; an image
/// block of `h × w` merged tokens gets `(start, start + row, start + column)`; text after
/// an image resumes at one past the largest position so far. `grids` are the images'
/// patch grids in order over the whole batch; `merge` is the vision merge size.
pub fn rope_index(
    tokens: &[Vec<i64>],
    mask: &[Vec<bool>],
    grids: &[[usize; 3]],
    merge: usize,
    special: VisionTokens,
) -> Result<MropePositions, String> {
    let batch = tokens.len();
    let len = tokens.first().map_or(0, Vec::len);
    let mut ids = vec![1i64; 3 * batch * len];
    let mut image_index = 0;
    for b in 0..batch {
        let kept: Vec<usize> = (0..len).filter(|&t| mask[b][t]).collect();
        let seq: Vec<i64> = kept.iter().map(|&t| tokens[b][t]).collect();
        let images = seq.windows(2).filter(|w| w[0] == special.vision_start && w[1] == special.image).count();
        let mut columns: [Vec<i64>; 3] = Default::default();
        let mut next = 0i64;
        let mut st = 0usize;
        for _ in 0..images {
            let Some(ed) = seq[st..].iter().position(|&x| x == special.image).map(|p| p + st) else {
                return Err(format!("sample {b}: an image block has no image token"));
            };
            let Some(&[gt, gh, gw]) = grids.get(image_index) else {
                return Err(format!("sample {b}: more image blocks than image grids ({})", grids.len()));
            };
            image_index += 1;
            let (lt, lh, lw) = (gt, gh / merge, gw / merge);
            for i in 0..(ed - st) as i64 {
                for column in &mut columns {
                    column.push(next + i);
                }
            }
            let base = next + (ed - st) as i64;
            for ti in 0..lt {
                for hi in 0..lh {
                    for wi in 0..lw {
                        columns[0].push(base + ti as i64);
                        columns[1].push(base + hi as i64);
                        columns[2].push(base + wi as i64);
                    }
                }
            }
            next = columns.iter().flat_map(|c| c.iter()).max().map_or(0, |m| m + 1);
            st = ed + lt * lh * lw;
        }
        if st < seq.len() {
            for i in 0..(seq.len() - st) as i64 {
                for column in &mut columns {
                    column.push(next + i);
                }
            }
        }
        if columns[0].len() != kept.len() {
            return Err(format!(
                "sample {b}: {} kept tokens but the image grids account for {}",
                kept.len(),
                columns[0].len()
            ));
        }
        for (axis, column) in columns.iter().enumerate() {
            for (&t, &p) in kept.iter().zip(column) {
                ids[(axis * batch + b) * len + t] = p;
            }
        }
    }
    Ok(MropePositions { batch, len, ids })
}
