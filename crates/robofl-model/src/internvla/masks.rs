//! Upstream's attention masks (openpi's `make_att_2d_masks`): each token carries a
//! padding flag and a block flag; block flags are summed along the sequence, and query
//! `i` may attend key `j` iff `cum[j] ≤ cum[i]` and both are real tokens. A padded query
//! row is masked everywhere (its softmax is uniform, as upstream's is).

use burn::tensor::{Device, Tensor, TensorData};

/// Upstream's additive mask value (`OPENPI_ATTENTION_MASK_VALUE`).
pub const MASK_VALUE: f32 = -2.3819763e38;

/// Padding and block-start flags of one segment of tokens, per sample.
#[derive(Clone, Debug)]
pub struct SegmentMask {
    /// `(B, T)`: real token.
    pub pad: Vec<Vec<bool>>,
    /// `(T)`: this token opens a new block (the same for every sample).
    pub block_start: Vec<bool>,
}

impl SegmentMask {
    pub fn new(pad: Vec<Vec<bool>>, block_start: Vec<bool>) -> Self {
        SegmentMask { pad, block_start }
    }

    pub fn concat(parts: &[&SegmentMask]) -> SegmentMask {
        let batch = parts[0].pad.len();
        let pad = (0..batch).map(|b| parts.iter().flat_map(|p| p.pad[b].iter().copied()).collect()).collect();
        let block_start = parts.iter().flat_map(|p| p.block_start.iter().copied()).collect();
        SegmentMask { pad, block_start }
    }

    pub fn len(&self) -> usize {
        self.block_start.len()
    }

    pub fn is_empty(&self) -> bool {
        self.block_start.is_empty()
    }

    /// `(B, T, T)` allowed pairs of `make_att_2d_masks`.
    fn allowed(&self) -> Vec<Vec<Vec<bool>>> {
        let mut cum = Vec::with_capacity(self.len());
        let mut sum = 0usize;
        for &start in &self.block_start {
            sum += start as usize;
            cum.push(sum);
        }
        self.pad
            .iter()
            .map(|pad| {
                (0..self.len())
                    .map(|i| (0..self.len()).map(|j| cum[j] <= cum[i] && pad[i] && pad[j]).collect())
                    .collect()
            })
            .collect()
    }
}

/// The additive bias `(B, 1, T_q, T_past + T_q)` for `segment` after cached keys whose
/// padding is `past_pad` (`(B, T_past)`; empty for no cache). Cached keys are open to
/// every query exactly when they are real tokens (upstream's inference masks).
pub fn attention_bias(past_pad: &[Vec<bool>], segment: &SegmentMask, device: &Device) -> Tensor<4> {
    let allowed = segment.allowed();
    let batch = segment.pad.len();
    let t = segment.len();
    let past = past_pad.first().map_or(0, Vec::len);
    let mut data = Vec::with_capacity(batch * t * (past + t));
    for b in 0..batch {
        for row in &allowed[b] {
            if past > 0 {
                data.extend(past_pad[b].iter().map(|&ok| if ok { 0.0 } else { MASK_VALUE }));
            }
            data.extend(row.iter().map(|&ok| if ok { 0.0 } else { MASK_VALUE }));
        }
    }
    Tensor::from_data(TensorData::new(data, [batch, 1, t, past + t]), device)
}
