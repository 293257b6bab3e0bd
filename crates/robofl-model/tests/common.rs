#![allow(dead_code)]
use burn::tensor::{Device, Tensor};
use robofl_adapters::AdapterKind;
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_data::{Demonstration, FrameSpec, TrainingFrame};
use robofl_model::batch::{Batcher, TrainingBatch};
use robofl_model::{ModelConfig, WorldActionModel};

pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

pub fn assert_close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((*g as f64 - w).abs() <= tol, "index {i}: got {g}, want {w}");
    }
}

pub struct Fixture {
    pub config: ModelConfig,
    pub spec: FrameSpec,
    pub batcher: Batcher,
    pub demos: Vec<Demonstration>,
}

pub fn fixture() -> Fixture {
    let config = ModelConfig::preset("tiny").unwrap();
    let spec = config.frame_spec().unwrap();
    let batcher = Batcher::new(&config, ACTION_DIM);
    let suite = TaskSuite::builtin();
    let demos = collect_demonstrations(&suite, &[0, 6, 9, 14], 1, 4, 0.0);
    Fixture { config, spec, batcher, demos }
}

impl Fixture {
    pub fn frames(&self) -> Vec<TrainingFrame> {
        self.demos.iter().map(|d| self.spec.frame(d, 1)).collect()
    }

    pub fn batch(&self, frames: &[TrainingFrame], device: &Device) -> TrainingBatch {
        let refs: Vec<&TrainingFrame> = frames.iter().collect();
        self.batcher.training(&refs, device)
    }

    pub fn model(&self, kind: &AdapterKind, device: &Device) -> WorldActionModel {
        WorldActionModel::new(&self.config, kind, 11, device)
    }
}
