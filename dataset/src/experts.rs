//! The model's experts as `weights` runs them: one plan per expert on the CPU kernels,
//! frames preprocessed exactly as the policy does (resize + normalise), heads decoded in
//! normalised image coordinates.
//!
//! Only the experts' tensors are built (not the camera trunks or the transformer), so a
//! deterministic model costs the experts' memory alone. Experts marked `int8` run in f32
//! unless a calibration file (`midmoe quantize --out`) is given: int8 ranges are calibrated
//! per deployment, so without one the weights measure the experts as trained; with one,
//! as the robot runs them. On wgpu each expert's plan runs as one submit and one readback
//! per frame; preprocessing and decoding stay on the CPU.

use std::path::Path;
use std::sync::Arc;

use kernels::cpu::image::{ResizeShape, resize_normalize};
use kernels::gpu::Choice;
use models::calibration::{CalibrationFile, expert_entry};
use models::config::{ModelConfig, RepresentationKind};
use models::exec::Executor;
use models::exec_cpu::CpuExecutor;
use models::exec_gpu::GpuExecutor;
use models::expert::{expert_plan, expert_spec};
use models::metrics::decode_normalised;
use models::plan::TensorId;
use models::quant;
use models::representation::{Representation, RepresentationError};
use models::weights::WeightSet;

use crate::DatasetError;

struct Runner {
    kind: RepresentationKind,
    height: usize,
    width: usize,
    exec: Executor,
    /// The preprocessed input `[3, height, width]`.
    image: Vec<f32>,
    head: TensorId,
}

/// Every expert of a model, ready to run frame by frame.
pub struct Experts {
    runners: Vec<Runner>,
    mean: [f32; 3],
    std: [f32; 3],
}

impl Experts {
    /// Builds the experts of `cfg` from `weights` (a safetensors file with `experts.{j}.*`)
    /// or, without one, the deterministic seeded weights `midmoe forward` and `bench` use,
    /// on the backend `choice` names.
    pub fn load(
        cfg: &ModelConfig,
        weights: Option<&Path>,
        choice: &Choice,
        calibration: Option<&CalibrationFile>,
    ) -> Result<Self, DatasetError> {
        let d = cfg.transformer.d_model;
        let ws = match weights {
            Some(path) => {
                WeightSet::load(path).map_err(|e| DatasetError::Weights(e.to_string()))?
            }
            None => {
                let spec: Vec<_> = cfg
                    .experts
                    .iter()
                    .enumerate()
                    .flat_map(|(j, e)| expert_spec(e, d, &format!("experts.{j}.")))
                    .collect();
                WeightSet::deterministic(&spec)
            }
        };
        let mut runners = Vec::with_capacity(cfg.experts.len());
        for (j, e) in cfg.experts.iter().enumerate() {
            let mut plan = expert_plan(e, d, &ws, &format!("experts.{j}."))
                .map_err(|err| DatasetError::Weights(format!("expert{j}: {err}")))?;
            if let (true, Some(file)) = (e.int8, calibration) {
                let all = |_: &models::plan::TensorDesc| true;
                let cal = file
                    .plan(&expert_entry(j))
                    .and_then(|p| p.for_plan(&plan, file.calibration_frames, &all))
                    .map_err(|err| DatasetError::Weights(format!("--calibration: {err}")))?;
                let q = quant::quantize(&plan, &cal, all)
                    .map_err(|err| DatasetError::Weights(format!("expert{j} int8: {err}")))?;
                plan = Arc::new(q);
            }
            let head = plan.output("head").ok_or_else(|| {
                DatasetError::Weights(format!("expert{j}: the plan has no `head` output"))
            })?;
            let exec = match choice {
                Choice::Cpu(_) => Executor::Cpu(CpuExecutor::new(Arc::clone(&plan))),
                Choice::Wgpu(ctx) => Executor::Gpu(Box::new(
                    GpuExecutor::new(Arc::clone(ctx), Arc::clone(&plan)).map_err(|err| {
                        DatasetError::Weights(format!("expert{j} on wgpu: {err}"))
                    })?,
                )),
            };
            runners.push(Runner {
                kind: e.kind,
                height: e.height,
                width: e.width,
                exec,
                image: vec![0.0; 3 * e.height * e.width],
                head,
            });
        }
        Ok(Self {
            runners,
            mean: cfg.cameras.mean,
            std: cfg.cameras.std,
        })
    }

    /// How many experts the model has.
    pub fn len(&self) -> usize {
        self.runners.len()
    }

    /// Whether the model has no expert.
    pub fn is_empty(&self) -> bool {
        self.runners.is_empty()
    }

    /// What expert `j` predicts.
    pub fn kind(&self, j: usize) -> RepresentationKind {
        self.runners[j].kind
    }

    /// Runs expert `j` on one `height × width` HWC RGB frame and decodes its head with
    /// image points normalised to [0, 1]. The outer error stops the run; the inner one (a
    /// head that does not decode, e.g. non-finite) concerns this frame only.
    pub fn run(
        &mut self,
        j: usize,
        frame: &[u8],
        height: usize,
        width: usize,
    ) -> Result<Result<Representation, RepresentationError>, DatasetError> {
        let (mean, std) = (self.mean, self.std);
        let r = &mut self.runners[j];
        if frame.len() != height * width * 3 {
            return Err(DatasetError::Argument(format!(
                "a {height}×{width} frame needs {} bytes, got {}",
                height * width * 3,
                frame.len()
            )));
        }
        let shape = ResizeShape {
            src_h: height,
            src_w: width,
            dst_h: r.height,
            dst_w: r.width,
        };
        resize_normalize(&shape, frame, mean, std, &mut r.image);
        r.exec
            .set_input("image", &r.image)
            .map_err(|e| DatasetError::Weights(format!("expert{j}: {e}")))?;
        r.exec
            .run()
            .map_err(|e| DatasetError::Weights(format!("expert{j}: {e}")))?;
        let raw = r.exec.output_id(r.head).ok_or_else(|| {
            DatasetError::Weights(format!("expert{j}: no `head` output after the run"))
        })?;
        Ok(decode_normalised(r.kind, raw))
    }
}
