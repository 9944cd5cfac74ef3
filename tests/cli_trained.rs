//! The committed trained checkpoints (checkpoints/sim-lift) through `midmoe run`: they run
//! on simulated arms with the config they carry, refuse another model, and a checkpoint
//! that says its policy is untrained is refused on real arms like seeded weights.

mod support;

use std::path::PathBuf;

use support::{assert_clean_failure, midmoe, stderr};

fn checkpoint(variant: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("checkpoints/sim-lift")
        .join(variant)
        .join("policy.safetensors")
}

/// `variant` runs on simulated arms as `model` with `experts` experts, from its own config.
fn runs_on_simulated_arms_with_its_own_config(variant: &str, model: &str, experts: usize) {
    let report = std::env::temp_dir().join(format!(
        "midmoe-trained-{variant}-{}.json",
        std::process::id()
    ));
    let ckpt = checkpoint(variant);
    let out = midmoe(&[
        "run",
        "--weights",
        ckpt.to_str().unwrap(),
        "--camera-size",
        "96x128",
        "--duration",
        "3",
        "--no-realtime",
        "--report",
        report.to_str().unwrap(),
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{variant}: {text}{}", stderr(&out));
    assert!(
        stderr(&out).contains("trained: stage 2"),
        "{}",
        stderr(&out)
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["model"], model, "{r}");
    assert_eq!(r["experts"].as_object().unwrap().len(), experts, "{r}");
    assert!(r["chunks"].as_u64().unwrap() > 3, "{r}");
    assert_eq!(r["allocations_after_start"], 0, "{r}");
}

#[test]
fn the_moe_checkpoint_runs_on_simulated_arms() {
    runs_on_simulated_arms_with_its_own_config("moe", "sim", 4);
}

#[test]
fn the_no_experts_checkpoint_runs_on_simulated_arms() {
    runs_on_simulated_arms_with_its_own_config("no-experts", "sim-no-experts", 0);
}

#[test]
fn a_checkpoint_refuses_another_model() {
    let ckpt = checkpoint("moe");
    let out = midmoe(&[
        "run",
        "--model",
        "compact",
        "--weights",
        ckpt.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "trained for model \"sim\"");
}

#[test]
fn a_checkpoint_whose_policy_is_untrained_is_refused_on_real_arms() {
    let mut ws = models::weights::WeightSet::load(&checkpoint("moe")).unwrap();
    let record = ws
        .metadata(models::checkpoint::TRAINED_KEY)
        .unwrap()
        .to_owned();
    let untrained = record.replace("\"policy_trained\": true", "\"policy_trained\": false");
    assert_ne!(untrained, record);
    ws.set_metadata(models::checkpoint::TRAINED_KEY, &untrained);
    let path =
        std::env::temp_dir().join(format!("midmoe-stage1-{}.safetensors", std::process::id()));
    ws.save(&path).unwrap();
    let serial = "serial:/dev/midmoe-no-such-device";
    let out = midmoe(&[
        "run",
        "--weights",
        path.to_str().unwrap(),
        "--bus",
        serial,
        "--bus",
        serial,
    ]);
    assert_clean_failure(&out, "--allow-untrained");
    assert!(!stderr(&out).contains("midmoe-no-such"), "{}", stderr(&out));
}
