//! The `weights` run: pass 1 over the episodes (experts → adherence, resumable), λ, pass 2
//! (adherence → weights), then experts.json, summary.json and the histogram.

use std::path::Path;
use std::time::Instant;

use models::config::{ModelConfig, RepresentationKind, TRACE_POINTS};
use models::geometry::Horizon;
use models::metrics::{
    AdherenceTally, EpisodeMeasure, Lambdas, SEED_LAMBDA_DEPTH, defines_adherence, episode_weights,
};
use serde_json::json;

use super::episode::{self, EpisodeRecord, Skip};
use super::{Lambda, WeightsOptions, WeightsOutcome};
use crate::episodes::{self, EpisodeFile};
use crate::experts::Experts;
use crate::{DatasetError, Progress};

pub(crate) fn run(
    args: &WeightsOptions,
    progress: &mut dyn Progress,
) -> Result<WeightsOutcome, DatasetError> {
    if args.horizon == 0 || !args.horizon.is_multiple_of(TRACE_POINTS) {
        return Err(DatasetError::Argument(format!(
            "--horizon {}: τ has the experts' {TRACE_POINTS} trace points, so the horizon must \
             be a positive multiple of {TRACE_POINTS} timesteps",
            args.horizon
        )));
    }
    if args.bins == 0 {
        return Err(DatasetError::Argument("--bins must be at least 1".into()));
    }
    let horizon = Horizon {
        points: TRACE_POINTS,
        stride: args.horizon / TRACE_POINTS,
    };
    let cfg = ModelConfig::load(&args.model).map_err(DatasetError::Model)?;
    let rig = episodes::load_rig(args.rig.as_deref())?;
    let expert_cameras = cfg
        .experts
        .iter()
        .enumerate()
        .map(|(j, e)| {
            rig.cameras
                .get(e.camera)
                .map(|c| c.name.clone())
                .ok_or_else(|| {
                    DatasetError::Argument(format!(
                        "expert{j} looks through camera {} but the rig has {} cameras",
                        e.camera,
                        rig.cameras.len()
                    ))
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let files = episodes::list(&args.dataset)?;
    episodes::ensure_dir(&args.out)?;
    let choice = kernels::gpu::choose(args.backend)
        .map_err(|e| DatasetError::Argument(format!("--backend: wgpu: {e}")))?;
    let backend = match &choice {
        kernels::gpu::Choice::Cpu(_) => "cpu",
        kernels::gpu::Choice::Wgpu(_) => "wgpu",
    };
    if args.backend != kernels::gpu::BackendPref::Cpu {
        progress.note(&format!("backend: {choice}"));
    }
    let calibration = match &args.calibration {
        Some(path) => Some(
            models::calibration::CalibrationFile::load(path, &cfg.name)
                .map_err(|e| DatasetError::Weights(e.to_string()))?,
        ),
        None => None,
    };
    let mut experts = Experts::load(&cfg, args.weights.as_deref(), &choice, calibration.as_ref())?;
    let stop_after = args.stop_after_episodes;

    let base_inputs = base_fingerprint(args, &cfg, &rig, backend, calibration.as_ref())?;
    let camera_names: Vec<&str> = expert_cameras.iter().map(String::as_str).collect();
    let measure = EpisodeMeasure {
        cameras_from: (&rig).into(),
        horizon,
        lambda_depth: SEED_LAMBDA_DEPTH,
        cameras: &expert_cameras,
    };
    let mut done: Vec<EpisodeRecord> = Vec::new();
    let mut skipped = Vec::new();
    let (mut computed, mut computed_frames) = (0usize, 0usize);
    let started = Instant::now();
    for (i, file) in files.iter().enumerate() {
        let mut inputs = base_inputs.clone();
        inputs["episode"] = file.fingerprint();
        if let Some(record) = finished(&args.out, file, &inputs) {
            progress.done(&format!("{}: done earlier, reused", file.stem));
            done.push(record);
            continue;
        }
        // A simulator's episode carries its exact camera models and arm bases: they win
        // over the hand-edited rig.
        let recorded = match episodes::recorded_cameras(&file.path, &camera_names) {
            Ok(r) => r,
            Err(e) => {
                progress.done(&format!("{}: skipped: {e}", file.file_name));
                episodes::remove_stale(&args.out, &file.stem)?;
                skipped.push(json!({"file": file.file_name, "reason": e}));
                continue;
            }
        };
        let measure = EpisodeMeasure {
            cameras_from: recorded.as_ref().map_or(measure.cameras_from, Into::into),
            ..measure
        };
        let stop_midway = stop_after == Some(computed);
        let t0 = Instant::now();
        let at = (i, files.len());
        let result = episode::compute(
            &measure,
            &mut experts,
            file,
            &args.out,
            inputs,
            (&mut *progress, at),
            stop_midway,
        );
        match result {
            Ok(record) => {
                let fps = record.frames as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                progress.done(&format!(
                    "{}: {} frames, {fps:.1} frames/s",
                    file.stem, record.frames
                ));
                computed += 1;
                computed_frames += record.frames;
                done.push(record);
            }
            Err(Skip::Episode(e)) => {
                progress.done(&format!("{}: skipped: {e}", file.file_name));
                episodes::remove_stale(&args.out, &file.stem)?;
                skipped.push(json!({"file": file.file_name, "reason": e.to_string()}));
            }
            Err(Skip::Stopped { frame }) => {
                return Ok(WeightsOutcome::Stopped {
                    episode: file.stem.clone(),
                    frame,
                });
            }
            Err(Skip::Run(e)) => return Err(e),
        }
    }
    let expert_seconds = started.elapsed().as_secs_f64();

    // λ: for `scale`, from the dataset maxima of pass 1.
    let mut totals = vec![AdherenceTally::default(); experts.len()];
    for r in &done {
        for (t, s) in totals.iter_mut().zip(&r.experts) {
            t.merge(s);
        }
    }
    let kinds: Vec<RepresentationKind> = (0..experts.len()).map(|j| experts.kind(j)).collect();
    // Measured: the seed defines an adherence for the kind (defined or not on a frame).
    let measured: Vec<bool> = kinds.iter().map(|&k| defines_adherence(k)).collect();
    let lambdas = lambdas(args.lambda, &kinds, &totals, &measured)?;

    // Pass 2: weights, one episode at a time.
    let mut all_weights: Vec<f64> = Vec::new();
    let mut no_weight = 0usize;
    for r in &done {
        let dir = args.out.join(&r.episode);
        let path = dir.join("adherence.npy");
        let (shape, adh) = episodes::read_npy_f32(&path)?;
        if shape != [r.frames, kinds.len()] {
            return Err(DatasetError::Argument(format!(
                "{}: shape {shape:?}, expected [{}, {}] (remove the episode's directory to \
                 recompute it)",
                path.display(),
                r.frames,
                kinds.len()
            )));
        }
        let weights = episode_weights(&adh, &kinds, &lambdas).map_err(DatasetError::Metric)?;
        for &w in &weights {
            if w.is_nan() {
                no_weight += 1;
            } else {
                all_weights.push(f64::from(w));
            }
        }
        episodes::write_npy(&dir.join("weights.npy"), &[r.frames], &weights)?;
    }

    let columns: Vec<serde_json::Value> = (0..kinds.len())
        .map(|j| {
            json!({
                "column": j,
                "expert": format!("expert{j}"),
                "kind": kinds[j].name(),
                "camera": expert_cameras[j],
                "measured": measured[j],
                "lambda": if measured[j] { json!(lambdas.get(kinds[j])) } else { json!(null) },
            })
        })
        .collect();
    episodes::write_json(&args.out.join("experts.json"), &json!(columns))?;

    let summary = summary_json(SummaryParts {
        args,
        cfg: &cfg,
        horizon,
        done: &done,
        skipped: &skipped,
        totals: &totals,
        columns: &columns,
        weights: &all_weights,
        no_weight,
        computed,
        computed_frames,
        expert_seconds,
        backend,
    });
    episodes::write_json(&args.out.join("summary.json"), &summary)?;
    if !all_weights.is_empty() {
        let title = format!("self-consistency weights ({} lambda)", args.lambda.name());
        midmoe_plot::histogram_png(
            &args.out.join("weights_hist.png"),
            &all_weights,
            args.bins,
            &title,
            "weight",
        )
        .map_err(DatasetError::Plot)?;
    }
    progress.note(&format!(
        "{} episodes ({} computed, {} reused), {} skipped; summary: {}",
        done.len(),
        computed,
        done.len() - computed,
        skipped.len(),
        args.out.join("summary.json").display()
    ));
    if done.is_empty() {
        return Err(DatasetError::AllSkipped {
            skipped: skipped.len(),
        });
    }
    Ok(WeightsOutcome::Finished)
}

/// The inputs every episode's outputs depend on (the episode file is added per episode).
fn base_fingerprint(
    args: &WeightsOptions,
    cfg: &ModelConfig,
    rig: &models::geometry::RigConfig,
    backend: &str,
    calibration: Option<&models::calibration::CalibrationFile>,
) -> Result<serde_json::Value, DatasetError> {
    let weights = match &args.weights {
        None => json!("deterministic"),
        Some(path) => {
            let meta = std::fs::metadata(path).map_err(|source| DatasetError::Io {
                path: path.clone(),
                source,
            })?;
            let mtime = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            json!({"file": path.display().to_string(), "size": meta.len(), "mtime_ns": mtime.to_string()})
        }
    };
    let to_json = |what: &str, v: Result<serde_json::Value, serde_json::Error>| {
        v.map_err(|e| DatasetError::Argument(format!("fingerprint of the {what}: {e}")))
    };
    Ok(json!({
        "format": 1,
        "model": to_json("model", serde_json::to_value(cfg))?,
        "weights": weights,
        "rig": to_json("rig", serde_json::to_value(rig))?,
        "horizon": args.horizon,
        // The backends agree to rounding, not bit for bit: a change recomputes.
        "backend": backend,
        // int8 ranges change the experts' outputs: a different file recomputes.
        "precision": if calibration.is_some() { "int8" } else { "f32" },
        "calibration": to_json("calibration", serde_json::to_value(calibration))?,
    }))
}

/// The episode's record when its outputs are complete and were made from `inputs`.
fn finished(out: &Path, file: &EpisodeFile, inputs: &serde_json::Value) -> Option<EpisodeRecord> {
    let dir = out.join(&file.stem);
    let value = episodes::read_json(&dir.join("episode.json")).ok()?;
    let record: EpisodeRecord = serde_json::from_value(value).ok()?;
    (record.inputs == *inputs && dir.join("adherence.npy").is_file()).then_some(record)
}

fn lambdas(
    choice: Lambda,
    kinds: &[RepresentationKind],
    totals: &[AdherenceTally],
    measured: &[bool],
) -> Result<Lambdas, DatasetError> {
    match choice {
        Lambda::Paper => Ok(Lambdas::paper()),
        Lambda::Uniform => Ok(Lambdas::uniform()),
        Lambda::Scale => {
            let maxima: Vec<(RepresentationKind, f32)> = kinds
                .iter()
                .zip(totals)
                .zip(measured)
                .filter(|(_, m)| **m)
                .filter_map(|((k, s), _)| s.max.map(|m| (*k, m)))
                .collect();
            Lambdas::scale(&maxima).map_err(DatasetError::Metric)
        }
    }
}

struct SummaryParts<'a> {
    args: &'a WeightsOptions,
    cfg: &'a ModelConfig,
    horizon: Horizon,
    done: &'a [EpisodeRecord],
    skipped: &'a [serde_json::Value],
    totals: &'a [AdherenceTally],
    columns: &'a [serde_json::Value],
    weights: &'a [f64],
    no_weight: usize,
    computed: usize,
    computed_frames: usize,
    expert_seconds: f64,
    backend: &'a str,
}

fn summary_json(p: SummaryParts<'_>) -> serde_json::Value {
    let frames: usize = p.done.iter().map(|r| r.frames).sum();
    let experts: Vec<serde_json::Value> = p
        .columns
        .iter()
        .zip(p.totals)
        .map(|(col, s)| {
            let mut e = col.clone();
            let ss = s.sensitivity_score();
            e["sensitivity_score"] = json!(ss);
            e["mean_adherence"] = json!(ss);
            e["max_adherence"] = json!(s.max);
            e["frames_defined"] = json!(s.defined);
            e["frames_undefined"] = json!(s.undefined);
            e["first_undefined"] = json!(s.first_undefined);
            e
        })
        .collect();
    let mut sorted = p.weights.to_vec();
    sorted.sort_by(f64::total_cmp);
    let quantile = |q: f64| -> Option<f64> {
        (!sorted.is_empty()).then(|| sorted[((sorted.len() - 1) as f64 * q).round() as usize])
    };
    let mean = (!sorted.is_empty()).then(|| sorted.iter().sum::<f64>() / sorted.len() as f64);
    let fps =
        (p.computed_frames > 0).then(|| p.computed_frames as f64 / p.expert_seconds.max(1e-9));
    json!({
        "command": "weights",
        "dataset": p.args.dataset.display().to_string(),
        "model": p.cfg.name,
        "backend": p.backend,
        "weights_file": p.args.weights.as_ref().map(|w| w.display().to_string()),
        "lambda": p.args.lambda.name(),
        "horizon": {"timesteps": p.args.horizon, "points": p.horizon.points, "stride": p.horizon.stride},
        "arms": "both; an expert's adherence is the minimum over the two arms",
        "episodes": p.done.len(),
        "frames": frames,
        "episode_names": p.done.iter().map(|r| r.episode.clone()).collect::<Vec<_>>(),
        "skipped": p.skipped,
        "experts": experts,
        "weights_stats": {
            "count": sorted.len(),
            "frames_without_weight": p.no_weight,
            "mean": mean,
            "min": sorted.first(),
            "p10": quantile(0.1),
            "p50": quantile(0.5),
            "p90": quantile(0.9),
            "max": sorted.last(),
        },
        // Differs between an interrupted-and-resumed run and a straight one; everything
        // else in this file does not.
        "run": {
            "episodes_computed": p.computed,
            "episodes_reused": p.done.len() - p.computed,
            "frames_computed": p.computed_frames,
            "seconds": p.expert_seconds,
            "frames_per_second": fps,
        },
    })
}
