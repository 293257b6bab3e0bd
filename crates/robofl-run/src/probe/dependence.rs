//! What a router's choice depends on. A router can be selective (low entropy) without
//! choosing by task: it may instead split tokens by the flow-matching time or by their
//! place in the action chunk. Over the clients' families' tokens of one layer and path,
//! the uncertainty coefficient `U(X) = I(X; top-1) / H(top-1)` says which share of the
//! top-1 expert choice each factor `X` explains (0: the choice ignores it, 1: it
//! determines the choice), for `X` = the client family, the task, the frame's phase in
//! its episode (in [`PHASE_BINS`] equal parts), the flow time (in [`TIME_BINS`] equal
//! bins of `[0, 1]`) and the token's position among its path's pooled tokens (on the
//! action path, the step of the action chunk), each within one
//! module's router; and, of the group's pooled choice, the module.

use serde::Serialize;

/// Equal-width bins of the flow time `t ∈ [0, 1]`.
pub const TIME_BINS: usize = 4;
/// Equal parts of an episode a frame's phase is counted in.
pub const PHASE_BINS: usize = 4;

/// Joint counts of one factor's values (rows) against the top-1 expert (columns).
#[derive(Clone, Debug, Default)]
pub struct Contingency {
    counts: Vec<Vec<f64>>,
}

impl Contingency {
    pub fn add(&mut self, value: usize, expert: usize, experts: usize) {
        if self.counts.len() <= value {
            self.counts.resize(value + 1, Vec::new());
        }
        let row = &mut self.counts[value];
        if row.len() < experts {
            row.resize(experts, 0.0);
        }
        row[expert] += 1.0;
    }

    /// `H(top-1)` in nats, over every counted token.
    pub fn choice_entropy(&self) -> f64 {
        entropy(&self.column_totals())
    }

    /// `I(X; top-1) / H(top-1)`; 0 when the choice never varies (nothing to explain).
    pub fn uncertainty_coefficient(&self) -> f64 {
        let columns = self.column_totals();
        let h_choice = entropy(&columns);
        if h_choice <= f64::EPSILON {
            return 0.0;
        }
        let total: f64 = columns.iter().sum();
        let conditional: f64 = self
            .counts
            .iter()
            .map(|row| {
                let n: f64 = row.iter().sum();
                n / total * entropy(row)
            })
            .sum();
        ((h_choice - conditional) / h_choice).clamp(0.0, 1.0)
    }

    fn column_totals(&self) -> Vec<f64> {
        let width = self.counts.iter().map(Vec::len).max().unwrap_or(0);
        (0..width).map(|e| self.counts.iter().map(|r| r.get(e).copied().unwrap_or(0.0)).sum()).collect()
    }
}

/// Entropy in nats of the distribution proportional to `counts`.
fn entropy(counts: &[f64]) -> f64 {
    let total: f64 = counts.iter().sum();
    if total <= 0.0 {
        return 0.0;
    }
    // `+ 0.0` turns the -0.0 of a single certain outcome into 0.
    counts.iter().filter(|c| **c > 0.0).map(|c| -(c / total) * (c / total).ln()).sum::<f64>().max(0.0) + 0.0
}

/// The flow-time bin of `t`.
pub fn time_bin(t: f32) -> usize {
    ((t.clamp(0.0, 1.0) * TIME_BINS as f32) as usize).min(TIME_BINS - 1)
}

/// The phase bin of step `step` of an episode of `len` steps.
pub fn phase_bin(step: usize, len: usize) -> usize {
    (step * PHASE_BINS / len.max(1)).min(PHASE_BINS - 1)
}

/// What is known of one routed token besides its choice.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TokenFactors {
    /// The owner's slot.
    pub family: usize,
    pub task: usize,
    pub phase_bin: usize,
    pub time_bin: usize,
    /// Position among the path's pooled tokens of its sample: the chunk step on the action
    /// path, the patch or word on U, the latent on G (`None` for the state projection's
    /// single token).
    pub position: Option<usize>,
}

/// The factors of one module's router.
#[derive(Clone, Debug, Default)]
struct ModuleFactors {
    family: Contingency,
    task: Contingency,
    phase: Contingency,
    time: Contingency,
    position: Option<Contingency>,
    tokens: f64,
    /// Tokens seen again with the flow noise redrawn, and how many kept their choice.
    redrawn: f64,
    kept_choice: f64,
}

impl ModuleFactors {
    /// `Σ_e p_e²` of the top-1 marginal: how often two independent draws agree.
    fn chance_agreement(&self) -> f64 {
        let columns = self.family.column_totals();
        let total: f64 = columns.iter().sum();
        if total <= 0.0 {
            return 0.0;
        }
        columns.iter().map(|c| (c / total).powi(2)).sum()
    }
}

/// Accumulates one layer and path over the clients' families: each module's router on its
/// own (a group pools several routers, and which router it is would otherwise dominate),
/// plus the module as a factor of the pooled choice.
#[derive(Clone, Debug, Default)]
pub struct DependenceAccumulator {
    modules: Vec<(String, ModuleFactors)>,
    module: Contingency,
}

impl DependenceAccumulator {
    /// One token of `module`, its factors and its top-1 expert out of `experts`.
    pub fn add(&mut self, module: &str, token: TokenFactors, expert: usize, experts: usize) {
        let index = match self.modules.iter().position(|(name, _)| name == module) {
            Some(i) => i,
            None => {
                self.modules.push((module.to_string(), ModuleFactors::default()));
                self.modules.len() - 1
            }
        };
        self.module.add(index, expert, experts);
        let factors = &mut self.modules[index].1;
        factors.family.add(token.family, expert, experts);
        factors.task.add(token.task, expert, experts);
        factors.phase.add(token.phase_bin, expert, experts);
        factors.time.add(token.time_bin, expert, experts);
        if let Some(p) = token.position {
            factors.position.get_or_insert_with(Contingency::default).add(p, expert, experts);
        }
        factors.tokens += 1.0;
    }

    /// One token of `module` seen again with the flow noise redrawn: did its top-1 stay?
    pub fn add_redraw(&mut self, module: &str, kept_choice: bool) {
        if let Some((_, factors)) = self.modules.iter_mut().find(|(name, _)| name == module) {
            factors.redrawn += 1.0;
            factors.kept_choice += f64::from(u8::from(kept_choice));
        }
    }

    /// Token-weighted means over the group's modules, and the module factor.
    pub fn finish(&self, experts: usize) -> RoutingDependence {
        let ln_e = (experts.max(2) as f64).ln();
        let total: f64 = self.modules.iter().map(|(_, f)| f.tokens).sum::<f64>().max(1.0);
        let mean = |value: &dyn Fn(&ModuleFactors) -> f64| {
            self.modules.iter().map(|(_, f)| f.tokens / total * value(f)).sum::<f64>()
        };
        let has_position = self.modules.iter().any(|(_, f)| f.position.is_some());
        let redrawn: f64 = self.modules.iter().map(|(_, f)| f.redrawn).sum();
        let kept_under_redraw = (redrawn > 0.0).then(|| {
            let kept: f64 = self.modules.iter().map(|(_, f)| f.kept_choice).sum();
            let chance: f64 = self.modules.iter().map(|(_, f)| f.redrawn * f.chance_agreement()).sum();
            (kept / redrawn, chance / redrawn)
        });
        RoutingDependence {
            choice_entropy: mean(&|f| f.family.choice_entropy()) / ln_e,
            by_module: self.module.uncertainty_coefficient(),
            by_family: mean(&|f| f.family.uncertainty_coefficient()),
            by_task: mean(&|f| f.task.uncertainty_coefficient()),
            by_phase: mean(&|f| f.phase.uncertainty_coefficient()),
            by_flow_time: mean(&|f| f.time.uncertainty_coefficient()),
            kept_under_noise_redraw: kept_under_redraw.map(|(kept, _)| kept),
            chance_agreement: kept_under_redraw.map(|(_, chance)| chance),
            by_position: has_position
                .then(|| mean(&|f| f.position.as_ref().map_or(0.0, Contingency::uncertainty_coefficient))),
        }
    }
}

/// Which share of the top-1 choice, over the clients' families' tokens of one layer and
/// path, each factor explains. Family, flow time and position are measured within each
/// module's router and averaged over the group's modules by tokens.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RoutingDependence {
    /// Entropy of one router's top-1 choice over ln E (how much there is to explain).
    pub choice_entropy: f64,
    /// Of the group's pooled choice: which module's router it is.
    pub by_module: f64,
    pub by_family: f64,
    /// The task (it names the family too, so it explains at least as much).
    pub by_task: f64,
    /// The frame's phase in its episode.
    pub by_phase: f64,
    pub by_flow_time: f64,
    /// The token's position among its path's pooled tokens (none for the state projection).
    pub by_position: Option<f64>,
    /// Share of tokens whose top-1 stays when the flow noise is drawn again (same frames,
    /// same flow times); `None` when nothing was redrawn.
    pub kept_under_noise_redraw: Option<f64>,
    /// What that share would be if the choice were drawn afresh from its marginal
    /// (`Σ_e p_e²` per router, averaged by tokens).
    pub chance_agreement: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A token whose task is its family's and whose phase is its time bin.
    fn token(family: usize, time_bin: usize, position: Option<usize>) -> TokenFactors {
        TokenFactors { family, task: family, phase_bin: time_bin, time_bin, position }
    }

    fn table(rows: &[&[f64]]) -> Contingency {
        let mut c = Contingency::default();
        for (value, row) in rows.iter().enumerate() {
            for (expert, n) in row.iter().enumerate() {
                for _ in 0..(*n as usize) {
                    c.add(value, expert, row.len());
                }
            }
        }
        c
    }

    #[test]
    fn a_factor_that_fixes_the_choice_explains_all_of_it() {
        assert!((table(&[&[2.0, 0.0], &[0.0, 2.0]]).uncertainty_coefficient() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn an_independent_factor_explains_nothing() {
        assert!(table(&[&[1.0, 1.0], &[1.0, 1.0]]).uncertainty_coefficient().abs() < 1e-12);
        assert!(
            table(&[&[3.0, 0.0], &[5.0, 0.0]]).uncertainty_coefficient().abs() < 1e-12,
            "no choice to explain"
        );
    }

    #[test]
    fn uncertainty_coefficient_matches_a_hand_computation() {
        // [[3, 1], [1, 3]]: H(Y) = ln 2 = 0.693147; H(Y|X) = -(0.75 ln 0.75 + 0.25 ln 0.25)
        // = 0.562335; U = (0.693147 - 0.562335) / 0.693147 = 0.188722.
        let c = table(&[&[3.0, 1.0], &[1.0, 3.0]]);
        assert!((c.uncertainty_coefficient() - 0.188722).abs() < 1e-6);
        // Unequal rows and three experts: [[4, 0, 0], [1, 1, 2]]. Column totals 5, 1, 2 of 8:
        // H(Y) = 0.900256; H(Y|X) = 1/2 · 0 + 1/2 · 1.039721 = 0.519860; U = 0.422542.
        let c = table(&[&[4.0, 0.0, 0.0], &[1.0, 1.0, 2.0]]);
        assert!((c.choice_entropy() - 0.900256).abs() < 1e-6);
        assert!((c.uncertainty_coefficient() - 0.422542).abs() < 1e-6);
    }

    #[test]
    fn flow_times_fall_in_equal_bins_and_one_is_the_last() {
        assert_eq!(
            [time_bin(0.0), time_bin(0.24), time_bin(0.25), time_bin(0.99), time_bin(1.0)],
            [0, 0, 1, 3, 3]
        );
    }

    #[test]
    fn position_is_reported_only_where_tokens_have_one() {
        let mut acc = DependenceAccumulator::default();
        acc.add("q", token(0, 0, None), 0, 2);
        acc.add("q", token(1, 3, None), 1, 2);
        let d = acc.finish(2);
        assert_eq!(d.by_position, None);
        assert!((d.by_family - 1.0).abs() < 1e-12 && (d.by_flow_time - 1.0).abs() < 1e-12);
        assert!((d.choice_entropy - 1.0).abs() < 1e-12, "two equally used experts: entropy ln 2 / ln 2");
        assert_eq!(d.by_module, 0.0, "one module: nothing it could explain");
        assert_eq!((d.kept_under_noise_redraw, d.chance_agreement), (None, None), "nothing redrawn");
    }

    #[test]
    fn noise_redraws_count_kept_choices_against_the_chance_of_agreeing() {
        let mut acc = DependenceAccumulator::default();
        for (family, expert) in [(0, 0), (0, 0), (1, 1), (1, 0)] {
            acc.add("q", token(family, 0, Some(0)), expert, 2);
        }
        for kept in [true, true, true, false] {
            acc.add_redraw("q", kept);
        }
        acc.add_redraw("never routed", false);
        let d = acc.finish(2);
        assert_eq!(d.kept_under_noise_redraw, Some(0.75), "3 of 4; an unknown router's redraw is ignored");
        // top-1 marginal (3/4, 1/4): two independent draws agree 9/16 + 1/16 of the time.
        assert_eq!(d.chance_agreement, Some(0.625));
    }

    #[test]
    fn each_router_is_measured_on_its_own_so_the_module_does_not_pass_for_the_family() {
        // Two routers, each choosing by family but with the slots swapped between them.
        // Pooled, family explains nothing (every family uses both experts equally); per
        // router it decides everything, and the module alone explains nothing either.
        let mut acc = DependenceAccumulator::default();
        for (module, swap) in [("q", 0), ("k", 1)] {
            for family in 0..2 {
                for _ in 0..3 {
                    acc.add(module, token(family, 0, Some(family)), family ^ swap, 2);
                }
            }
        }
        let d = acc.finish(2);
        assert!((d.by_family - 1.0).abs() < 1e-12);
        assert!(d.by_module.abs() < 1e-12);
        assert!(d.by_flow_time.abs() < 1e-12, "one time bin");
        assert!((d.by_position.unwrap() - 1.0).abs() < 1e-12, "position equals family here");
        // A router that always picks its own slot: the module decides the pooled choice.
        let mut acc = DependenceAccumulator::default();
        for (module, slot) in [("q", 0), ("k", 1)] {
            acc.add(module, token(0, 0, None), slot, 2);
            acc.add(module, token(1, 0, None), slot, 2);
        }
        let d = acc.finish(2);
        assert!((d.by_module - 1.0).abs() < 1e-12);
        assert_eq!(d.choice_entropy, 0.0);
    }
}
