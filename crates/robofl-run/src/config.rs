//! The run config: one TOML file shared by `robofl simulate`, `robofl server` and every
//! `robofl client` of a federation, so all of them build the same strategies and clients.
//! Its embedded default is `configs/simulate/builtin.toml`.

use std::path::{Path, PathBuf};

use robofl_adapters::{LoraConfig, RouterInput};
use robofl_federation::method::Method;
use robofl_federation::mosaic::MosaicConfig;
use robofl_lerobot::DatasetConfig;
use robofl_model::optim::OptimConfig;
use serde::{Deserialize, Serialize};

use crate::RunError;

const DEFAULT: &str = include_str!("../../../configs/simulate/builtin.toml");
const DEFAULT_FILE: &str = "configs/simulate/builtin.toml";

/// `action_frames`: which robots the built-in suite's families are recorded on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionFrames {
    /// Every family on robots that read the table's axes.
    #[default]
    Table,
    /// Every family on its own robot ([`robofl_data::Family::own_action_frame`]).
    PerFamily,
}

impl ActionFrames {
    /// The built-in suite on these robots.
    pub fn builtin_suite(self) -> robofl_data::TaskSuite {
        match self {
            ActionFrames::Table => robofl_data::TaskSuite::builtin(),
            ActionFrames::PerFamily => robofl_data::TaskSuite::builtin().with_family_action_frames(),
        }
    }
}

/// `[base]`: the frozen base every method adapts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseConfig {
    /// A base checkpoint directory; empty: pretrain one into `<run>/base/`.
    pub checkpoint: String,
    pub pretrain_steps: usize,
    pub pretrain_batch_size: usize,
    pub pretrain_lr: f64,
    /// Action noise of the (weaker) pretraining corpus.
    pub pretrain_noise: f32,
    pub pretrain_episodes: usize,
}

/// `[routing]`: routed experts, wherever they route — MoSAIC's server, FedMoE's and
/// FedVLA's clients and servers (paper, "MoSAIC Configuration").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoutingConfig {
    /// k_route: experts each token is routed to.
    pub top_k: usize,
    /// λ_aux, the load-balancing weight.
    pub lambda_aux: f32,
    /// Learning-rate multiplier of the selection routers relative to the experts (the
    /// paper trains both at one rate: 1).
    pub router_lr_scale: f64,
    /// What MoSAIC's server routers read: `"token"` (the paper's `π_m(z)`) or
    /// `"token-and-task"`, the token and its sample's pooled understanding-path input (a
    /// study of docs/results/routing.md, outside the paper).
    pub router_input: RouterInput,
}

/// The largest λ_assign accepted: far past where the routed loss stops mattering to the
/// routers (Adam sees only the direction of their gradient), and small enough that the
/// weighted term cannot overflow `f32`.
const MAX_ROUTER_ASSIGNMENT_WEIGHT: f32 = 1e4;

/// `[mosaic]`: what only the MoSAIC server reads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MosaicSection {
    /// λ_FARD.
    pub lambda_fard: f32,
    /// Rounds of λ_FARD's linear warm-up.
    pub fard_warmup_rounds: usize,
    /// Of each round's server steps, how many first train the routers alone.
    pub router_warmup_steps: usize,
    /// Of the router warm-up steps, how many first explore (each token served by one
    /// expert sampled from its router; a study of docs/results/routing.md, outside the
    /// paper).
    pub router_exploration_steps: usize,
    /// Of the router warm-up steps, how many come first and train the routers to predict
    /// each sample's best single expert (router assignment; a study of
    /// docs/results/routing.md, outside the paper).
    pub router_assignment_steps: usize,
    /// λ_assign: router assignment's weight against the routed loss.
    pub router_assignment_weight: f32,
}

/// The paper's values, as MoSAIC's own defaults.
impl Default for RoutingConfig {
    fn default() -> Self {
        let m = MosaicConfig::default();
        RoutingConfig {
            top_k: m.top_k,
            lambda_aux: m.lambda_aux,
            router_lr_scale: 1.0,
            router_input: m.router_input,
        }
    }
}

impl Default for MosaicSection {
    fn default() -> Self {
        let m = MosaicConfig::default();
        MosaicSection {
            lambda_fard: m.lambda_fard,
            fard_warmup_rounds: m.fard_warmup_rounds,
            router_warmup_steps: m.router_warmup_steps,
            router_exploration_steps: m.router_exploration_steps,
            router_assignment_steps: m.router_assignment_steps,
            router_assignment_weight: m.router_assignment_weight,
        }
    }
}

/// `[fedmoe]`: the FedMoE and FedVLA-style expert counts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FedMoeConfig {
    /// E, global experts; 0: the number of clients.
    pub experts: usize,
    /// E_c, experts per FedMoE client; 0: E / 2.
    pub client_experts: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Model preset or TOML file.
    pub model: String,
    /// Task-silo manifest: an embedded name or a TOML file.
    pub manifest: String,
    pub seed: u64,
    pub methods: Vec<Method>,
    pub rounds: usize,
    /// L, local steps per round.
    pub local_steps: usize,
    /// M, server steps per round.
    pub server_steps: usize,
    pub client_batch_size: usize,
    pub server_batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    pub final_lr: f64,
    /// Warm-up steps as a fraction of each optimizer's total steps.
    pub warmup_fraction: f64,
    pub episodes_per_task: usize,
    pub min_participants: usize,
    pub eval_episodes: usize,
    pub eval_execute: usize,
    pub base: BaseConfig,
    pub lora: LoraConfig,
    #[serde(default)]
    pub routing: RoutingConfig,
    #[serde(default)]
    pub mosaic: MosaicSection,
    pub fedmoe: FedMoeConfig,
    /// Train on a LeRobot dataset instead of the built-in suite (the manifest's task
    /// names are the dataset's task strings). Evaluation is then the held-out action
    /// error of `eval_holdout_episodes` episodes per task.
    #[serde(default)]
    pub dataset: Option<DatasetConfig>,
    #[serde(default = "default_holdout")]
    pub eval_holdout_episodes: usize,
    /// A study knob, not the paper's protocol (0, the default, is the paper's): the
    /// server also holds this many episodes of every *client* task, recorded from their
    /// own seed (never a client's episodes), so that its data rewards routing each
    /// family to its owner's expert. Built-in suite only.
    #[serde(default)]
    pub server_client_task_episodes: usize,
    /// A study knob, not the paper's protocol (`"table"`, the default, is the paper's):
    /// `"per-family"` records every family on its own robot, whose action axes differ from
    /// the table's and from one another's ([`robofl_data::Family::own_action_frame`]). The
    /// base is still pretrained on the table's axes. Built-in suite only.
    #[serde(default)]
    pub action_frames: ActionFrames,
    /// Where this config came from (a file, or the embedded default), for errors.
    #[serde(skip)]
    pub origin: String,
}

fn default_holdout() -> usize {
    1
}

/// Keys that moved, with where they live now: an old config is refused with a pointer,
/// never half-read.
const MOVED_KEYS: [(&str, &str, &str); 2] = [
    ("mosaic", "top_k", "[routing] top_k (FedMoE and FedVLA route too)"),
    ("mosaic", "lambda_aux", "[routing] lambda_aux (FedMoE and FedVLA balance their routers too)"),
];

impl RunConfig {
    pub fn embedded_default() -> Self {
        Self::parse(DEFAULT, DEFAULT_FILE).expect("the embedded default is valid")
    }

    pub fn parse(text: &str, file: &str) -> Result<Self, RunError> {
        let bad = |message: String| RunError::Config { file: file.into(), message };
        if let Ok(table) = text.parse::<toml::Table>() {
            for (section, key, now) in MOVED_KEYS {
                if table.get(section).and_then(|s| s.get(key)).is_some() {
                    return Err(bad(format!("[{section}] {key} has moved to {now}")));
                }
            }
        }
        let mut c: RunConfig = robofl_data::toml_file::from_str(text).map_err(bad)?;
        c.origin = file.to_string();
        c.check(file)?;
        Ok(c)
    }

    /// Values that parse but make no sense; `file` names where they came from.
    fn check(&self, file: &str) -> Result<(), RunError> {
        self.check_values().map_err(|message| RunError::Config { file: file.into(), message })
    }

    /// Every value on its own (what needs the model or the manifest is checked where they
    /// are known, in [`crate::FederationParts::open`]); the message names the key.
    fn check_values(&self) -> Result<(), String> {
        let at_least_one = [
            ("rounds", self.rounds),
            ("local_steps", self.local_steps),
            ("client_batch_size", self.client_batch_size),
            ("server_batch_size", self.server_batch_size),
            ("episodes_per_task", self.episodes_per_task),
            ("min_participants", self.min_participants),
            ("eval_episodes", self.eval_episodes),
            ("eval_execute", self.eval_execute),
            ("base.pretrain_batch_size", self.base.pretrain_batch_size),
            ("base.pretrain_episodes", self.base.pretrain_episodes),
            ("routing.top_k", self.routing.top_k),
        ];
        if let Some((key, _)) = at_least_one.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{key}: must be at least 1"));
        }
        use crate::limits::{at_most, MAX_BATCH_SIZE, MAX_EPISODES_PER_TASK, MAX_EXPERTS};
        let bounded = [
            ("episodes_per_task", self.episodes_per_task, MAX_EPISODES_PER_TASK),
            ("eval_episodes", self.eval_episodes, MAX_EPISODES_PER_TASK),
            ("eval_holdout_episodes", self.eval_holdout_episodes, MAX_EPISODES_PER_TASK),
            ("server_client_task_episodes", self.server_client_task_episodes, MAX_EPISODES_PER_TASK),
            ("base.pretrain_episodes", self.base.pretrain_episodes, MAX_EPISODES_PER_TASK),
            ("client_batch_size", self.client_batch_size, MAX_BATCH_SIZE),
            ("server_batch_size", self.server_batch_size, MAX_BATCH_SIZE),
            ("base.pretrain_batch_size", self.base.pretrain_batch_size, MAX_BATCH_SIZE),
            ("fedmoe.experts", self.fedmoe.experts, MAX_EXPERTS),
            ("fedmoe.client_experts", self.fedmoe.client_experts, MAX_EXPERTS),
            ("routing.top_k", self.routing.top_k, MAX_EXPERTS),
        ];
        for (key, value, max) in bounded {
            at_most(key, value, max)?;
        }
        if self.methods.is_empty() {
            return Err("methods: names no method".into());
        }
        if self.base.checkpoint.is_empty() && self.base.pretrain_steps == 0 {
            return Err("base.pretrain_steps: must be at least 1 when base.checkpoint is empty".into());
        }
        if self.server_steps == 0 && self.methods.contains(&Method::MosaicFardPcea) {
            return Err(
                "methods: mosaic-fard-pcea needs server_steps > 0 (PCEA's evidence is the routing of \
                        the server's refinement steps)"
                    .into(),
            );
        }
        if self.routing.router_input != RouterInput::Token && !self.methods.iter().any(|m| m.is_mosaic()) {
            return Err(
                "routing.router_input: only MoSAIC's server routers read task evidence, and methods \
                        names no MoSAIC variant"
                    .into(),
            );
        }
        if self.mosaic.router_exploration_steps > self.mosaic.router_warmup_steps {
            return Err(format!(
                "mosaic.router_exploration_steps: {} exceeds mosaic.router_warmup_steps ({}); routers \
                 explore only while they train alone",
                self.mosaic.router_exploration_steps, self.mosaic.router_warmup_steps
            ));
        }
        let (assigning, exploring) =
            (self.mosaic.router_assignment_steps, self.mosaic.router_exploration_steps);
        if assigning.saturating_add(exploring) > self.mosaic.router_warmup_steps {
            return Err(format!(
                "mosaic.router_assignment_steps: {assigning} and mosaic.router_exploration_steps: \
                 {exploring} together exceed mosaic.router_warmup_steps ({}); both are parts of the \
                 router warm-up",
                self.mosaic.router_warmup_steps
            ));
        }
        let weight = self.mosaic.router_assignment_weight;
        if !(weight.is_finite() && weight > 0.0 && weight <= MAX_ROUTER_ASSIGNMENT_WEIGHT) {
            return Err(format!(
                "mosaic.router_assignment_weight: {weight} must be greater than 0 and at most \
                 {MAX_ROUTER_ASSIGNMENT_WEIGHT}"
            ));
        }
        if weight != MosaicConfig::default().router_assignment_weight
            && self.mosaic.router_assignment_steps == 0
        {
            return Err(format!(
                "mosaic.router_assignment_weight: {weight} weighs a term that only \
                 mosaic.router_assignment_steps > 0 adds (it is 0)"
            ));
        }
        self.optim(1).check().map_err(|e| e.to_string())?;
        let scale = self.routing.router_lr_scale;
        if !(scale.is_finite() && scale > 0.0) {
            return Err(format!("routing.router_lr_scale: {scale} must be finite and greater than 0"));
        }
        if !(0.0..1.0).contains(&self.warmup_fraction) {
            return Err(format!("warmup_fraction: {} must be in [0, 1)", self.warmup_fraction));
        }
        if !(self.base.pretrain_lr.is_finite() && self.base.pretrain_lr > 0.0) {
            return Err(format!(
                "base.pretrain_lr: {} must be finite and greater than 0",
                self.base.pretrain_lr
            ));
        }
        let non_negative = [
            ("base.pretrain_noise", self.base.pretrain_noise),
            ("routing.lambda_aux", self.routing.lambda_aux),
            ("mosaic.lambda_fard", self.mosaic.lambda_fard),
        ];
        if let Some((key, v)) = non_negative.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return Err(format!("{key}: {v} must be finite and at least 0"));
        }
        // The rank's upper bound needs the model; everything else about LoRA does not.
        self.lora.check(usize::MAX).map_err(|e| format!("lora.{e}"))?;
        if let Some(dataset) = &self.dataset {
            dataset.check().map_err(|e| format!("dataset.{e}"))?;
            if self.server_client_task_episodes > 0 {
                return Err(format!(
                    "server_client_task_episodes: {} on a dataset would hand the server the clients' own \
                     episodes; it is a study of the built-in suite only (set it to 0)",
                    self.server_client_task_episodes
                ));
            }
            if self.action_frames != ActionFrames::Table {
                return Err("action_frames: a dataset's actions are in its robot's own frame already; \
                            \"per-family\" turns the built-in suite's robots only (leave it out)"
                    .into());
            }
        }
        let f = &self.fedmoe;
        if f.experts != 0 && f.client_experts > f.experts {
            return Err(format!(
                "fedmoe.client_experts: {} is more than fedmoe.experts = {}",
                f.client_experts, f.experts
            ));
        }
        Ok(())
    }

    pub fn load(file: &Path) -> Result<Self, RunError> {
        let text = std::fs::read_to_string(file)
            .map_err(|source| RunError::Io { file: file.to_path_buf(), source })?;
        Self::parse(&text, &file.display().to_string())
    }

    /// The file a config came from, or the embedded default.
    pub fn load_or_default(file: Option<&PathBuf>) -> Result<Self, RunError> {
        match file {
            Some(f) => Self::load(f),
            None => Ok(Self::embedded_default()),
        }
    }

    /// Check the config after overrides (command-line flags) changed it in place.
    pub fn recheck(self, what: &str) -> Result<Self, RunError> {
        self.check(what)?;
        Ok(self)
    }

    /// The schedule of an optimizer that runs `total_steps` steps.
    pub fn optim(&self, total_steps: usize) -> OptimConfig {
        OptimConfig {
            lr: self.lr,
            final_lr: self.final_lr,
            warmup_steps: (self.warmup_fraction * total_steps as f64).round() as usize,
            decay_steps: total_steps,
            router_lr_scale: self.routing.router_lr_scale,
            ..OptimConfig::default()
        }
    }

    /// MoSAIC's settings for one of its variants.
    pub fn mosaic_config(&self, method: Method) -> MosaicConfig {
        MosaicConfig {
            top_k: self.routing.top_k,
            fard: method.uses_fard(),
            pcea: method.uses_pcea(),
            lambda_aux: self.routing.lambda_aux,
            lambda_fard: self.mosaic.lambda_fard,
            fard_warmup_rounds: self.mosaic.fard_warmup_rounds,
            router_warmup_steps: self.mosaic.router_warmup_steps,
            router_exploration_steps: self.mosaic.router_exploration_steps,
            router_assignment_steps: self.mosaic.router_assignment_steps,
            router_assignment_weight: self.mosaic.router_assignment_weight,
            router_input: self.routing.router_input,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_config_parses_and_bad_methods_are_named() {
        let c = RunConfig::embedded_default();
        assert_eq!(c.manifest, "builtin");
        let text = toml::to_string(&c).unwrap().replace("\"fedmoe\"", "\"fedsgd\"");
        let err = RunConfig::parse(&text, "sim.toml").unwrap_err().to_string();
        assert!(err.contains("sim.toml") && err.contains("fedsgd"), "{err}");
    }

    #[test]
    fn robofl_names_the_full_method_in_a_config() {
        let c = RunConfig::embedded_default();
        let text = toml::to_string(&c).unwrap().replace("\"mosaic-fard-pcea\"", "\"robofl\"");
        let parsed = RunConfig::parse(&text, "sim.toml").unwrap();
        assert_eq!(parsed.methods, c.methods);
    }

    #[test]
    fn task_evidence_routers_need_a_mosaic_method() {
        let with_evidence = DEFAULT.replace("[routing]\n", "[routing]\nrouter_input = \"token-and-task\"\n");
        assert!(with_evidence.contains("token-and-task"), "the default has a [routing] table");
        let parsed = RunConfig::parse(&with_evidence, "ev.toml").unwrap();
        assert_eq!(parsed.routing.router_input, RouterInput::TokenAndTask);
        assert_eq!(parsed.mosaic_config(Method::Mosaic).router_input, RouterInput::TokenAndTask);
        let mut c = parsed;
        c.methods = vec![Method::FedAvg, Method::FedMoe];
        let text = toml::to_string(&c).unwrap();
        let err = RunConfig::parse(&text, "ev.toml").unwrap_err().to_string();
        assert!(err.contains("ev.toml") && err.contains("routing.router_input"), "{err}");
    }

    #[test]
    fn router_assignment_weight_reaches_the_mosaic_server() {
        let text = DEFAULT.replace(
            "[mosaic]\n",
            "[mosaic]\nrouter_warmup_steps = 4\nrouter_assignment_steps = 4\nrouter_assignment_weight = 10.0\n",
        );
        let parsed = RunConfig::parse(&text, "assign.toml").unwrap();
        let mosaic = parsed.mosaic_config(Method::Mosaic);
        assert_eq!((mosaic.router_assignment_steps, mosaic.router_assignment_weight), (4, 10.0));
        let absent = RunConfig::parse(DEFAULT, "default.toml").unwrap().mosaic_config(Method::Mosaic);
        assert_eq!(absent.router_assignment_weight, 1.0, "λ_assign is 1 when absent");
    }

    #[test]
    fn moved_routing_keys_are_refused_with_their_new_place() {
        let text = DEFAULT.replace("[mosaic]\n", "[mosaic]\ntop_k = 2\n");
        let err = RunConfig::parse(&text, "old.toml").unwrap_err().to_string();
        assert!(err.contains("old.toml") && err.contains("[routing] top_k"), "{err}");
        let text = DEFAULT.replace("[mosaic]\n", "[mosaic]\nlambda_aux = 0.01\n");
        let err = RunConfig::parse(&text, "old.toml").unwrap_err().to_string();
        assert!(err.contains("[routing] lambda_aux"), "{err}");
    }
}
