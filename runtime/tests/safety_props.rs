//! Property test of the safety layer: over arbitrary sequences of targets (NaN, ±inf, huge,
//! out of limits, missing), reads (out-of-limit positions, non-finite, wrong length, failed,
//! alerts), time jumps, watchdog ages and torque-off resets, every command obeys the rules of
//! `runtime::safety`, checked against an independent model of what the test fed in.

use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};

use firmware_bridge::arm::ArmDescription;
use runtime::safety::{ArmRead, ArmSafety, Command, JointLimit, SafetyConfig};
use runtime::system::SystemConfig;

const MS: u64 = 1_000_000;

#[derive(Debug, Clone)]
enum Read {
    Ok(Vec<f32>),
    Failed,
    Alert,
}

#[derive(Debug, Clone)]
struct Tick {
    /// Time since the previous tick.
    dt_ns: u64,
    read: Read,
    target: Option<Vec<f32>>,
    /// How long ago the player was last fresh (`None` = never).
    fresh_age_ns: Option<u64>,
    reset_torque_off: bool,
}

/// Mostly plausible joint values, sometimes outside any limit, huge or non-finite.
fn value() -> impl Strategy<Value = f32> {
    prop_oneof![
        20 => -4.0f32..4.0,
        2 => -1e30f32..1e30,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
    ]
}

/// Half the time all near 0 (inside every ALOHA limit, gripper included), so that targets
/// often lie close enough to the previous command to pass unchanged.
fn values(joints: usize) -> impl Strategy<Value = Vec<f32>> {
    prop_oneof![
        15 => prop::collection::vec(0.0f32..0.05, joints),
        15 => prop::collection::vec(value(), joints),
        // Wrong lengths.
        1 => prop::collection::vec(value(), 0..joints + 3),
    ]
}

fn tick(joints: usize) -> impl Strategy<Value = Tick> {
    let dt = prop_oneof![
        20 => Just(20 * MS),
        3 => 0..50 * MS,
        1 => 0..3000 * MS,
    ];
    let read = prop_oneof![
        200 => values(joints).prop_map(Read::Ok),
        40 => Just(Read::Failed),
        1 => Just(Read::Alert),
    ];
    let target = prop_oneof![8 => values(joints).prop_map(Some), 1 => Just(None)];
    let fresh = prop_oneof![
        200 => Just(Some(0)),
        30 => (0..2000 * MS).prop_map(Some),
        1 => Just(None),
    ];
    let reset = prop_oneof![40 => Just(false), 1 => Just(true)];
    (dt, read, target, fresh, reset).prop_map(|(dt_ns, read, target, fresh_age_ns, reset)| Tick {
        dt_ns,
        read,
        target,
        fresh_age_ns,
        reset_torque_off: reset,
    })
}

fn config() -> impl Strategy<Value = SafetyConfig> {
    let torque_off = prop_oneof![1 => Just(0), 4 => 100 * MS..3000 * MS];
    (1u32..6, 20 * MS..500 * MS, torque_off).prop_map(
        |(max_failed_reads, hold_after_ns, torque_off_after_ns)| SafetyConfig {
            max_failed_reads,
            hold_after_ns,
            torque_off_after_ns,
        },
    )
}

/// What the sequences exercised, summed over all cases.
#[derive(Debug, Default)]
struct Tally {
    writes: u64,
    passed_through: u64,
    limited: u64,
    holds: u64,
    torque_offs: u64,
    resumed_from_measurement: u64,
}

fn valid(values: &[f32], joints: usize) -> bool {
    values.len() == joints && values.iter().all(|v| v.is_finite())
}

fn run_case(
    limits: &[JointLimit],
    cfg: SafetyConfig,
    start_ns: u64,
    ticks: &[Tick],
    tally: &mut Tally,
) -> Result<(), TestCaseError> {
    let joints = limits.len();
    let mut arm = ArmSafety::new(limits, cfg).unwrap();
    let mut now = start_ns;
    // The model: the latest valid measurement, failed reads in a row, the last write since
    // the last stop/torque-off (`None` = the next write resumes from the measurement), and
    // whether torque-off is latched.
    let mut measured: Option<Vec<f32>> = None;
    let mut failed_in_a_row = 0u32;
    let mut anchor: Option<Vec<f32>> = None;
    let mut torque_off = false;
    for (k, t) in ticks.iter().enumerate() {
        now = now.saturating_add(t.dt_ns);
        if t.reset_torque_off {
            arm.reset_torque_off();
            torque_off = false;
            anchor = None;
        }
        let read = match &t.read {
            Read::Ok(p) => ArmRead::Ok(p),
            Read::Failed => ArmRead::Failed,
            Read::Alert => ArmRead::Alert,
        };
        match &t.read {
            Read::Ok(p) if valid(p, joints) => {
                measured = Some(p.clone());
                failed_in_a_row = 0;
            }
            Read::Alert => {
                torque_off = true;
                anchor = None;
            }
            _ => failed_in_a_row += 1,
        }
        let stopped = failed_in_a_row >= cfg.max_failed_reads;
        if stopped {
            anchor = None;
        }
        let fresh = t.fresh_age_ns.map(|age| now.saturating_sub(age));
        let command = arm.step(now, read, t.target.as_deref(), fresh);
        match command {
            Command::Write(w) => {
                tally.writes += 1;
                prop_assert!(!torque_off, "tick {k}: write while torque-off is latched");
                prop_assert!(
                    !stopped,
                    "tick {k}: write after {failed_in_a_row} failed reads"
                );
                let Some(m) = &measured else {
                    return Err(TestCaseError::fail(format!(
                        "tick {k}: write before any valid read"
                    )));
                };
                let target = t.target.as_deref().unwrap_or(&[]);
                prop_assert!(
                    valid(target, joints),
                    "tick {k}: wrote for target {target:?}"
                );
                prop_assert_eq!(w.len(), joints);
                let reference: Vec<f32> = match &anchor {
                    Some(previous) => previous.clone(),
                    None => {
                        tally.resumed_from_measurement += 1;
                        m.iter()
                            .zip(limits)
                            .map(|(&v, l)| v.max(l.min).min(l.max))
                            .collect()
                    }
                };
                let mut passes = true;
                for j in 0..joints {
                    let l = limits[j];
                    prop_assert!(
                        w[j].is_finite() && l.min <= w[j] && w[j] <= l.max,
                        "tick {k} joint {j}: {} outside [{}, {}]",
                        w[j],
                        l.min,
                        l.max
                    );
                    prop_assert!(
                        (w[j] - reference[j]).abs() <= l.max_step,
                        "tick {k} joint {j}: {} → {} exceeds {}",
                        reference[j],
                        w[j],
                        l.max_step
                    );
                    let t = target[j];
                    passes &= l.min <= t && t <= l.max && (t - reference[j]).abs() <= l.max_step;
                }
                // A target already safe goes through unchanged.
                if passes {
                    prop_assert_eq!(w, target, "tick {}: a safe target was altered", k);
                    tally.passed_through += 1;
                } else {
                    tally.limited += 1;
                }
                anchor = Some(w.to_vec());
            }
            Command::Hold => tally.holds += 1,
            Command::TorqueOff => {
                tally.torque_offs += 1;
                torque_off = true;
                anchor = None;
            }
        }
        if torque_off {
            prop_assert!(
                !matches!(command, Command::Write(_)),
                "tick {k}: after an alert or torque-off only TorqueOff/Hold"
            );
        }
    }
    Ok(())
}

#[test]
fn every_write_is_within_limits_and_rate_and_only_when_allowed() {
    let limits = SystemConfig::default()
        .arm_limits(&ArmDescription::aloha_follower())
        .unwrap();
    let joints = limits.len();
    let strategy = (
        config(),
        0u64..1_000_000 * MS,
        prop::collection::vec(tick(joints), 200..300),
    );
    let mut runner = TestRunner::new(Config {
        cases: 256,
        failure_persistence: None,
        ..Config::default()
    });
    // `run` takes an `Fn`: the tally is shared through a RefCell.
    let tally = std::cell::RefCell::new(Tally::default());
    let result = runner.run(&strategy, |(cfg, start_ns, ticks)| {
        run_case(&limits, cfg, start_ns, &ticks, &mut tally.borrow_mut())
    });
    if let Err(error) = result {
        panic!("{error}");
    }
    let tally = tally.into_inner();
    println!("{tally:?}");
    // The sequences reached every branch (the properties were not checked vacuously).
    assert!(tally.writes > 10_000, "{tally:?}");
    assert!(tally.passed_through > 1_000, "{tally:?}");
    assert!(tally.limited > 1_000, "{tally:?}");
    assert!(tally.holds > 1_000, "{tally:?}");
    assert!(tally.torque_offs > 1_000, "{tally:?}");
    assert!(tally.resumed_from_measurement > 256, "{tally:?}");
}
