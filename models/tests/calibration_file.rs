//! int8 calibration files: a policy built from the file its calibration wrote runs the same
//! int8 plans bit for bit; a file made for another model, other weights or another plan, or a
//! damaged one, is refused with an error naming the problem.

use std::path::Path;

use models::calibration::{CalibrationFile, CalibrationFileError, TRUNKS};
use models::config::ModelConfig;
use models::policy::{Frame, Policy, PolicyError, policy_spec};
use models::weights::{WeightSet, deterministic_u8};

/// `tiny` with every expert and the camera trunks int8.
fn int8_tiny() -> ModelConfig {
    let mut cfg = ModelConfig::load("tiny").unwrap();
    for e in &mut cfg.experts {
        e.int8 = true;
    }
    cfg.cameras.int8_trunks = true;
    cfg
}

const H: usize = 24;
const W: usize = 32;

fn frame_sets(first: usize, n: usize, cameras: usize) -> Vec<Vec<Vec<u8>>> {
    (first..first + n)
        .map(|s| {
            (0..cameras)
                .map(|c| deterministic_u8(&format!("calfile.{s}.{c}"), H * W * 3))
                .collect()
        })
        .collect()
}

fn views(sets: &[Vec<Vec<u8>>]) -> Vec<Vec<Frame<'_>>> {
    sets.iter()
        .map(|set| {
            set.iter()
                .map(|d| Frame {
                    data: d,
                    height: H,
                    width: W,
                })
                .collect()
        })
        .collect()
}

fn actions(p: &mut Policy, frames: &[Frame<'_>], cfg: &ModelConfig) -> Vec<f32> {
    let qpos = vec![0.05f32; cfg.action.dim];
    let mut out = vec![0f32; cfg.action.chunk * cfg.action.dim];
    p.infer(frames, &qpos, &mut out).unwrap();
    out
}

fn file_error(r: Result<Policy, PolicyError>) -> CalibrationFileError {
    match r {
        Err(PolicyError::CalibrationFile(e)) => e,
        Err(other) => panic!("expected a calibration file error, got {other}"),
        Ok(_) => panic!("expected a calibration file error, the policy was built"),
    }
}

#[test]
fn a_policy_from_its_saved_calibration_runs_the_same_int8_plans() {
    let cfg = int8_tiny();
    let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
    let cal_sets = frame_sets(0, 3, cfg.cameras.count);
    let measured = Policy::new(&cfg, &ws, &views(&cal_sets), 5).unwrap();
    let file = measured.calibration().clone();
    assert_eq!(file.calibration_frames, 3);
    assert_eq!(
        file.plans.len(),
        cfg.experts.len() + 1,
        "every expert and the trunks"
    );
    assert!(file.plans.iter().all(|p| !p.ranges.is_empty()));

    let dir = tempdir();
    let path = dir.join("calib.json");
    file.save(&path).unwrap();
    let loaded = CalibrationFile::load(&path, &cfg.name).unwrap();
    assert_eq!(loaded, file);

    let mut from_file = Policy::with_calibration_file(&cfg, &ws, &loaded, 5).unwrap();
    let mut measured = measured;
    // Different frames from the calibration ones: the plans, not the inputs, must agree.
    let held = frame_sets(10, 1, cfg.cameras.count);
    let held = views(&held);
    let a = actions(&mut measured, &held[0], &cfg);
    let b = actions(&mut from_file, &held[0], &cfg);
    assert_eq!(
        a, b,
        "the file's policy must equal the measured one bit for bit"
    );
    assert_eq!(from_file.calibration(), &file);

    // And it really is int8: an f32 policy gives other actions.
    let mut f32_cfg = cfg.clone();
    for e in &mut f32_cfg.experts {
        e.int8 = false;
    }
    f32_cfg.cameras.int8_trunks = false;
    let mut f = Policy::new(&f32_cfg, &ws, &[], 5).unwrap();
    assert_ne!(actions(&mut f, &held[0], &cfg), a);
}

#[test]
fn a_file_for_other_weights_a_model_or_a_plan_is_refused() {
    let cfg = int8_tiny();
    let spec = policy_spec(&cfg).unwrap();
    let ws = WeightSet::deterministic(&spec);
    let sets = frame_sets(0, 2, cfg.cameras.count);
    let file = Policy::new(&cfg, &ws, &views(&sets), 1)
        .unwrap()
        .calibration()
        .clone();

    // Other weights: one trunk convolution of the checkpoint scaled.
    let mut other = WeightSet::deterministic(&spec);
    let conv = spec
        .iter()
        .find(|t| t.name.starts_with("cameras.") && t.name.ends_with("conv1.weight"))
        .unwrap();
    let scaled: Vec<f32> = other
        .take(&conv.name, &conv.shape)
        .unwrap()
        .iter()
        .map(|x| x * 1.5)
        .collect();
    other.insert(&conv.name, &conv.shape, scaled).unwrap();
    let e = file_error(Policy::with_calibration_file(&cfg, &other, &file, 1));
    assert!(
        matches!(&e, CalibrationFileError::Weights { plan, .. } if plan == TRUNKS),
        "{e}"
    );

    // A range tampered with.
    let mut bad = file.clone();
    let r = &mut bad.plans[0].ranges[0];
    (r.min, r.max) = (1.0, -1.0);
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &bad, 1));
    assert!(matches!(e, CalibrationFileError::BadRange { .. }), "{e}");
    // … or blown up to a width that would quantise every real input to one value.
    let mut wide = file.clone();
    let r = &mut wide.plans[0].ranges[0];
    (r.min, r.max) = (-1e38, 1e38);
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &wide, 1));
    assert!(matches!(e, CalibrationFileError::BadRange { .. }), "{e}");

    // A convolution left out, one listed twice, an op that is not a convolution.
    let mut missing = file.clone();
    missing.plans[0].ranges.pop();
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &missing, 1));
    assert!(
        matches!(e, CalibrationFileError::MissingRange { .. }),
        "{e}"
    );
    let mut twice = file.clone();
    let first = twice.plans[0].ranges[0];
    twice.plans[0].ranges.push(first);
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &twice, 1));
    assert!(matches!(e, CalibrationFileError::Duplicate { .. }), "{e}");
    let mut not_conv = file.clone();
    not_conv.plans[0].ranges[0].op = not_conv.plans[0].ops - 1;
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &not_conv, 1));
    assert!(matches!(e, CalibrationFileError::NotAConv { .. }), "{e}");

    // No entry for an expert.
    let mut no_expert = file.clone();
    no_expert.plans.retain(|p| p.name != "expert0");
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &no_expert, 1));
    assert!(
        matches!(e, CalibrationFileError::MissingPlan(ref n) if n == "expert0"),
        "{e}"
    );

    // Ranges for a plan this config runs in f32.
    let mut f32_expert = cfg.clone();
    f32_expert.experts[1].int8 = false;
    let e = file_error(Policy::with_calibration_file(&f32_expert, &ws, &file, 1));
    assert!(
        matches!(e, CalibrationFileError::Unused(ref n) if n == "expert1"),
        "{e}"
    );

    // Another plan with the same name (an op count that does not match).
    let mut other_plan = file.clone();
    other_plan.plans[0].ops += 1;
    let e = file_error(Policy::with_calibration_file(&cfg, &ws, &other_plan, 1));
    assert!(matches!(e, CalibrationFileError::OpCount { .. }), "{e}");
}

#[test]
fn damaged_or_foreign_files_are_clear_errors() {
    let dir = tempdir();
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let cfg = int8_tiny();
    let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
    let sets = frame_sets(0, 1, cfg.cameras.count);
    let file = Policy::new(&cfg, &ws, &views(&sets), 1)
        .unwrap()
        .calibration()
        .clone();
    let good = serde_json::to_string(&file).unwrap();

    let truncated = write("t.json", &good[..good.len() / 2]);
    let e = CalibrationFile::load(&truncated, "tiny").unwrap_err();
    assert!(matches!(e, CalibrationFileError::Parse { .. }), "{e}");
    assert!(e.to_string().contains("t.json"), "{e}");

    let other_model = write("m.json", &good);
    let e = CalibrationFile::load(&other_model, "compact").unwrap_err();
    assert!(matches!(e, CalibrationFileError::Model { .. }), "{e}");

    let other_format = write("f.json", &good.replace("midmoe-calibration/1", "calib/0"));
    let e = CalibrationFile::load(&other_format, "tiny").unwrap_err();
    assert!(matches!(e, CalibrationFileError::Format { .. }), "{e}");

    let e = CalibrationFile::load(Path::new("/nonexistent/c.json"), "tiny").unwrap_err();
    assert!(matches!(e, CalibrationFileError::Io { .. }), "{e}");

    // Saving goes through a temporary file: a failed save leaves nothing behind.
    let unwritable = dir.join("no-such-dir").join("c.json");
    assert!(file.save(&unwritable).is_err());
    assert!(!unwritable.exists());
}

fn tempdir() -> std::path::PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "midmoe-calfile-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}
