//! `midmoe rig`: the rig description as this binary reads it, as JSON (what the Python side
//! checks its own reading of the same file against).

use std::io::Write;

use clap::Args;
use firmware_bridge::arm::ArmDescription;
use midmoe_rig::{CarriedBy, Rig};
use serde_json::{Value, json};

use super::CliError;

#[derive(Debug, Args)]
pub struct RigArgs {
    #[command(flatten)]
    rig: RigChoice,
}

/// Which rig a command describes or runs on.
#[derive(Debug, Clone, Args)]
pub struct RigChoice {
    /// The rig: a built-in one (aloha-sim: gym-aloha's scene; aloha-bench: the real ALOHA
    /// bench) or a rig file (.toml, the format of rig/aloha-sim.toml).
    #[arg(long, value_name = "NAME|FILE", default_value = midmoe_rig::ALOHA_SIM)]
    rig: String,
}

impl RigChoice {
    /// The rig, read and validated (its arm too).
    pub fn load(&self) -> Result<(Rig, ArmDescription), CliError> {
        let rig = Rig::load(&self.rig)?;
        let arm = ArmDescription::from_rig(&rig)?;
        Ok((rig, arm))
    }
}

pub fn run(args: RigArgs) -> Result<(), CliError> {
    let (rig, arm) = args.rig.load()?;
    eprintln!("{}", rig.describe());
    let text = serde_json::to_string_pretty(&rig_json(&rig, &arm))
        .map_err(|e| CliError::Argument(format!("cannot write the rig as JSON: {e}")))?;
    // Not println!: a closed pipe (`midmoe rig | head`) is an error, not a panic.
    writeln!(std::io::stdout().lock(), "{text}")
        .map_err(|e| CliError::Argument(format!("cannot print the rig: {e}")))
}

/// What a run on `rig` defaults to beyond the rig's own numbers (the runtime's
/// `SystemConfig::for_rig`, the lockstep clock's emulated latencies, the blend's and the
/// threads' start-up constants): the peer reads them
/// from here rather than restating them.
fn run_defaults(rig: &Rig) -> Value {
    let run = runtime::system::SystemConfig::for_rig(rig);
    let latency = runtime::system::EmulatedLatency::default();
    json!({
        "camera_hz": run.camera_hz,
        "expert_hz": run.expert_hz,
        "max_age_ms": run.staleness.max_age_ms,
        // The ensemble's weight rate, as the blend holds it (f32).
        "ensemble_m": runtime::chunk::DEFAULT_ENSEMBLE_M,
        "epoch_delay_ns": runtime::system::EPOCH_DELAY_NS,
        "bus_offset_ns": runtime::system::BUS_OFFSET_NS,
        "emulated_latency_ms": {
            "camera": latency.camera_ms,
            "expert": latency.expert_ms,
            "policy": latency.policy_ms,
        },
    })
}

fn rig_json(rig: &Rig, arm: &ArmDescription) -> Value {
    let bound = rig.step_bound();
    let arms: Vec<Value> = rig
        .arms()
        .iter()
        .map(|a| {
            json!({
                "name": a.name,
                "base": {"position": a.base.position, "yaw_rad": a.base.yaw.radians()},
            })
        })
        .collect();
    let cameras: Vec<Value> = rig
        .cameras()
        .iter()
        .map(|c| {
            let carried_by = match c.carried_by {
                CarriedBy::World => "world",
                CarriedBy::Arm(i) => rig.arms()[i].name.as_str(),
            };
            json!({"name": c.name, "carried_by": carried_by})
        })
        .collect();
    let joints: Vec<Value> = arm
        .joints()
        .iter()
        .map(|j| {
            json!({
                "name": j.name,
                "id": j.id,
                "model": j.model.name(),
                "operating_mode": j.operating_mode.name(),
                "min_radians": j.min_radians,
                "max_radians": j.max_radians,
                "offset_radians": j.offset_radians,
                "min_position_limit": j.min_position_limit,
                "max_position_limit": j.max_position_limit,
                "gripper": j.gripper.map(|g| json!({
                    "closed_radians": g.closed_radians,
                    "open_radians": g.open_radians,
                })),
            })
        })
        .collect();
    let shadows: Vec<Value> = arm
        .shadows()
        .iter()
        .map(|s| json!({"joint": s.joint, "id": s.id}))
        .collect();
    json!({
        "name": rig.name(),
        "source": rig.source().to_string(),
        "control_rate_hz": rig.control_rate_hz(),
        // As the control loop truncates it.
        "period_ns": (1e9 / rig.control_rate_hz()) as u64,
        "step_bound": {
            "joint_deg": bound.joint_deg,
            // As the safety layer computes it (f32).
            "joint_rad": bound.joint_deg.to_radians(),
            "gripper": bound.gripper,
        },
        "episode_steps": rig.episode_steps(),
        "run_defaults": run_defaults(rig),
        "finger": rig.finger().map(|f| json!({"closed_m": f.closed_m, "open_m": f.open_m})),
        "joint_vector_width": rig.joint_vector_width(),
        "arms": arms,
        "cameras": cameras,
        "arm": {
            "name": arm.name(),
            "baud_rate": arm.baud_rate(),
            "joints": joints,
            "shadows": shadows,
            "all_ids": arm.all_ids(),
        },
    })
}
