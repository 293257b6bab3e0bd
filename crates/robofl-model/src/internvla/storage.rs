//! How a loaded InternVLA-A1 base is held in memory ([`BaseStorage`]), and the narrowing
//! of the frozen matrices a bf16 checkpoint stores to bf16 that
//! [`super::checkpoint::load_stored`] applies batch by batch.

use std::collections::BTreeSet;

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{DType, Tensor};

use super::InternVlaA1;
use crate::optim::replace_leaf;
use crate::TrainScope;

/// How the loaded frozen base is held in memory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BaseStorage {
    /// Every tensor widened to f32: the fastest on CPU, and what parity runs.
    #[default]
    F32,
    /// The projection matrices and the token table that the checkpoint stores in bf16
    /// are kept in bf16 (exactly the checkpoint's values) and widened for each product,
    /// so results are those of [`BaseStorage::F32`] with about half the resident base.
    /// Norms, convolutions, biases, adapters and the action head stay f32.
    Bf16,
}

impl BaseStorage {
    pub fn name(self) -> &'static str {
        match self {
            BaseStorage::F32 => "f32",
            BaseStorage::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for BaseStorage {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(BaseStorage::F32),
            "bf16" => Ok(BaseStorage::Bf16),
            other => Err(format!("'{other}' is no base storage; choose f32 or bf16")),
        }
    }
}

/// The frozen base parameters among `keys` that only ever enter a product through
/// [`robofl_adapters::Dense::forward`] or the token lookup, which widen them, cast to bf16;
/// any other parameter stays as it is.
pub(super) fn keep_in_bf16(model: InternVlaA1, keys: &BTreeSet<String>) -> InternVlaA1 {
    struct Narrower<'a> {
        path: Vec<String>,
        containers: Vec<String>,
        keys: &'a BTreeSet<String>,
    }
    impl ModuleMapper for Narrower<'_> {
        fn enter_module(&mut self, name: &str, container_type: &str) {
            self.path.push(name.to_string());
            self.containers.push(container_type.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
            self.containers.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let key = self.path.join(".");
            let dense_weight = self.containers.last().is_some_and(|c| c == "Struct:Dense")
                && self.path.last().is_some_and(|p| p == "weight");
            // The action head trains in federated rounds: it stays f32.
            let frozen = !TrainScope::AdaptersAndHead.trains(&key);
            if D == 2 && frozen && (dense_weight || key == "embed_tokens") && self.keys.contains(&key) {
                param.map(|t| replace_leaf(t, |value| value.cast(DType::BF16)))
            } else {
                param
            }
        }
    }
    model.map(&mut Narrower { path: Vec::new(), containers: Vec::new(), keys })
}
