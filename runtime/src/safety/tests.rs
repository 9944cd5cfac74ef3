use firmware_bridge::arm::ArmDescription;

use super::*;

const MS: u64 = 1_000_000;

fn limit(min: f32, max: f32, max_step: f32) -> JointLimit {
    JointLimit { min, max, max_step }
}

/// Two joints in [-1, 1], 0.125 per tick (binary-exact sums); hold after 200 ms, torque off
/// after 1 s, 3 failed reads.
fn arm() -> ArmSafety {
    let limits = [limit(-1.0, 1.0, 0.125), limit(-1.0, 1.0, 0.125)];
    ArmSafety::new(&limits, SafetyConfig::default()).unwrap()
}

trait CommandExt {
    /// The written values, or `None` for anything else.
    fn clone_to_vec(&self) -> Option<Vec<f32>>;
}

impl CommandExt for Command<'_> {
    fn clone_to_vec(&self) -> Option<Vec<f32>> {
        match self {
            Command::Write(values) => Some(values.to_vec()),
            _ => None,
        }
    }
}

fn written(command: Command<'_>) -> Vec<f32> {
    match command {
        Command::Write(values) => values.to_vec(),
        other => panic!("expected a write, got {other:?}"),
    }
}

#[test]
fn refuses_bad_limits_and_configs() {
    let cfg = SafetyConfig::default();
    assert_eq!(ArmSafety::new(&[], cfg).err(), Some(SafetyError::NoJoints));
    let bad = [
        limit(1.0, -1.0, 0.1),
        limit(0.0, 0.0, 0.1),
        limit(f32::NAN, 1.0, 0.1),
        limit(0.0, f32::INFINITY, 0.1),
        limit(0.0, 1.0, 0.0),
        limit(0.0, 1.0, f32::NAN),
    ];
    for b in bad {
        let limits = [limit(0.0, 1.0, 0.1), b];
        assert_eq!(
            ArmSafety::new(&limits, cfg).err(),
            Some(SafetyError::BadLimit { joint: 1 }),
            "{b:?}"
        );
    }
    let many = [limit(0.0, 1.0, 0.1); MAX_JOINTS + 1];
    assert_eq!(
        ArmSafety::new(&many, cfg).err(),
        Some(SafetyError::TooManyJoints { got: 17 })
    );
    for cfg in [
        SafetyConfig {
            max_failed_reads: 0,
            ..cfg
        },
        SafetyConfig {
            hold_after_ns: 0,
            ..cfg
        },
    ] {
        assert_eq!(
            ArmSafety::new(&many[..2], cfg).err(),
            Some(SafetyError::BadConfig)
        );
    }
}

#[test]
fn nothing_is_commanded_before_a_valid_read() {
    let mut a = arm();
    let target = [0.0, 0.0];
    assert_eq!(
        a.step(0, ArmRead::Failed, Some(&target), Some(0)),
        Command::Hold
    );
    // Wrong length and non-finite reads are no state either.
    assert_eq!(
        a.step(MS, ArmRead::Ok(&[0.0]), Some(&target), Some(MS)),
        Command::Hold
    );
    assert_eq!(
        a.step(
            2 * MS,
            ArmRead::Ok(&[0.0, f32::NAN]),
            Some(&target),
            Some(2 * MS)
        ),
        Command::Hold
    );
    // The third bad read in a row is a stop, not just "no state".
    assert_eq!(a.state(), ArmMode::Stopped(Intervention::ReadsFailed));
    assert_eq!(a.interventions().get(Intervention::NoState), 2);
    assert_eq!(a.last_command(), None);
}

#[test]
fn the_first_write_is_rate_limited_from_the_measured_position() {
    let mut a = arm();
    let w = written(a.step(0, ArmRead::Ok(&[0.5, -0.5]), Some(&[0.52, 0.9]), Some(0)));
    assert_eq!(w, vec![0.52, -0.375]);
    assert_eq!(a.interventions().get(Intervention::RateLimited), 1);
    assert_eq!(a.state(), ArmMode::Active);
    // The next write is limited from that write, not from the (unchanged) measurement.
    let w = written(a.step(
        20 * MS,
        ArmRead::Ok(&[0.5, -0.5]),
        Some(&[0.52, 0.9]),
        Some(20 * MS),
    ));
    assert_eq!(w, vec![0.52, -0.25]);
    assert_eq!(a.last_command(), Some(&[0.52, -0.25][..]));
}

#[test]
fn a_measurement_outside_the_limits_is_resumed_from_the_nearest_limit() {
    let mut a = arm();
    let w = written(a.step(0, ArmRead::Ok(&[1.5, -3.0]), Some(&[1.5, -3.0]), Some(0)));
    assert_eq!(w, vec![1.0, -1.0]);
}

#[test]
fn targets_are_clamped_into_the_limits() {
    let mut a = arm();
    let w = written(a.step(0, ArmRead::Ok(&[0.95, -0.95]), Some(&[7.0, -1e30]), Some(0)));
    assert_eq!(w, vec![1.0, -1.0]);
    assert_eq!(a.interventions().get(Intervention::Clamped), 1);
    assert_eq!(a.interventions().get(Intervention::RateLimited), 0);
}

#[test]
fn a_non_finite_target_holds_the_last_safe_command() {
    let mut a = arm();
    let read = ArmRead::Ok(&[0.0, 0.0]);
    written(a.step(0, read, Some(&[0.0625, 0.0625]), Some(0)));
    for (k, bad) in [
        [f32::NAN, 0.0],
        [0.0, f32::INFINITY],
        [f32::NEG_INFINITY, 0.0],
    ]
    .iter()
    .enumerate()
    {
        let now = (k as u64 + 1) * 20 * MS;
        assert_eq!(a.step(now, read, Some(bad), Some(now)), Command::Hold);
        assert_eq!(a.state(), ArmMode::Holding(Intervention::NonFinite));
    }
    // A target of the wrong length is refused the same way.
    assert_eq!(
        a.step(80 * MS, read, Some(&[0.1]), Some(80 * MS)),
        Command::Hold
    );
    assert_eq!(a.interventions().get(Intervention::NonFinite), 4);
    assert_eq!(a.last_command(), Some(&[0.0625, 0.0625][..]));
    // Back to a good target: limited from the held command.
    let w = written(a.step(100 * MS, read, Some(&[1.0, 1.0]), Some(100 * MS)));
    assert_eq!(w, vec![0.1875, 0.1875]);
}

#[test]
fn a_starved_tick_holds_within_the_watchdog_grace() {
    let mut a = arm();
    let read = ArmRead::Ok(&[0.0, 0.0]);
    written(a.step(0, read, Some(&[0.0, 0.0]), Some(0)));
    assert_eq!(a.step(20 * MS, read, None, Some(0)), Command::Hold);
    assert_eq!(a.state(), ArmMode::Holding(Intervention::Starved));
    assert_eq!(a.interventions().get(Intervention::Starved), 1);
}

#[test]
fn the_watchdog_holds_then_turns_torque_off_and_latches() {
    let mut a = arm();
    let read = ArmRead::Ok(&[0.0, 0.0]);
    let target = [0.0, 0.0];
    written(a.step(0, read, Some(&target), Some(0)));
    written(a.step(199 * MS, read, Some(&target), Some(0)));
    assert_eq!(
        a.step(200 * MS, read, Some(&target), Some(0)),
        Command::Hold
    );
    assert_eq!(a.state(), ArmMode::Holding(Intervention::WatchdogHold));
    assert_eq!(
        a.step(999 * MS, read, Some(&target), Some(0)),
        Command::Hold
    );
    assert_eq!(
        a.step(1000 * MS, read, Some(&target), Some(0)),
        Command::TorqueOff
    );
    assert_eq!(
        a.state(),
        ArmMode::TorqueOff(Intervention::WatchdogTorqueOff)
    );
    // Latched: a fresh policy does not bring the torque back by itself.
    let now = 1020 * MS;
    assert_eq!(
        a.step(now, read, Some(&target), Some(now)),
        Command::TorqueOff
    );
    assert_eq!(a.interventions().get(Intervention::WatchdogHold), 2);
    assert_eq!(a.interventions().get(Intervention::WatchdogTorqueOff), 1);
    // After the reset the arm has moved (limp): resume from the new measurement.
    a.reset_torque_off();
    let now = 2000 * MS;
    let w = written(a.step(now, ArmRead::Ok(&[-0.75, 0.75]), Some(&target), Some(now)));
    assert_eq!(w, vec![-0.625, 0.625]);
}

#[test]
fn a_policy_that_never_delivers_trips_the_watchdog_from_the_first_tick() {
    let mut a = arm();
    let read = ArmRead::Ok(&[0.0, 0.0]);
    assert_eq!(a.step(5000 * MS, read, None, None), Command::Hold);
    assert_eq!(a.state(), ArmMode::Holding(Intervention::Starved));
    assert_eq!(a.step(5200 * MS, read, None, None), Command::Hold);
    assert_eq!(a.state(), ArmMode::Holding(Intervention::WatchdogHold));
    assert_eq!(a.step(6000 * MS, read, None, None), Command::TorqueOff);
}

#[test]
fn torque_off_after_zero_never_turns_torque_off() {
    let cfg = SafetyConfig {
        torque_off_after_ns: 0,
        ..SafetyConfig::default()
    };
    let mut a = ArmSafety::new(&[limit(-1.0, 1.0, 0.1)], cfg).unwrap();
    let read = ArmRead::Ok(&[0.0]);
    written(a.step(0, read, Some(&[0.0]), Some(0)));
    assert_eq!(a.step(u64::MAX, read, Some(&[0.0]), Some(0)), Command::Hold);
    assert_eq!(a.state(), ArmMode::Holding(Intervention::WatchdogHold));
}

#[test]
fn failed_reads_stop_the_arm_until_a_valid_read_then_resume_from_it() {
    let mut a = arm();
    let target = [1.0, 1.0];
    let mut now = 0;
    let mut tick = |a: &mut ArmSafety, read| {
        now += 20 * MS;
        a.step(now, read, Some(&target), Some(now)).clone_to_vec()
    };
    assert_eq!(
        tick(&mut a, ArmRead::Ok(&[0.0, 0.0])),
        Some(vec![0.125, 0.125])
    );
    // Two failed reads in a row: carry on from the last write.
    assert_eq!(tick(&mut a, ArmRead::Failed), Some(vec![0.25, 0.25]));
    assert_eq!(tick(&mut a, ArmRead::Ok(&[0.0])), Some(vec![0.375, 0.375]));
    // The third: stopped, and it stays stopped while reads keep failing.
    assert_eq!(tick(&mut a, ArmRead::Failed), None);
    assert_eq!(a.state(), ArmMode::Stopped(Intervention::ReadsFailed));
    assert_eq!(tick(&mut a, ArmRead::Failed), None);
    assert_eq!(a.interventions().get(Intervention::ReadsFailed), 2);
    // A valid read: resume, limited from where the arm is now, not from the last write.
    assert_eq!(
        tick(&mut a, ArmRead::Ok(&[-0.5, 0.9])),
        Some(vec![-0.375, 1.0])
    );
    assert_eq!(a.state(), ArmMode::Active);
}

#[test]
fn an_alert_turns_torque_off_until_reset() {
    let mut a = arm();
    let read = ArmRead::Ok(&[0.0, 0.0]);
    written(a.step(0, read, Some(&[0.125, 0.125]), Some(0)));
    assert_eq!(
        a.step(
            20 * MS,
            ArmRead::Alert,
            Some(&[0.125, 0.125]),
            Some(20 * MS)
        ),
        Command::TorqueOff
    );
    assert_eq!(a.state(), ArmMode::TorqueOff(Intervention::HardwareAlert));
    for k in 2..10 {
        let now = k * 20 * MS;
        assert_eq!(
            a.step(now, read, Some(&[0.125, 0.125]), Some(now)),
            Command::TorqueOff
        );
    }
    assert_eq!(a.interventions().get(Intervention::HardwareAlert), 1);
    a.reset_torque_off();
    let now = 300 * MS;
    let w = written(a.step(
        now,
        ArmRead::Ok(&[0.5, 0.5]),
        Some(&[0.125, 0.125]),
        Some(now),
    ));
    assert_eq!(w, vec![0.375, 0.375]);
}

#[test]
fn rate_limit_holds_exactly_in_f32() {
    // Values where from ± step rounds: large magnitudes, steps far below 1 ulp of 1.0.
    let limit = JointLimit {
        min: -1.0e6,
        max: 1.0e6,
        max_step: 0.087_266_46,
    };
    let mut checked = 0;
    for k in -20i32..=20 {
        // Magnitudes from 1e-3 to 1e6, both signs, just off round numbers.
        let from = (k as f32).signum() * 10f32.powi(k.abs() % 10 - 3) * 0.999_37;
        for target in [limit.min, limit.max, from + 0.1, from - 0.1, from + 0.08] {
            let inside = limit.clamp(target);
            let command = rate_limit(from, inside, &limit);
            assert!(
                (command - from).abs() <= limit.max_step,
                "{from} → {command}"
            );
            assert!((limit.min..=limit.max).contains(&command));
            checked += 1;
        }
    }
    assert!(checked > 10);
}

#[test]
fn aloha_limits_come_from_the_arm_description() {
    let step = 5f32.to_radians();
    let limits = aloha_limits(&ArmDescription::aloha_follower(), step, 0.1).unwrap();
    assert_eq!(limits.len(), 7);
    assert_eq!(limits[1], limit(-1.85004, 1.25663, step));
    assert_eq!(limits[6], limit(0.0, 1.0, 0.1));
    assert!(limits[..6].iter().all(|l| l.max_step == step));
    // A run's limits: the rig's step bound (5°, gripper 0.1) through its config.
    let run = crate::system::SystemConfig::default();
    assert_eq!(
        run.arm_limits(&ArmDescription::aloha_follower()).unwrap(),
        limits
    );
    assert_eq!(
        aloha_limits(&ArmDescription::aloha_follower(), 0.0, 0.1).err(),
        Some(SafetyError::BadLimit { joint: 0 })
    );
}

#[test]
fn config_defaults_and_partial_files() {
    let default = SafetyConfig::default();
    assert_eq!(
        (
            default.max_failed_reads,
            default.hold_after_ns,
            default.torque_off_after_ns
        ),
        (3, 200 * MS, 1000 * MS)
    );
    let cfg: SafetyConfig = toml::from_str("max_failed_reads = 5").unwrap();
    assert_eq!(
        cfg,
        SafetyConfig {
            max_failed_reads: 5,
            ..default
        }
    );
    assert!(toml::from_str::<SafetyConfig>("hold_after = 3").is_err());
}

#[test]
fn interventions_display_by_name() {
    let mut a = arm();
    a.step(0, ArmRead::Failed, None, None);
    assert_eq!(Intervention::RateLimited.to_string(), "rate_limited");
    let text = a.interventions().to_string();
    assert!(text.contains("no_state=1"), "{text}");
    assert!(text.contains("clamped=0"), "{text}");
    assert_eq!(a.interventions().total(), 1);
}

#[test]
fn a_resume_on_a_failed_read_starts_from_the_latest_measurement() {
    // Found by the property test: after a torque-off reset the first write may come on a
    // tick whose read failed; it must still start from the measurement, not the old write.
    let mut a = arm();
    written(a.step(0, ArmRead::Ok(&[0.0, 0.0]), Some(&[0.125, 0.125]), Some(0)));
    a.step(20 * MS, ArmRead::Alert, None, Some(20 * MS));
    a.step(40 * MS, ArmRead::Ok(&[-0.5, 0.5]), None, Some(40 * MS));
    a.reset_torque_off();
    let now = 60 * MS;
    let w = written(a.step(now, ArmRead::Failed, Some(&[0.0, 0.0]), Some(now)));
    assert_eq!(w, vec![-0.375, 0.375]);
}
