//! Offline evaluation over recorded ALOHA episodes (`--dataset DIR`).
//!
//! - **SS(E)**: for every frame t of every episode, expert E runs on its camera's frame,
//!   its head is decoded in normalised image coordinates, τ is the recorded qpos over the
//!   next 10 × `horizon_stride` steps through FK into E's camera (indices past the end
//!   clamp to the last frame), and the adherence (smaller over the two arms) joins E's
//!   running mean; an unmeasurable frame (`models::metrics::bimanual`'s rule) is skipped and
//!   counted with its reason.
//! - **RI(σ)**: on every `stride`-th frame the whole policy runs m + 1 times on the same
//!   observation and the same DDIM initial noise — unperturbed, then once per realisation
//!   j with ε ~ N(0, σ²) added to every expert output (head and embedding, as `midmoe run
//!   --perturb` does) from realisation j's own seeded stream. P is
//!   `ActionErrorPerformance`: the predicted chunk's first n steps against the recorded
//!   `action[t..t+n]` (n = the chunk, or fewer at the episode's end), over all frames. The
//!   result is a pure function of the seed: only ε differs between realisations.
//!
//! Episodes are read one at a time (frames on demand); one that cannot be opened, or whose
//! joint width is not the model's, is reported in `skipped_episodes` and left out.

use std::path::{Path, PathBuf};

use midmoe_episode::Episode;
use models::ddim::{GaussianNoise, NoiseSource};
use models::metrics::{ActionErrorPerformance, Unmeasurable, robustness_index};
use models::policy::placement::place_policy;
use models::policy::plans::io;
use models::policy::{Frame, Policy, PolicyParts, preprocess_camera};
use runtime::system::workers::perturb;

use super::episodes::{list_episodes, plot_indices};
use super::error::EvalError;
use super::plots::{PlotRequest, plot_expert};
use super::report::{EvalReport, Robustness};
use super::score::{ExpertTally, Scorer, decode};
use super::setup::{EvalSetup, stream_seed};

/// Everything one policy evaluation pass holds.
struct Evaluator<'s> {
    setup: &'s EvalSetup,
    parts: PolicyParts,
    scorer: Scorer<'s>,
    tallies: Vec<ExpertTally>,
    /// P per run: 0 unperturbed, j ≥ 1 realisation j.
    performance: Vec<ActionErrorPerformance>,
    /// The DDIM initial noise, one stream for every run (same noise across realisations).
    ddim_noise: GaussianNoise,
    /// ε streams: [realisation − 1][expert].
    eps_noise: Vec<Vec<GaussianNoise>>,
    eps: Vec<f32>,
    embed_scratch: Vec<f32>,
    head_scratch: Vec<f32>,
    heads: Vec<Vec<f32>>,
    embeds: Vec<Vec<f32>>,
    images: Vec<Vec<f32>>,
    init: Vec<f32>,
    actions: Vec<f32>,
    recorded: Vec<f32>,
    /// Which backend ran the policy, and why.
    backend: String,
    frames_scored: u64,
    policy_frames: u64,
    plots: Vec<PathBuf>,
}

pub(crate) fn evaluate(
    setup: &EvalSetup,
    path: &Path,
    stride: usize,
) -> Result<EvalReport, EvalError> {
    let episodes = list_episodes(path)?;
    let cfg = &setup.cfg;
    let mut skipped = Vec::new();
    let mut evaluator: Option<Evaluator<'_>> = None;
    let mut read = 0;
    let mut global_frame = 0u64;
    for ep_path in &episodes {
        let ep = match Episode::open(ep_path) {
            Ok(ep) => ep,
            Err(e) => {
                // Open errors already name the file.
                let why = e.to_string();
                let shown = ep_path.display().to_string();
                skipped.push(if why.contains(&shown) {
                    why
                } else {
                    format!("{shown}: {why}")
                });
                continue;
            }
        };
        if ep.dim() != cfg.action.dim {
            skipped.push(format!(
                "{}: qpos has {} values per step, the model's actions {}",
                ep_path.display(),
                ep.dim(),
                cfg.action.dim
            ));
            continue;
        }
        let ev = match &mut evaluator {
            Some(ev) => ev,
            None => evaluator.insert(Evaluator::new(setup, &ep)?),
        };
        let plot_at = if ev.plots.is_empty() && setup.plots.is_some() {
            plot_indices(ep.len(), setup.plot_frames)
        } else {
            Vec::new()
        };
        ev.episode(&ep, ep_path, stride, &mut global_frame, &plot_at)?;
        read += 1;
    }
    let Some(ev) = evaluator else {
        return Err(EvalError::Dataset {
            path: path.to_path_buf(),
            why: format!("no usable episode ({})", skipped.join("; ")),
        });
    };
    ev.finish(read, skipped)
}

impl<'s> Evaluator<'s> {
    fn new(setup: &'s EvalSetup, first: &Episode) -> Result<Self, EvalError> {
        let cfg = &setup.cfg;
        let (h, w) = first.image_shape();
        let cams = cfg.cameras.count;
        if first.camera_names().len() < cams {
            return Err(EvalError::Model(format!(
                "the model takes {cams} cameras, the episodes hold {}",
                first.camera_names().len()
            )));
        }
        // int8 experts calibrate on four frames spread over the first episode.
        let mut calibration: Vec<Vec<Vec<u8>>> = Vec::new();
        for t in plot_indices(first.len(), 4) {
            let mut set = Vec::with_capacity(cams);
            for c in 0..cams {
                let mut buf = vec![0u8; h * w * 3];
                first
                    .read_frame(c, t, &mut buf)
                    .map_err(|e| EvalError::Model(format!("calibration frame: {e}")))?;
                set.push(buf);
            }
            calibration.push(set);
        }
        let views: Vec<Vec<Frame<'_>>> = calibration
            .iter()
            .map(|set| {
                set.iter()
                    .map(|data| Frame {
                        data,
                        height: h,
                        width: w,
                    })
                    .collect()
            })
            .collect();
        let (policy, placement) = place_policy(setup.backend, || {
            Policy::new(cfg, &setup.weights, &views, setup.seed)
        })?;
        let backend = placement.to_string();
        let parts = policy.into_parts();
        let m = setup.realisations;
        let k = parts.experts.len();
        let widest = parts
            .experts
            .iter()
            .map(|e| e.embed().len().max(e.head_output().len()))
            .max()
            .unwrap_or(0);
        let chunk = cfg.action.chunk * cfg.action.dim;
        Ok(Self {
            setup,
            scorer: Scorer::new(&setup.rig, setup.horizon_stride, setup.lambda_depth),
            tallies: ExpertTally::for_model(&cfg.experts),
            performance: (0..=m).map(|_| ActionErrorPerformance::new()).collect(),
            ddim_noise: GaussianNoise::new(stream_seed(setup.seed, 0, 0)),
            eps_noise: (1..=m)
                .map(|r| {
                    (0..k)
                        .map(|j| GaussianNoise::new(stream_seed(setup.seed, r, j + 1)))
                        .collect()
                })
                .collect(),
            eps: vec![0.0; widest],
            embed_scratch: vec![0.0; widest],
            head_scratch: vec![0.0; widest],
            heads: parts
                .experts
                .iter()
                .map(|e| vec![0.0; e.head_output().len()])
                .collect(),
            embeds: parts
                .experts
                .iter()
                .map(|e| vec![0.0; e.embed().len()])
                .collect(),
            images: vec![vec![0.0; 3 * cfg.cameras.height * cfg.cameras.width]; cfg.cameras.count],
            init: vec![0.0; chunk],
            actions: vec![0.0; chunk],
            recorded: Vec::with_capacity(chunk),
            parts,
            backend,
            frames_scored: 0,
            policy_frames: 0,
            plots: Vec::new(),
        })
    }

    fn episode(
        &mut self,
        ep: &Episode,
        ep_path: &Path,
        stride: usize,
        global_frame: &mut u64,
        plot_at: &[usize],
    ) -> Result<(), EvalError> {
        let episode_err = |why: String| EvalError::Episode {
            path: ep_path.to_path_buf(),
            why,
        };
        let (h, w) = ep.image_shape();
        let cams = self.setup.cfg.cameras.count;
        let mut frames = vec![vec![0u8; h * w * 3]; cams];
        let qpos = |k: usize| ep.qpos(k);
        for t in 0..ep.len() {
            let run_policy = (*global_frame).is_multiple_of(stride as u64);
            *global_frame += 1;
            for (c, buf) in frames.iter_mut().enumerate() {
                let needed = run_policy || self.parts.experts.iter().any(|e| e.camera() == c);
                if needed {
                    ep.read_frame(c, t, buf)
                        .map_err(|e| episode_err(format!("frame {t}: {e}")))?;
                }
            }
            for (j, runner) in self.parts.experts.iter_mut().enumerate() {
                let frame = Frame {
                    data: &frames[runner.camera()],
                    height: h,
                    width: w,
                };
                runner
                    .run(&frame)
                    .map_err(|e| episode_err(format!("frame {t}: expert {j}: {e}")))?;
                self.heads[j].copy_from_slice(runner.head_output());
                self.embeds[j].copy_from_slice(runner.embed());
                let tally = &mut self.tallies[j];
                let rep = match decode(tally.kind, &self.heads[j]) {
                    Ok(rep) => rep,
                    Err(e) => {
                        tally.record(
                            format_args!("frame {t}"),
                            &Err(Unmeasurable::Undecodable(e)),
                        );
                        continue;
                    }
                };
                let traces = self.scorer.traces(tally.camera, qpos, ep.len(), t)?;
                let outcome = self.scorer.adherence(&rep, &traces);
                if plot_at.contains(&t)
                    && let Some(dir) = &self.setup.plots
                {
                    let stem = ep_path
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .unwrap_or("episode");
                    let file = dir.join(format!("{stem}_t{t:04}_e{j}_{}.png", tally.kind.name()));
                    plot_expert(&PlotRequest {
                        path: &file,
                        rgb: &frames[runner.camera()],
                        height: h,
                        width: w,
                        rep: &rep,
                        traces: &traces,
                        adherence: outcome.as_ref().ok().copied(),
                        title: &format!("{stem} t{t} e{j} {}", tally.kind.name()),
                    })?;
                    self.plots.push(file);
                }
                tally.record(format_args!("frame {t}"), &outcome);
            }
            self.frames_scored += 1;
            if run_policy {
                self.run_policy(ep, t, &frames, h, w)
                    .map_err(|why| episode_err(format!("frame {t}: {why}")))?;
            }
        }
        Ok(())
    }

    /// The policy m + 1 times on frame t: unperturbed, then each realisation.
    fn run_policy(
        &mut self,
        ep: &Episode,
        t: usize,
        frames: &[Vec<u8>],
        h: usize,
        w: usize,
    ) -> Result<(), String> {
        let cfg = &self.setup.cfg;
        let dim = cfg.action.dim;
        for (frame, image) in frames.iter().zip(&mut self.images) {
            let f = Frame {
                data: frame,
                height: h,
                width: w,
            };
            preprocess_camera(&f, cfg, image).map_err(|e| e.to_string())?;
        }
        let n = cfg.action.chunk.min(ep.len() - t);
        self.recorded.clear();
        for k in t..t + n {
            self.recorded.extend_from_slice(ep.action(k));
        }
        self.ddim_noise.fill(&mut self.init);
        let sigma = self.setup.sigma;
        for r in 0..self.performance.len() {
            let head = &mut self.parts.head;
            for (i, image) in self.images.iter().enumerate() {
                head.set_observation_input(&io::camera_image(i), image)
                    .map_err(|e| e.to_string())?;
            }
            for (j, embed) in self.embeds.iter().enumerate() {
                let e = &mut self.embed_scratch[..embed.len()];
                e.copy_from_slice(embed);
                if r > 0 && sigma > 0.0 {
                    // The head gets its noise too, as in the runtime's probe (the policy
                    // reads only the embedding; the stream stays aligned with it).
                    let noise = &mut self.eps_noise[r - 1][j];
                    let hv = &mut self.head_scratch[..self.heads[j].len()];
                    hv.copy_from_slice(&self.heads[j]);
                    perturb(noise, &mut self.eps, sigma, hv);
                    perturb(noise, &mut self.eps, sigma, e);
                }
                head.set_observation_input(&io::expert_embed(j), e)
                    .map_err(|e| e.to_string())?;
            }
            head.set_observation_input(io::QPOS, ep.qpos(t))
                .map_err(|e| e.to_string())?;
            head.run_observation().map_err(|e| e.to_string())?;
            self.actions.copy_from_slice(&self.init);
            head.sample(&mut self.actions).map_err(|e| e.to_string())?;
            self.performance[r]
                .add(&self.actions[..n * dim], &self.recorded)
                .map_err(|e| e.to_string())?;
        }
        self.policy_frames += 1;
        Ok(())
    }

    fn finish(self, episodes: usize, skipped: Vec<String>) -> Result<EvalReport, EvalError> {
        let setup = self.setup;
        let p0 = self.performance[0].value()?;
        let perturbed = self.performance[1..]
            .iter()
            .map(|p| p.value())
            .collect::<Result<Vec<_>, _>>()?;
        let ri = robustness_index(p0, &perturbed)?;
        let notes = vec![format!(
            "offline: {} frames scored, the policy ran on {} of them ({} runs each); P = 1/(1 + MSE) against the recorded actions",
            self.frames_scored,
            self.policy_frames,
            setup.realisations + 1
        )];
        Ok(EvalReport {
            mode: "offline",
            model: setup.cfg.name.clone(),
            backend: self.backend,
            label: setup.label.clone(),
            seed: setup.seed,
            horizon_points: self.scorer.horizon().points,
            horizon_stride: self.scorer.horizon().stride,
            lambda_depth: setup.lambda_depth,
            experts: self.tallies.iter().map(|t| t.finish()).collect(),
            robustness: Robustness {
                sigma: setup.sigma,
                realisations: setup.realisations,
                performance: "action_error",
                p0,
                perturbed,
                ri: Some(ri),
            },
            frames: self.frames_scored,
            episodes,
            skipped_episodes: skipped,
            runs: Vec::new(),
            plots: self.plots,
            notes,
            world: None,
        })
    }
}
