//! How each owner's tokens spread over the expert slots, and how much of it goes to the
//! owner's own slot (the issue-18 question "does each family go mostly to its owner?").

use serde::Serialize;

use robofl_model::routing::normalized_entropy;

/// How one owner's tokens spread over the experts of one layer and path (or one router).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OwnerRouting {
    /// Mean dense probability of each expert slot.
    pub usage: Vec<f64>,
    /// Share of tokens whose most probable expert is each slot.
    pub top1: Vec<f64>,
    /// Mean token entropy over ln E (1: uniform, 0: one expert).
    pub entropy: f64,
    /// Tokens measured (summed over the layer and path's expert banks).
    pub tokens: usize,
}

/// Over the clients' families of one group or router: where their tokens go relative to
/// their owners' slots.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct OwnerAffinity {
    /// Mean share of a family's tokens whose most probable expert is its owner's slot
    /// (1/E when routing ignores the owner).
    pub top1: f64,
    /// Mean dense probability of the owner's slot.
    pub prob: f64,
    /// Families more than half of whose tokens pick their owner's slot first.
    pub majority: usize,
    /// Client families measured.
    pub families: usize,
}

/// [`OwnerAffinity`] of `rows` (one per owner) for the owners that have a slot.
pub fn owner_affinity(slots: &[Option<usize>], rows: &[OwnerRouting]) -> Option<OwnerAffinity> {
    let owned: Vec<(usize, &OwnerRouting)> =
        slots.iter().zip(rows).filter_map(|(s, r)| s.map(|s| (s, r))).collect();
    let share = |s: usize, r: &OwnerRouting| r.top1.get(s).copied().unwrap_or(0.0);
    if owned.is_empty() {
        return None;
    }
    let n = owned.len() as f64;
    Some(OwnerAffinity {
        top1: owned.iter().map(|(s, r)| share(*s, r)).sum::<f64>() / n,
        prob: owned.iter().map(|(s, r)| r.usage.get(*s).copied().unwrap_or(0.0)).sum::<f64>() / n,
        majority: owned.iter().filter(|(s, r)| share(*s, r) > 0.5).count(),
        families: owned.len(),
    })
}

/// Accumulates the probabilities of one owner's tokens.
#[derive(Default)]
pub(crate) struct Accumulator {
    usage: Vec<f64>,
    top1: Vec<f64>,
    entropy: f64,
    tokens: usize,
}

impl Accumulator {
    pub(crate) fn add(&mut self, row: &[f32]) {
        let e = row.len();
        if self.usage.is_empty() {
            (self.usage, self.top1) = (vec![0.0; e], vec![0.0; e]);
        }
        for (u, p) in self.usage.iter_mut().zip(row) {
            *u += *p as f64;
        }
        self.entropy += normalized_entropy(row.iter().map(|p| *p as f64));
        self.top1[top_expert(row)] += 1.0;
        self.tokens += 1;
    }

    /// Add `other`'s tokens to these (a layer and path pooled from its routers).
    pub(crate) fn merge(&mut self, other: &Accumulator) {
        if self.usage.is_empty() {
            (self.usage, self.top1) = (vec![0.0; other.usage.len()], vec![0.0; other.top1.len()]);
        }
        for (into, v) in self.usage.iter_mut().zip(&other.usage) {
            *into += v;
        }
        for (into, v) in self.top1.iter_mut().zip(&other.top1) {
            *into += v;
        }
        self.entropy += other.entropy;
        self.tokens += other.tokens;
    }

    pub(crate) fn finish(self) -> OwnerRouting {
        let n = self.tokens.max(1) as f64;
        OwnerRouting {
            usage: self.usage.iter().map(|v| v / n).collect(),
            top1: self.top1.iter().map(|v| v / n).collect(),
            entropy: self.entropy / n,
            tokens: self.tokens,
        }
    }
}

/// The most probable expert of one token's probabilities (the first of equals).
pub(crate) fn top_expert(row: &[f32]) -> usize {
    (0..row.len()).fold(0, |best, j| if row[j] > row[best] { j } else { best })
}

/// A one-token routing whose usage equals its top-1 shares (the probes' unit tests).
#[cfg(test)]
pub(crate) fn routing(top1: Vec<f64>) -> OwnerRouting {
    OwnerRouting { usage: top1.clone(), top1, entropy: 0.0, tokens: 1 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affinity_counts_only_owners_with_a_slot_and_their_majorities() {
        let slots = [Some(0), Some(1), None];
        let rows = [routing(vec![0.6, 0.4]), routing(vec![0.7, 0.3]), routing(vec![0.0, 1.0])];
        let a = owner_affinity(&slots, &rows).unwrap();
        // family 0: 0.6 on its slot (a majority); family 1: 0.3 on its slot; the server
        // task is left out
        assert!((a.top1 - 0.45).abs() < 1e-12);
        assert_eq!((a.majority, a.families), (1, 2));
        assert_eq!(owner_affinity(&[None], &rows[..1]), None);
    }

    #[test]
    fn accumulator_averages_probabilities_and_counts_first_choices() {
        let mut acc = Accumulator::default();
        acc.add(&[0.75, 0.25]);
        acc.add(&[0.25, 0.75]);
        acc.add(&[0.5, 0.5]);
        let r = acc.finish();
        assert_eq!(r.tokens, 3);
        assert!((r.usage[0] - 0.5).abs() < 1e-12);
        // a tie goes to the first expert
        assert!((r.top1[0] - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn merged_accumulators_equal_one_over_all_their_tokens() {
        let rows: [&[f32]; 3] = [&[0.75, 0.25], &[0.25, 0.75], &[0.5, 0.5]];
        let mut whole = Accumulator::default();
        rows.iter().for_each(|r| whole.add(r));
        let (mut first, mut second) = (Accumulator::default(), Accumulator::default());
        first.add(rows[0]);
        rows[1..].iter().for_each(|r| second.add(r));
        let mut merged = Accumulator::default();
        merged.merge(&first);
        merged.merge(&Accumulator::default());
        merged.merge(&second);
        assert_eq!(merged.finish(), whole.finish());
    }
}
