//! [`Policy`]: camera frames (uint8 HWC) + qpos → a `[chunk, action]` action chunk. Owns
//! every executor — one plan per expert, the observation plan with the camera trunks inside,
//! the denoise step — and every buffer, so an inference allocates nothing.

use std::sync::Arc;

use kernels::cpu::image::{ResizeShape, resize_normalize};

use super::{PolicyError, PolicyHead};
use crate::calibration::{self, CalibrationFile, CalibrationFileError, PlanCalibration};
use crate::config::ModelConfig;
use crate::ddim::{GaussianNoise, NoiseSource};
use crate::exec::{BackendKind, Executor};
use crate::exec_cpu::CpuExecutor;
use crate::expert;
use crate::frame::Frame;
use crate::plan::{InputId, TensorId};
use crate::quant;
use crate::transformer::BuildError;
use crate::tuning::KernelTuning;
use crate::weights::WeightSet;

/// One expert as an expert thread runs it: preprocessing + its plan, buffers owned.
pub struct ExpertRunner {
    exec: Executor,
    camera: usize,
    /// Preprocessed input `[3, height, width]`.
    image: Vec<f32>,
    height: usize,
    width: usize,
    /// The plan's `image` input and its `embed` and `head` outputs, resolved at build.
    image_input: InputId,
    embed: TensorId,
    head: TensorId,
    mean: [f32; 3],
    std: [f32; 3],
}

impl ExpertRunner {
    /// The camera (index into the policy's cameras) this expert looks at.
    pub fn camera(&self) -> usize {
        self.camera
    }

    /// Preprocesses `frame` and runs the expert; read the results with
    /// [`embed`](Self::embed) and [`head_output`](Self::head_output). Allocates nothing.
    pub fn run(&mut self, frame: &Frame<'_>) -> Result<(), PolicyError> {
        preprocess_to(
            frame,
            self.height,
            self.width,
            self.mean,
            self.std,
            &mut self.image,
        )?;
        self.exec.set_input_id(self.image_input, &self.image)?;
        self.exec.run()?;
        Ok(())
    }

    /// The embedding `[d_model]` the policy consumes.
    pub fn embed(&self) -> &[f32] {
        self.exec.output_id(self.embed).unwrap_or(&[])
    }

    /// The representation head's raw output (see [`crate::representation`]).
    pub fn head_output(&self) -> &[f32] {
        self.exec.output_id(self.head).unwrap_or(&[])
    }

    /// The executor running the expert's plan (its backend, plan and per-op outputs).
    pub fn executor(&self) -> &Executor {
        &self.exec
    }

    /// Moves the expert's plan onto the device.
    #[cfg(feature = "gpu")]
    pub fn to_gpu(self, ctx: &Arc<kernels::gpu::GpuContext>) -> Result<Self, PolicyError> {
        let plan = self.exec.shared_plan();
        let gpu = crate::exec_gpu::GpuExecutor::new(Arc::clone(ctx), plan)
            .map_err(crate::exec::RunError::from)?;
        Ok(Self {
            exec: Executor::Gpu(Box::new(gpu)),
            ..self
        })
    }
}

/// A [`Policy`] taken apart for the run time: each expert runs on its own thread, the
/// head (trunks, encoder, DDIM) on the policy thread.
pub struct PolicyParts {
    /// The config the policy was built from.
    pub cfg: ModelConfig,
    /// Trunks, encoder, fusion and the DDIM denoiser.
    pub head: PolicyHead,
    /// One runner per expert, in config order.
    pub experts: Vec<ExpertRunner>,
}

/// Preprocesses camera frames for the [`PolicyHead`] (trunks inside its observation plan):
/// uint8 HWC → resized, normalised `[3, H, W]`.
pub fn preprocess_camera(
    frame: &Frame<'_>,
    cfg: &ModelConfig,
    out: &mut [f32],
) -> Result<(), PolicyError> {
    preprocess(frame, cfg.cameras.height, cfg.cameras.width, cfg, out)
}

/// The whole Mid-Level MoE policy on the CPU.
pub struct Policy {
    cfg: ModelConfig,
    head: PolicyHead,
    experts: Vec<ExpertRunner>,
    /// Preprocessed camera images `[3, H, W]`.
    images: Vec<Vec<f32>>,
    noise: GaussianNoise,
    calibration: CalibrationFile,
}

/// Where the int8 plans' input ranges come from.
#[derive(Clone, Copy)]
pub enum Int8Ranges<'a, 'f> {
    /// Measured on these observations (one frame per camera each); none: every plan f32.
    Frames(&'a [Vec<Frame<'f>>]),
    /// Read from a calibration file.
    File(&'a CalibrationFile),
}

impl Policy {
    /// Builds every plan from `ws` (a whole policy checkpoint: `cameras.*`, `experts.*`,
    /// the transformer) and checks that no tensor of `ws` went unused. Experts whose config
    /// says `int8` are quantised with input ranges calibrated on `calibration` (observations
    /// of one frame per camera); with no calibration they stay f32. The camera trunks too,
    /// when the config says `int8_trunks`. `seed` seeds the
    /// initial DDIM noise of [`infer`](Self::infer).
    pub fn new(
        cfg: &ModelConfig,
        ws: &WeightSet,
        calibration: &[Vec<Frame<'_>>],
        seed: u64,
    ) -> Result<Self, PolicyError> {
        Self::build(
            cfg,
            ws,
            Int8Ranges::Frames(calibration),
            seed,
            &KernelTuning::fixed(),
        )
    }

    /// Like [`new`](Self::new), the int8 plans' input ranges read from a calibration file
    /// (`midmoe quantize --out`) made for this model and these weights.
    pub fn with_calibration_file(
        cfg: &ModelConfig,
        ws: &WeightSet,
        file: &CalibrationFile,
        seed: u64,
    ) -> Result<Self, PolicyError> {
        Self::build(
            cfg,
            ws,
            Int8Ranges::File(file),
            seed,
            &KernelTuning::fixed(),
        )
    }

    /// Builds every plan as [`new`](Self::new) and
    /// [`with_calibration_file`](Self::with_calibration_file) do, each convolution's form
    /// (and whether an int8-marked one pays) chosen by `tuning`, the run's kernel choices.
    pub fn build(
        cfg: &ModelConfig,
        ws: &WeightSet,
        ranges: Int8Ranges<'_, '_>,
        seed: u64,
        tuning: &KernelTuning,
    ) -> Result<Self, PolicyError> {
        let d = cfg.transformer.d_model;
        // Frames to measure on, the sample count the ranges come from, whether to quantise.
        let (frames, samples, quantising) = match ranges {
            Int8Ranges::Frames(f) => (f, f.len(), !f.is_empty()),
            Int8Ranges::File(file) => (&[][..], file.calibration_frames, true),
        };
        let mut used = CalibrationFile::new(&cfg.name, samples);
        let mut experts = Vec::with_capacity(cfg.experts.len());
        for (j, e) in cfg.experts.iter().enumerate() {
            let prefix = format!("experts.{j}.");
            let mut plan = expert::expert_plan(e, d, ws, &prefix).map_err(BuildError::from)?;
            let mut image = vec![0.0; 3 * e.height * e.width];
            if e.int8 && quantising {
                let all = |_: &crate::plan::TensorDesc| true;
                let entry = calibration::expert_entry(j);
                let cal = match ranges {
                    Int8Ranges::File(file) => file.plan(&entry)?.for_plan(&plan, samples, &all)?,
                    Int8Ranges::Frames(_) => {
                        let mut inputs = Vec::with_capacity(frames.len());
                        for set in frames {
                            let f = set.get(e.camera).ok_or(PolicyError::Count {
                                what: "calibration frames",
                                got: set.len(),
                                want: cfg.cameras.count,
                            })?;
                            preprocess(f, e.height, e.width, cfg, &mut image)?;
                            inputs.push(vec![("image".to_owned(), image.clone())]);
                        }
                        quant::calibrate(&plan, &inputs)?
                    }
                };
                used.insert(PlanCalibration::measured(&entry, &plan, &cal, &all));
                let q =
                    quant::quantize_tuned(&plan, &cal, all, tuning).map_err(PolicyError::Quant)?;
                plan = Arc::new(q);
            }
            let exec = Executor::Cpu(CpuExecutor::tuned(plan, tuning));
            let output = |name: &str| {
                exec.plan()
                    .output(name)
                    .ok_or_else(|| PolicyError::MissingTensor("expert", name.into()))
            };
            let (embed, head) = (output("embed")?, output("head")?);
            let image_input = exec
                .plan()
                .find_input("image")
                .ok_or_else(|| PolicyError::MissingTensor("expert", "image".into()))?;
            experts.push(ExpertRunner {
                exec,
                image_input,
                camera: e.camera,
                image,
                height: e.height,
                width: e.width,
                embed,
                head,
                mean: cfg.cameras.mean,
                std: cfg.cameras.std,
            });
        }
        let mut head = PolicyHead::with_trunks_tuned(cfg, ws, tuning)?;
        if cfg.cameras.int8_trunks && quantising {
            let trunks = |d: &crate::plan::TensorDesc| PolicyHead::is_trunk_weight(d);
            let cal = match ranges {
                Int8Ranges::File(file) => file.plan(calibration::TRUNKS)?.for_plan(
                    head.observation_plan(),
                    samples,
                    &trunks,
                )?,
                Int8Ranges::Frames(_) => {
                    let (h, w) = (cfg.cameras.height, cfg.cameras.width);
                    let mut images = Vec::with_capacity(frames.len());
                    for set in frames {
                        let mut imgs = Vec::with_capacity(set.len());
                        for f in set {
                            let mut img = vec![0.0; 3 * h * w];
                            preprocess(f, h, w, cfg, &mut img)?;
                            imgs.push(img);
                        }
                        images.push(imgs);
                    }
                    head.calibrate_trunks(&images)?
                }
            };
            used.insert(PlanCalibration::measured(
                calibration::TRUNKS,
                head.observation_plan(),
                &cal,
                &trunks,
            ));
            head.apply_trunk_calibration_tuned(&cal, tuning)?;
        }
        if let Int8Ranges::File(file) = ranges
            && let Some(p) = file.plans.iter().find(|p| used.plan(&p.name).is_err())
        {
            return Err(CalibrationFileError::Unused(p.name.clone()).into());
        }
        if cfg.fusion != crate::config::Fusion::Moe {
            // A moe checkpoint run as an ablation: its fusion weights are not needed.
            ws.ignore_prefix("fusion.");
        }
        ws.finish().map_err(|e| BuildError::Model(e.into()))?;
        let hw = 3 * cfg.cameras.height * cfg.cameras.width;
        Ok(Self {
            cfg: cfg.clone(),
            head,
            experts,
            images: vec![vec![0.0; hw]; cfg.cameras.count],
            noise: GaussianNoise::new(seed),
            calibration: used,
        })
    }

    /// The int8 input ranges this policy was built with (empty `plans` when it runs f32):
    /// what `midmoe quantize --out` saves, and [`with_calibration_file`](Self::with_calibration_file)
    /// reads back to the same plans.
    pub fn calibration(&self) -> &CalibrationFile {
        &self.calibration
    }

    /// The config the policy was built from.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The transformer half (observation and denoise executors, the scheduler).
    pub fn head(&self) -> &PolicyHead {
        &self.head
    }

    /// Expert `j`'s executor (its outputs `feature`, `pooled`, `head`, `embed`).
    pub fn expert(&self, j: usize) -> Option<&Executor> {
        self.experts.get(j).map(|e| &e.exec)
    }

    /// Preprocesses the frames, runs the experts and the observation plan (trunks, encoder,
    /// fusion, K/V of M). Call before [`sample`](Self::sample).
    pub fn observe(&mut self, frames: &[Frame<'_>], qpos: &[f32]) -> Result<(), PolicyError> {
        let n = self.cfg.cameras.count;
        if frames.len() != n {
            return Err(PolicyError::Count {
                what: "camera frames",
                got: frames.len(),
                want: n,
            });
        }
        for (frame, image) in frames.iter().zip(&mut self.images) {
            preprocess(
                frame,
                self.cfg.cameras.height,
                self.cfg.cameras.width,
                &self.cfg,
                image,
            )?;
        }
        for e in &mut self.experts {
            e.run(&frames[e.camera])?;
        }
        let mut images = [&[][..]; MAX_CAMERAS];
        let mut embeds = [&[][..]; MAX_EXPERTS];
        if n > MAX_CAMERAS || self.experts.len() > MAX_EXPERTS {
            return Err(PolicyError::Count {
                what: "cameras or experts",
                got: n.max(self.experts.len()),
                want: MAX_CAMERAS.min(MAX_EXPERTS),
            });
        }
        for (slot, image) in images.iter_mut().zip(&self.images) {
            *slot = image;
        }
        for (slot, e) in embeds.iter_mut().zip(&self.experts) {
            *slot = e.embed();
        }
        self.head
            .observe(&images[..n], &embeds[..self.experts.len()], qpos)
    }

    /// The DDIM loop on the last observation, from `actions` as the initial noise; leaves
    /// the action chunk `[chunk, action]` in `actions`.
    pub fn sample(&mut self, actions: &mut [f32]) -> Result<(), PolicyError> {
        self.head.sample(actions)
    }

    /// Moves every plan onto the device (built and calibrated on the CPU first): the
    /// experts and the observation plan as single-submit executors, the denoise step with
    /// its whole DDIM loop in one submit.
    #[cfg(feature = "gpu")]
    pub fn to_gpu(self, ctx: &Arc<kernels::gpu::GpuContext>) -> Result<Self, PolicyError> {
        let experts = self
            .experts
            .into_iter()
            .map(|e| e.to_gpu(ctx))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            head: self.head.to_gpu(ctx)?,
            experts,
            ..self
        })
    }

    /// Where the plans run.
    pub fn backend(&self) -> BackendKind {
        self.head.backend()
    }

    /// Takes the policy apart for threads of its own (see [`PolicyParts`]).
    pub fn into_parts(self) -> PolicyParts {
        PolicyParts {
            cfg: self.cfg,
            head: self.head,
            experts: self.experts,
        }
    }

    /// A whole inference: [`observe`](Self::observe), seeded Gaussian initial noise, then
    /// [`sample`](Self::sample) into `actions [chunk, action]`.
    pub fn infer(
        &mut self,
        frames: &[Frame<'_>],
        qpos: &[f32],
        actions: &mut [f32],
    ) -> Result<(), PolicyError> {
        self.observe(frames, qpos)?;
        self.noise.fill(actions);
        self.sample(actions)
    }
}

/// Stack slots for the per-inference input lists (no allocation).
const MAX_CAMERAS: usize = 16;
const MAX_EXPERTS: usize = 16;

fn preprocess(
    f: &Frame<'_>,
    height: usize,
    width: usize,
    cfg: &ModelConfig,
    out: &mut [f32],
) -> Result<(), PolicyError> {
    preprocess_to(f, height, width, cfg.cameras.mean, cfg.cameras.std, out)
}

fn preprocess_to(
    f: &Frame<'_>,
    height: usize,
    width: usize,
    mean: [f32; 3],
    std: [f32; 3],
    out: &mut [f32],
) -> Result<(), PolicyError> {
    let want = f.height.checked_mul(f.width).and_then(|n| n.checked_mul(3));
    if f.height == 0 || f.width == 0 || want != Some(f.data.len()) {
        return Err(PolicyError::Frame {
            height: f.height,
            width: f.width,
            bytes: f.data.len(),
        });
    }
    let s = ResizeShape {
        src_h: f.height,
        src_w: f.width,
        dst_h: height,
        dst_w: width,
    };
    resize_normalize(&s, f.data, mean, std, out);
    Ok(())
}
