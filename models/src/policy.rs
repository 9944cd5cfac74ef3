//! The Mid-Level MoE policy on the CPU: the [`plans`] (observation once, denoise step per
//! DDIM step), [`PolicyHead`] that runs them around the DDIM loop, and the caching report
//! [`decoder_work_report`].
//!
//! [`PolicyHead`] starts from camera feature maps (or preprocessed images, with the trunks
//! inside its observation plan) and expert embeddings; [`Policy`] adds preprocessing and
//! the expert plans: frames + qpos in, actions out. Everything is allocated in `new`: an
//! observation and a DDIM sample allocate nothing.

pub mod full;
#[cfg(feature = "gpu")]
pub mod placement;
pub mod plans;

pub use crate::frame::Frame;
pub use full::{ExpertRunner, Int8Ranges, Policy, PolicyParts, preprocess_camera};

use std::sync::Arc;

use crate::config::ModelConfig;
use crate::ddim::{DdimError, DdimLoop, DdimScheduler, LoopError, StepOptions};
use crate::exec::{BackendKind, Executor, RunError};
use crate::exec_cpu::{CpuExecutor, ExecError};
use crate::normalization::Normalization;
use crate::plan::{InputId, Plan, TensorId};
use crate::transformer::{BuildError, WeightSource, ZeroWeights, timestep_sinusoid};
use crate::tuning::KernelTuning;
use crate::weights::WeightSet;
use plans::{Dims, io};

/// Why the policy could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// Building the model's plans failed.
    #[error(transparent)]
    Build(#[from] BuildError),
    /// A CPU run failed.
    #[error(transparent)]
    Exec(#[from] ExecError),
    /// The DDIM schedule or loop refused its input.
    #[error(transparent)]
    Ddim(#[from] DdimError),
    /// Another number of inputs than the policy takes.
    #[error("{what}: {got} given, the policy takes {want}")]
    Count {
        /// What was counted, e.g. `camera inputs`.
        what: &'static str,
        /// How many were given.
        got: usize,
        /// How many the policy takes.
        want: usize,
    },
    /// A plan lacks a tensor the policy needs (plan name, tensor name).
    #[error("the {0} plan lacks its {1} tensor")]
    MissingTensor(&'static str, String),
    /// An index past what the policy has.
    #[error("{what} {index}: the policy has {count}")]
    NoSuch {
        /// What was indexed, e.g. `camera`.
        what: &'static str,
        /// The index asked for.
        index: usize,
        /// How many the policy has.
        count: usize,
    },
    /// A camera frame of the wrong size.
    #[error("camera frame {height}×{width}×3: got {bytes} bytes")]
    Frame {
        /// The frame height the policy takes.
        height: usize,
        /// The frame width the policy takes.
        width: usize,
        /// Bytes given.
        bytes: usize,
    },
    /// Quantising the experts to int8 failed.
    #[error("int8 experts: {0}")]
    Quant(crate::quant::QuantError),
    /// The calibration file cannot be used.
    #[error(transparent)]
    CalibrationFile(#[from] crate::calibration::CalibrationFileError),
    /// A device run failed.
    #[error(transparent)]
    Run(#[from] RunError),
    /// The DDIM loop on the device failed.
    #[cfg(feature = "gpu")]
    #[error("the DDIM loop on wgpu")]
    DeviceLoop(#[from] crate::exec_gpu::DenoiseLoopError),
    /// The checkpoint's normalisation statistics are missing or unusable.
    #[error(transparent)]
    Normalization(#[from] crate::normalization::NormalizationError),
    /// The operation needs the policy on the CPU (the field names it).
    #[error("{0} needs the policy on the CPU (do it before moving the policy to the device)")]
    OnDevice(&'static str),
}

/// Which part of the observation plan is running (see
/// [`PolicyHead::run_observation_staged`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObservationStage {
    /// A camera's ResNet trunk.
    Trunks,
    /// Token projections, the encoder, the expert fusion, the K/V of M.
    Encoder,
    /// The whole plan has run.
    Done,
}

/// The transformer half of the policy: observation plan + denoise-step plan + DDIM.
pub struct PolicyHead {
    /// Per observation-plan op: does it belong to a camera trunk?
    trunk_ops: Vec<bool>,
    dims: Dims,
    obs: Executor,
    /// On wgpu: the denoise step with the whole DDIM loop in one submit.
    step: Executor,
    /// Per layer, the K and V: output of the observation plan, input of the step plan.
    kv: Vec<[(TensorId, InputId); 2]>,
    /// The observation plan's inputs, resolved once at build (set on every observation).
    camera_inputs: Vec<InputId>,
    expert_inputs: Vec<InputId>,
    qpos: InputId,
    /// Measured joints in, actions out (the checkpoint's statistics).
    normalization: Normalization,
    /// The normalised joint positions, reused on every observation.
    qpos_normalised: Vec<f32>,
    /// The step plan's inputs and output, set and read on every DDIM step.
    step_io: StepIo,
    scheduler: DdimScheduler,
    ddim: DdimLoop,
    options: StepOptions,
    sinusoid: Vec<f32>,
}

impl PolicyHead {
    /// Builds both plans from `weights` (camera inputs: feature maps), and `cfg`'s DDIM
    /// scheduler with its inference steps.
    pub fn new(cfg: &ModelConfig, weights: &dyn WeightSource) -> Result<Self, PolicyError> {
        Self::build(
            cfg,
            weights,
            plans::Cameras::Features,
            &KernelTuning::fixed(),
        )
    }

    /// As [`new`](Self::new), with the camera trunks of `ws` inside the observation plan
    /// (camera inputs: preprocessed images `camera{i}.image`).
    pub fn with_trunks(cfg: &ModelConfig, ws: &WeightSet) -> Result<Self, PolicyError> {
        Self::with_trunks_tuned(cfg, ws, &KernelTuning::fixed())
    }

    /// As [`with_trunks`](Self::with_trunks), the convolutions' forms chosen by `tuning`.
    pub fn with_trunks_tuned(
        cfg: &ModelConfig,
        ws: &WeightSet,
        tuning: &KernelTuning,
    ) -> Result<Self, PolicyError> {
        Self::build(cfg, ws, plans::Cameras::Trunks { cfg, ws }, tuning)
    }

    fn build(
        cfg: &ModelConfig,
        weights: &dyn WeightSource,
        cameras: plans::Cameras<'_>,
        tuning: &KernelTuning,
    ) -> Result<Self, PolicyError> {
        let dims = Dims::of(cfg);
        let obs = plans::observation(&dims, weights, cameras)?;
        let obs = CpuExecutor::tuned(Arc::new(obs), tuning);
        let step = CpuExecutor::tuned(Arc::new(plans::denoise(&dims, weights, true)?), tuning);
        let (obs, step) = (Executor::Cpu(obs), Executor::Cpu(step));
        let camera_name = match cameras {
            plans::Cameras::Features => io::camera_feature,
            plans::Cameras::Trunks { .. } => io::camera_image,
        };
        let obs_input = |name: &str| find_input(obs.plan(), "observation", name);
        let step_input = |name: &str| find_input(step.plan(), "denoise", name);
        let kv = (0..dims.decoder_layers)
            .map(|l| {
                let (k, v) = io::kv(l);
                let pair = |n: &str| {
                    let out = obs
                        .plan()
                        .output(n)
                        .ok_or_else(|| PolicyError::MissingTensor("observation", n.to_owned()))?;
                    Ok::<_, PolicyError>((out, step_input(n)?))
                };
                Ok([pair(&k)?, pair(&v)?])
            })
            .collect::<Result<Vec<_>, PolicyError>>()?;
        let step_io = StepIo {
            noisy: step_input(io::NOISY)?,
            sinusoid: step_input(io::SINUSOID)?,
            out: step
                .plan()
                .output(io::MODEL_OUTPUT)
                .ok_or_else(|| PolicyError::MissingTensor("denoise", io::MODEL_OUTPUT.into()))?,
        };
        let camera_inputs = (0..dims.cameras)
            .map(|i| obs_input(&camera_name(i)))
            .collect::<Result<Vec<_>, _>>()?;
        let expert_inputs = (0..dims.experts)
            .map(|j| obs_input(&io::expert_embed(j)))
            .collect::<Result<Vec<_>, _>>()?;
        let qpos = obs_input(io::QPOS)?;
        let normalization = Normalization::from_source(weights, dims.qpos, dims.action)?;
        let mut scheduler = DdimScheduler::new(cfg.diffusion.scheduler.clone())?;
        scheduler.set_timesteps(cfg.diffusion.inference_steps)?;
        kernels::cpu::parallel::join(|| {}, || {}); // start the kernel helper thread now
        let trunk_ops = obs
            .plan()
            .ops
            .iter()
            .map(|op| {
                let name = &obs.plan().tensor(op.output()).name;
                name.starts_with("cameras.") && name.contains(".trunk.")
            })
            .collect();
        Ok(Self {
            trunk_ops,
            camera_inputs,
            expert_inputs,
            qpos,
            qpos_normalised: vec![0.0; dims.qpos],
            normalization,
            ddim: DdimLoop::new(dims.chunk * dims.action),
            sinusoid: vec![0.0; dims.d],
            options: StepOptions::default(),
            dims,
            obs,
            step,
            kv,
            step_io,
            scheduler,
        })
    }

    /// The sizes the plans were built with.
    pub fn dims(&self) -> &Dims {
        &self.dims
    }

    /// The observation executor (its outputs hold `memory`, `M`, … after [`observe`](Self::observe)).
    pub fn observation(&self) -> &Executor {
        &self.obs
    }

    /// The denoise-step executor (`model_output`, `temb` after a step).
    pub fn denoiser(&self) -> &Executor {
        &self.step
    }

    /// Where the plans run.
    pub fn backend(&self) -> BackendKind {
        self.obs.backend()
    }

    /// Moves both plans onto the device: the observation plan as one submit, the denoise
    /// step with every DDIM step of the scheduler in one submit (nothing read back between
    /// steps). Calibrate int8 first: calibration runs on the CPU.
    #[cfg(feature = "gpu")]
    pub fn to_gpu(self, ctx: &Arc<kernels::gpu::GpuContext>) -> Result<Self, PolicyError> {
        use crate::exec_gpu::{DenoiseLoop, GpuExecutor};
        let obs =
            GpuExecutor::new(Arc::clone(ctx), self.obs.shared_plan()).map_err(RunError::from)?;
        let step = GpuExecutor::with_denoise_loop(
            Arc::clone(ctx),
            self.step.shared_plan(),
            &DenoiseLoop {
                scheduler: &self.scheduler,
                options: self.options,
                noisy: io::NOISY,
                sinusoid: io::SINUSOID,
                model_output: io::MODEL_OUTPUT,
            },
        )?;
        Ok(Self {
            obs: Executor::Gpu(Box::new(obs)),
            step: Executor::Gpu(Box::new(step)),
            ..self
        })
    }

    /// The DDIM scheduler, timesteps set to the config's inference steps.
    pub fn scheduler(&self) -> &DdimScheduler {
        &self.scheduler
    }

    /// Runs the observation plan — encoder, fusion and the cross-attention K/V of M, once
    /// — and hands the K/V to the denoiser. `cameras[i]`: camera i's trunk map `[C, h·w]`
    /// (or its preprocessed image `[3, H, W]` with [`with_trunks`](Self::with_trunks));
    /// `expert_embeds[j]`: expert j's embedding `[d]`.
    pub fn observe(
        &mut self,
        cameras: &[&[f32]],
        expert_embeds: &[&[f32]],
        qpos: &[f32],
    ) -> Result<(), PolicyError> {
        let (cams, experts) = (self.camera_inputs.len(), self.expert_inputs.len());
        if cameras.len() != cams {
            return Err(PolicyError::Count {
                what: "camera inputs",
                got: cameras.len(),
                want: cams,
            });
        }
        if expert_embeds.len() != experts {
            return Err(PolicyError::Count {
                what: "expert embeddings",
                got: expert_embeds.len(),
                want: experts,
            });
        }
        for (&id, f) in self.camera_inputs.iter().zip(cameras) {
            self.obs.set_input_id(id, f)?;
        }
        for (&id, e) in self.expert_inputs.iter().zip(expert_embeds) {
            self.obs.set_input_id(id, e)?;
        }
        self.set_qpos(qpos)?;
        self.run_observation()
    }

    /// Measures the camera trunks' convolution input ranges by running the observation plan
    /// on `images[s][i]` (sample `s`, camera `i`, preprocessed `[3, H, W]`; the other inputs
    /// zero, which the trunks do not read).
    pub fn calibrate_trunks(
        &self,
        images: &[Vec<Vec<f32>>],
    ) -> Result<crate::quant::Calibration, PolicyError> {
        let plan = Arc::new(self.obs.plan().clone());
        // Calibration sets its inputs by name; the ids were resolved on this plan.
        let input = |id: InputId| {
            plan.input_at(id)
                .ok_or(PolicyError::Exec(ExecError::NoInput(id)))
        };
        let zeros = |id: InputId| {
            let (name, tensor) = input(id)?;
            Ok::<_, PolicyError>((name.to_owned(), vec![0.0; plan.tensor(tensor).len()]))
        };
        let mut samples = Vec::with_capacity(images.len());
        for set in images {
            if set.len() != self.camera_inputs.len() {
                return Err(PolicyError::Count {
                    what: "calibration images",
                    got: set.len(),
                    want: self.camera_inputs.len(),
                });
            }
            let mut sample = Vec::with_capacity(set.len() + self.expert_inputs.len() + 1);
            for (&id, image) in self.camera_inputs.iter().zip(set) {
                sample.push((input(id)?.0.to_owned(), image.clone()));
            }
            for &id in &self.expert_inputs {
                sample.push(zeros(id)?);
            }
            sample.push(zeros(self.qpos)?);
            samples.push(sample);
        }
        Ok(crate::quant::calibrate(&plan, &samples)?)
    }

    /// Which of the observation plan's convolutions are the camera trunks'.
    pub fn is_trunk_weight(desc: &crate::plan::TensorDesc) -> bool {
        desc.name.starts_with("cameras.")
    }

    /// Replaces the camera trunks' convolutions by int8 ones quantised with `cal`.
    pub fn apply_trunk_calibration(
        &mut self,
        cal: &crate::quant::Calibration,
    ) -> Result<(), PolicyError> {
        self.apply_trunk_calibration_tuned(cal, &KernelTuning::fixed())
    }

    /// As [`apply_trunk_calibration`](Self::apply_trunk_calibration), the forms (and
    /// whether int8 pays) chosen by `tuning`.
    pub fn apply_trunk_calibration_tuned(
        &mut self,
        cal: &crate::quant::Calibration,
        tuning: &KernelTuning,
    ) -> Result<(), PolicyError> {
        if self.obs.backend() != BackendKind::Cpu {
            return Err(PolicyError::OnDevice("quantising the camera trunks"));
        }
        let q = crate::quant::quantize_tuned(self.obs.plan(), cal, Self::is_trunk_weight, tuning)
            .map_err(PolicyError::Quant)?;
        // Same tensors and outputs, int8 ops in place of the trunks' f32 convolutions.
        self.obs = Executor::Cpu(CpuExecutor::tuned(Arc::new(q), tuning));
        Ok(())
    }

    /// Quantises the camera trunks to int8, calibrated on `images` (see
    /// [`calibrate_trunks`](Self::calibrate_trunks)).
    pub fn quantize_trunks(&mut self, images: &[Vec<Vec<f32>>]) -> Result<(), PolicyError> {
        let cal = self.calibrate_trunks(images)?;
        self.apply_trunk_calibration(&cal)
    }

    /// The observation plan as it runs (int8 trunks once quantised).
    pub fn observation_plan(&self) -> &Plan {
        self.obs.plan()
    }

    /// Sets an observation input by name (found by name on each call: a loop that sets the
    /// inputs on every observation uses [`set_camera_input`](Self::set_camera_input),
    /// [`set_expert_input`](Self::set_expert_input) and [`set_qpos`](Self::set_qpos)).
    pub fn set_observation_input(&mut self, name: &str, data: &[f32]) -> Result<(), PolicyError> {
        Ok(self.obs.set_input(name, data)?)
    }

    /// Sets camera `i`'s observation input: its trunk map `[C, h·w]`, or with
    /// [`with_trunks`](Self::with_trunks) its preprocessed image `[3, H, W]`.
    pub fn set_camera_input(&mut self, i: usize, data: &[f32]) -> Result<(), PolicyError> {
        let id = Self::nth("camera input", &self.camera_inputs, i)?;
        Ok(self.obs.set_input_id(id, data)?)
    }

    /// Sets expert `j`'s embedding `[d]`.
    pub fn set_expert_input(&mut self, j: usize, data: &[f32]) -> Result<(), PolicyError> {
        let id = Self::nth("expert embedding", &self.expert_inputs, j)?;
        Ok(self.obs.set_input_id(id, data)?)
    }

    /// Sets the measured joint positions the observation is conditioned on (normalised
    /// here with the checkpoint's statistics).
    pub fn set_qpos(&mut self, qpos: &[f32]) -> Result<(), PolicyError> {
        if qpos.len() != self.qpos_normalised.len() {
            // The executor names the mismatch.
            return Ok(self.obs.set_input_id(self.qpos, qpos)?);
        }
        self.qpos_normalised.copy_from_slice(qpos);
        self.normalization.qpos.normalise(&mut self.qpos_normalised);
        Ok(self.obs.set_input_id(self.qpos, &self.qpos_normalised)?)
    }

    /// The checkpoint's normalisation statistics.
    pub fn normalization(&self) -> &Normalization {
        &self.normalization
    }

    fn nth(what: &'static str, ids: &[InputId], index: usize) -> Result<InputId, PolicyError> {
        ids.get(index).copied().ok_or(PolicyError::NoSuch {
            what,
            index,
            count: ids.len(),
        })
    }

    /// Runs the observation plan on the inputs already set and hands the K/V over.
    pub fn run_observation(&mut self) -> Result<(), PolicyError> {
        self.obs.run()?;
        self.hand_over_kv()
    }

    /// The cached K/V of M into the denoiser's inputs.
    fn hand_over_kv(&mut self) -> Result<(), PolicyError> {
        for pair in &self.kv {
            for &(out, input) in pair {
                let kv = self.obs.output_id(out).unwrap_or(&[]);
                self.step.set_input_id(input, kv)?;
            }
        }
        Ok(())
    }

    /// One denoiser call on the cached observation: `noisy [chunk, action]` at timestep `t`
    /// → `out` (the model output).
    pub fn denoise_step(
        &mut self,
        noisy: &[f32],
        t: i64,
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        if self.step.backend() != BackendKind::Cpu {
            // The device executor runs the whole loop per submit (see `sample`).
            return Err(PolicyError::OnDevice("a single denoise step"));
        }
        run_step(
            &mut self.step,
            &mut self.sinusoid,
            self.step_io,
            noisy,
            t,
            out,
        )
    }

    /// As [`run_observation`](Self::run_observation), calling `on_stage(stage)` whenever
    /// the plan moves between a camera trunk and the rest (encoder, fusion, K/V), and once
    /// with [`ObservationStage::Done`] at the end: a caller timestamps the calls to time
    /// each part without this crate knowing any clock.
    /// On wgpu the plan is one submit: the stages are one `Encoder` call, then `Done`.
    pub fn run_observation_staged(
        &mut self,
        mut on_stage: impl FnMut(ObservationStage),
    ) -> Result<(), PolicyError> {
        let Some(cpu) = self.obs.as_cpu_mut() else {
            on_stage(ObservationStage::Encoder);
            self.obs.run()?;
            on_stage(ObservationStage::Done);
            return self.hand_over_kv();
        };
        let mut current = None;
        let trunk_ops = &self.trunk_ops;
        cpu.run_observed(|i, _, _| {
            let stage = if trunk_ops.get(i).copied().unwrap_or(false) {
                ObservationStage::Trunks
            } else {
                ObservationStage::Encoder
            };
            if current != Some(stage) {
                current = Some(stage);
                on_stage(stage);
            }
        });
        on_stage(ObservationStage::Done);
        self.hand_over_kv()
    }

    /// The DDIM loop from `sample` (the initial noise, `[chunk, action]`), in place: after
    /// it `sample` holds the actions in joint units (de-normalised with the checkpoint's
    /// statistics). Needs [`observe`](Self::observe) first.
    pub fn sample(&mut self, sample: &mut [f32]) -> Result<(), PolicyError> {
        self.sample_observed(sample, |_| {})
    }

    /// As [`sample`](Self::sample), calling `after_step(k)` after denoising step `k`.
    pub fn sample_observed(
        &mut self,
        sample: &mut [f32],
        mut after_step: impl FnMut(usize),
    ) -> Result<(), PolicyError> {
        #[cfg(feature = "gpu")]
        if let Executor::Gpu(g) = &mut self.step {
            // The whole loop is one submit: `after_step` once, for the last step.
            g.set_sample(sample)?;
            g.run().map_err(RunError::from)?;
            let done = g.sample().unwrap_or(&[]);
            if done.len() != sample.len() {
                return Err(PolicyError::Count {
                    what: "action values",
                    got: sample.len(),
                    want: done.len(),
                });
            }
            sample.copy_from_slice(done);
            self.normalization.action.denormalise(sample);
            after_step(self.scheduler.timesteps().len().saturating_sub(1));
            return Ok(());
        }
        let (step, sinusoid, step_io) = (&mut self.step, &mut self.sinusoid, self.step_io);
        let mut k = 0;
        self.ddim
            .run(&self.scheduler, sample, self.options, None, |x, t, eps| {
                let r = run_step(step, sinusoid, step_io, x, t, eps);
                after_step(k);
                k += 1;
                r
            })
            .map_err(|e| match e {
                LoopError::Ddim(e) => PolicyError::Ddim(e),
                LoopError::Model { source, .. } => source,
            })?;
        self.normalization.action.denormalise(sample);
        Ok(())
    }
}

/// The denoise-step plan's inputs and output, resolved once at build.
#[derive(Debug, Clone, Copy)]
struct StepIo {
    noisy: InputId,
    sinusoid: InputId,
    out: TensorId,
}

/// Resolves input `name` of `plan` (the `which` plan) at build.
fn find_input(plan: &Plan, which: &'static str, name: &str) -> Result<InputId, PolicyError> {
    plan.find_input(name)
        .ok_or_else(|| PolicyError::MissingTensor(which, name.to_owned()))
}

fn run_step(
    step: &mut Executor,
    sinusoid: &mut [f32],
    io: StepIo,
    noisy: &[f32],
    t: i64,
    out: &mut [f32],
) -> Result<(), PolicyError> {
    step.set_input_id(io.noisy, noisy)?;
    timestep_sinusoid(t as f32, sinusoid);
    step.set_input_id(io.sinusoid, sinusoid)?;
    step.run()?;
    let y = step.output_id(io.out).unwrap_or(&[]);
    if out.len() != y.len() {
        return Err(PolicyError::Count {
            what: "model output values",
            got: out.len(),
            want: y.len(),
        });
    }
    out.copy_from_slice(y);
    Ok(())
}

/// Every tensor of a whole policy checkpoint for `cfg`: the camera trunks, the experts and
/// the transformer (recorded from the plans themselves), e.g. for
/// [`WeightSet::deterministic`].
pub fn policy_spec(cfg: &ModelConfig) -> Result<Vec<crate::weights::TensorSpec>, BuildError> {
    let d = cfg.transformer.d_model;
    let mut spec = Vec::new();
    for i in 0..cfg.cameras.count {
        spec.extend(crate::resnet::trunk_spec(
            &cfg.trunk,
            &format!("cameras.{i}.trunk."),
        ));
    }
    for (j, e) in cfg.experts.iter().enumerate() {
        spec.extend(crate::expert::expert_spec(e, d, &format!("experts.{j}.")));
    }
    let dims = Dims::of(cfg);
    let rec = crate::transformer::Recorder::default();
    plans::observation(&dims, &rec, plans::Cameras::Features)?;
    plans::denoise(&dims, &rec, true)?;
    spec.extend(rec.into_spec());
    spec.extend(Normalization::spec(dims.qpos, dims.action));
    Ok(spec)
}

/// Decoder work per observation, in multiply-adds counted from real plans' `macs()`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecoderWork {
    /// The cross-attention K/V projections of M for every layer (once per observation).
    pub kv_macs: usize,
    /// One cached denoise step.
    pub step_macs: usize,
    /// One denoise step that projects K/V itself.
    pub uncached_step_macs: usize,
    /// DDIM steps with caching (the config's inference steps).
    pub cached_steps: usize,
    /// Steps of the uncached baseline (the config's training steps, 50).
    pub uncached_steps: usize,
    /// kv + cached_steps × step.
    pub cached_total: usize,
    /// uncached_steps × uncached step.
    pub uncached_total: usize,
    /// The observation plan (trunks excluded: from feature maps on), for context.
    pub observation_macs: usize,
}

impl DecoderWork {
    /// How many times less decoder work caching + DDIM does.
    pub fn saving(&self) -> f64 {
        self.uncached_total as f64 / self.cached_total.max(1) as f64
    }
}

/// Builds the K/V, cached-step, uncached-step and observation plans of `cfg` (zero weights:
/// only shapes matter) and counts their work.
pub fn decoder_work_report(cfg: &ModelConfig) -> Result<DecoderWork, BuildError> {
    let dims = Dims::of(cfg);
    let kv_macs = plans::kv_only(&dims, &ZeroWeights)?.macs();
    let step_macs = plans::denoise(&dims, &ZeroWeights, true)?.macs();
    let uncached_step_macs = plans::denoise(&dims, &ZeroWeights, false)?.macs();
    let observation_macs =
        plans::observation(&dims, &ZeroWeights, plans::Cameras::Features)?.macs();
    let (cached_steps, uncached_steps) =
        (cfg.diffusion.inference_steps, cfg.diffusion.train_steps());
    Ok(DecoderWork {
        kv_macs,
        step_macs,
        uncached_step_macs,
        cached_steps,
        uncached_steps,
        cached_total: kv_macs + cached_steps * step_macs,
        uncached_total: uncached_steps * uncached_step_macs,
        observation_macs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn caching_report_comes_from_real_plans() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let r = decoder_work_report(&cfg).unwrap();
        // The uncached step is the cached one plus exactly the K/V projections.
        assert_eq!(r.uncached_step_macs, r.step_macs + r.kv_macs);
        let dims = Dims::of(&cfg);
        let (s, d, t) = (dims.memory_tokens(), dims.d, dims.chunk);
        assert_eq!(r.kv_macs, dims.decoder_layers * 2 * s * d * d);
        assert!(r.step_macs > dims.decoder_layers * 6 * t * d * d);
        assert_eq!(r.cached_total, r.kv_macs + 5 * r.step_macs);
        assert_eq!(r.uncached_total, 50 * r.uncached_step_macs);
        assert!(r.saving() > 10.0, "{r:?}");
    }

    /// The figure: `paper`'s decoder work per observation, K/V cached + 10 DDIM
    /// steps against 50 uncached steps.
    #[test]
    fn paper_caching_saving() {
        let cfg = ModelConfig::load("paper").unwrap();
        let r = decoder_work_report(&cfg).unwrap();
        eprintln!("{r:?} saving {:.2}x", r.saving());
        assert_eq!((r.cached_steps, r.uncached_steps), (10, 50));
        assert_eq!(r.uncached_step_macs, r.step_macs + r.kv_macs);
        // M is 1205 rows against 10 action rows, so the K/V projections dominate an
        // uncached step and caching saves far more than the 5× of fewer steps alone
        // (measured: 14.6 GMAC against 457 GMAC, 31×).
        let (s, m) = (1 + 4 * 15 * 20 + 4, 768);
        assert_eq!(r.kv_macs, 6 * 2 * s * m * m);
        assert!(r.saving() > 30.0, "{r:?}");
    }

    #[test]
    fn deterministic_spec_builds_the_whole_policy() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
        // Policy::new checks that every tensor of the set was used.
        Policy::new(&cfg, &ws, &[], 1).unwrap();
    }

    #[test]
    fn observation_inputs_set_by_role_match_observe() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
        let mut head = PolicyHead::new(&cfg, &ws).unwrap();
        let dims = *head.dims();
        let inputs = |scale: f32| {
            let feats: Vec<Vec<f32>> = (0..dims.cameras)
                .map(|i| vec![scale * (i + 1) as f32; dims.channels * dims.tokens_per_camera])
                .collect();
            let embs: Vec<Vec<f32>> = (0..dims.experts)
                .map(|j| vec![scale * (j + 2) as f32; dims.d])
                .collect();
            (feats, embs, [scale; 14])
        };
        let observe = |head: &mut PolicyHead, scale: f32| {
            let (feats, embs, qpos) = inputs(scale);
            let feats: Vec<&[f32]> = feats.iter().map(Vec::as_slice).collect();
            let embs: Vec<&[f32]> = embs.iter().map(Vec::as_slice).collect();
            head.observe(&feats, &embs, &qpos).unwrap();
            head.observation().output(io::M).unwrap().to_vec()
        };
        let want = observe(&mut head, 0.1);
        assert_ne!(observe(&mut head, 0.3), want, "the inputs change M");
        let (feats, embs, qpos) = inputs(0.1);
        for (i, f) in feats.iter().enumerate() {
            head.set_camera_input(i, f).unwrap();
        }
        for (j, e) in embs.iter().enumerate() {
            head.set_expert_input(j, e).unwrap();
        }
        head.set_qpos(&qpos).unwrap();
        head.run_observation().unwrap();
        assert_eq!(head.observation().output(io::M).unwrap(), &want[..]);
        assert!(matches!(
            head.set_camera_input(dims.cameras, &feats[0]),
            Err(PolicyError::NoSuch { index, count, .. })
                if index == dims.cameras && count == dims.cameras
        ));
        assert!(matches!(
            head.set_qpos(&[0.0; 3]),
            Err(PolicyError::Exec(ExecError::InputLength { .. }))
        ));
    }

    #[test]
    fn every_fusion_variant_builds_and_runs() {
        use crate::config::Fusion;
        for fusion in [Fusion::Moe, Fusion::Concat, Fusion::Early] {
            let mut cfg = ModelConfig::load("tiny").unwrap();
            cfg.fusion = fusion;
            let mut head = PolicyHead::new(&cfg, &ZeroWeights).unwrap();
            let dims = *head.dims();
            let feat = vec![0.5; dims.channels * dims.tokens_per_camera];
            let emb = vec![0.1; dims.d];
            let feats = vec![&feat[..]; dims.cameras];
            let embs = vec![&emb[..]; dims.experts];
            head.observe(&feats, &embs, &[0.0; 14]).unwrap();
            let m = head.observation().output(io::M).unwrap();
            assert_eq!(m.len(), dims.memory_tokens() * dims.d);
            let mut x = vec![0.3; dims.chunk * dims.action];
            head.sample(&mut x).unwrap();
            assert!(x.iter().all(|v| v.is_finite()));
            assert!(matches!(
                head.observe(&feats[..1], &embs, &[0.0; 14]),
                Err(PolicyError::Count { .. })
            ));
        }
    }
}
