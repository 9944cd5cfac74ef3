//! Hardware-in-the-loop: the host driver against the simulated servo bus over a real
//! pseudo-terminal, opened with the serial transport exactly as a U2D2 would be.
//!
//! The drivers have no retries (`retries: 0`), so that every injected fault shows. Outside
//! the fault loop nothing is injected, and a reply that misses its deadline there is the
//! machine's load, not the bus: [`answered`] repeats such a transaction, as the runtime's
//! bring-up does (`BRING_UP_ATTEMPTS` in `runtime/src/launch/arms.rs`), but only on a
//! timeout the driver counted, and until a deadline only a hang reaches.

use std::time::{Duration, Instant};

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::control_table as ct;
use firmware_bridge::driver::{Driver, DriverConfig, DriverError, ServoState, SyncReadMode};
use firmware_bridge::protocol::StatusErrorKind;
use firmware_bridge::sim::{FaultRates, HardwareFault, PtySim, SimConfig, serve_pty};
use firmware_bridge::transport::serial::SerialTransport;
use runtime::clock::{Clock, MonotonicClock};
use runtime::ticker::{OverrunPolicy, Ticker};

type Bus = Driver<SerialTransport>;

/// How long a transaction may go on timing out before it is a hang.
const HANG: Duration = Duration::from_secs(120);

/// `f`'s result, repeated while it fails on a timeout the driver counted (on a fault-free
/// bus, a reply the loaded machine did not deliver in time), for at most [`HANG`]. Any
/// other error, or a timeout the driver did not count, fails the test.
fn answered<R>(
    driver: &mut Bus,
    what: &str,
    mut f: impl FnMut(&mut Bus) -> Result<R, DriverError>,
) -> R {
    let deadline = Instant::now() + HANG;
    loop {
        let timeouts = driver.stats().timeouts;
        match f(driver) {
            Ok(r) => return r,
            Err(DriverError::Timeout { .. })
                if driver.stats().timeouts > timeouts && Instant::now() < deadline => {}
            Err(e) => panic!("{what}: {e:?}"),
        }
    }
}

/// A group read into `states`, repeated while a servo's result is a timeout the driver
/// counted (see [`answered`]); the other results are left for the caller to check.
fn read_answered(driver: &mut Bus, ids: &[u8], states: &mut [Result<ServoState, DriverError>]) {
    let deadline = Instant::now() + HANG;
    loop {
        let timeouts = driver.stats().timeouts;
        answered(driver, "link up", |d| {
            d.read_state(ids, SyncReadMode::Fast, states)
        });
        let timed_out = states
            .iter()
            .any(|s| matches!(s, Err(DriverError::Timeout { .. })));
        if !(timed_out && driver.stats().timeouts > timeouts && Instant::now() < deadline) {
            return;
        }
    }
}

fn aloha_on_pty() -> (ArmDescription, PtySim, Bus) {
    let arm = ArmDescription::aloha_follower();
    let mut config = SimConfig::from_arm(&arm);
    config.return_delay = Some(0);
    config.seed = 7;
    let sim = serve_pty(config, None).expect("simulator on a pty");
    let transport = SerialTransport::open(sim.client_path(), arm.baud_rate()).expect("open pty");
    let driver = Driver::new(
        transport,
        DriverConfig {
            retries: 0,
            // Wider than the 3 ms default: CI shares two cores between the simulator, the
            // driver and other tests, and this test is about injected faults, not load.
            host_latency: Duration::from_millis(8),
            ..DriverConfig::default()
        },
    )
    .expect("driver");
    (arm, sim, driver)
}

/// 500 sync-write + fast-sync-read cycles at 50 Hz with 2% dropped and 1% corrupted replies:
/// every failure is an error for that cycle, no position is ever made up, and a fault costs
/// only its own cycle. Judged by what each cycle met, not by how many cycles failed in a
/// row: on a loaded machine a reply can also miss its deadline, and the driver counts that.
#[test]
fn fifty_hz_cycles_with_faults_never_fabricate_positions() {
    let (arm, sim, mut driver) = aloha_on_pty();
    let ids = arm.read_ids();
    let n = ids.len();
    for &id in &arm.all_ids() {
        answered(&mut driver, "ping before faults are switched on", |d| {
            d.ping(id)
        });
    }
    answered(&mut driver, "torque on", |d| {
        d.torque_enable(&arm.write_ids(), true)
    });
    // Faults from here on: the setup above is not what this test is about.
    sim.control()
        .set_fault_rates(FaultRates {
            drop: 0.02,
            corrupt: 0.01,
            ..FaultRates::NONE
        })
        .unwrap();
    let before = sim.stats();

    let clock = MonotonicClock;
    let mut ticker = Ticker::new(clock.now_ns(), 20_000_000, OverrunPolicy::SkipMissed);
    let mut states: Vec<Result<ServoState, DriverError>> = (0..n)
        .map(|_| Err(DriverError::Aborted { id: 0 }))
        .collect();
    let (mut failed_cycles, mut timed_out_cycles, mut checked) = (0u32, 0u32, 0u32);
    for k in 0..500u32 {
        ticker.wait(&clock);
        // A slow back-and-forth of every primary joint around its centre, inside its limits.
        let s = (f64::from(k) * 0.02 * std::f64::consts::TAU / 4.0).sin() * 0.05;
        let goals: Vec<(u8, i32)> = arm
            .joints()
            .iter()
            .map(|j| {
                let pulses = match j.gripper {
                    Some(_) => j.gripper_goal_pulses(0.5 + s),
                    None => j.goal_pulses(0.5 * (j.min_radians + j.max_radians) + s),
                };
                (j.id, pulses.expect("goal inside the limits"))
            })
            .collect();
        let (sim_before, timeouts_before) = (sim.stats(), driver.stats().timeouts);
        driver
            .sync_write_goal_positions(&goals)
            .expect("sync write");
        driver
            .read_state(&ids, SyncReadMode::Fast, &mut states)
            .expect("link up");
        let sim_after = sim.stats();
        let injected_here =
            (sim_after.dropped - sim_before.dropped) + (sim_after.corrupted - sim_before.corrupted);
        let timed_out = driver.stats().timeouts > timeouts_before;

        let errors = states.iter().filter(|r| r.is_err()).count();
        if errors > 0 {
            // A fast reply is one packet: damage fails every servo of the cycle.
            assert_eq!(
                errors, n,
                "cycle {k}: a fast-read failure must fail every servo"
            );
            // Recovery: a failed cycle met a fault of its own — a reply the simulator
            // dropped or damaged, or one that missed its deadline — never only the
            // aftermath of an earlier cycle's fault.
            assert!(
                injected_here > 0 || timed_out,
                "cycle {k} failed with no fault and no timeout of its own: {:?}",
                states[0]
            );
            failed_cycles += 1;
            timed_out_cycles += u32::from(timed_out);
            continue;
        }
        for (state, &id) in states.iter().zip(&ids) {
            let state = state.as_ref().unwrap();
            assert_eq!(state.id, id);
            // The value must be the servo's own: compare with the simulator's ground truth.
            let truth = sim
                .control()
                .with_servo(id, |s| s.present_position())
                .unwrap();
            assert!(
                (state.position_raw - truth).abs() <= 100,
                "cycle {k}: servo {id} read {} but is at {truth}",
                state.position_raw
            );
            checked += 1;
        }
    }
    let stats = sim.stats();
    let injected = (stats.dropped - before.dropped) + (stats.corrupted - before.corrupted);
    eprintln!(
        "{failed_cycles} failed cycles of 500 ({timed_out_cycles} timed out), {injected} injected faults, {checked} readings checked"
    );
    assert!(
        injected > 0,
        "the fault injector never fired: the test would prove nothing"
    );
    // Every injected fault surfaced as a failed cycle (a busy machine may add timeouts).
    assert!(
        failed_cycles as u64 >= injected,
        "{failed_cycles} failed cycles < {injected} faults"
    );
    // Every cycle either failed (above) or had each of its readings checked.
    assert_eq!(checked, (500 - failed_cycles) * n as u32);
    assert!(checked > 0, "no cycle succeeded");
}

#[test]
fn eeprom_write_with_torque_on_is_refused() {
    let (_arm, _sim, mut driver) = aloha_on_pty();
    answered(&mut driver, "torque on", |d| {
        d.write(1, ct::TORQUE_ENABLE.address, &[1])
    });
    // A refusal is the result here: only a counted timeout is repeated.
    let err = answered(&mut driver, "EEPROM write with torque on", |d| {
        match d.write(1, ct::RETURN_DELAY_TIME.address, &[10]) {
            Ok(_) => panic!("EEPROM write with torque on went through"),
            Err(DriverError::Timeout { id }) => Err(DriverError::Timeout { id }),
            Err(refused) => Ok(refused),
        }
    });
    assert!(
        matches!(
            err,
            DriverError::Status {
                id: 1,
                error: StatusErrorKind::Access,
                ..
            }
        ),
        "{err:?}"
    );
    // With torque off the same write goes through.
    answered(&mut driver, "torque off", |d| {
        d.write(1, ct::TORQUE_ENABLE.address, &[0])
    });
    answered(&mut driver, "EEPROM write", |d| {
        d.write(1, ct::RETURN_DELAY_TIME.address, &[0])
    });
    let delay = answered(&mut driver, "read back", |d| {
        d.read_u8(1, ct::RETURN_DELAY_TIME.address)
    });
    assert_eq!(delay, 0);
}

#[test]
fn hardware_error_raises_the_alert_and_is_decoded() {
    let (arm, sim, mut driver) = aloha_on_pty();
    let ids = arm.read_ids();
    answered(&mut driver, "torque on", |d| {
        d.torque_enable(&arm.write_ids(), true)
    });
    sim.control()
        .inject_hardware_error(4, HardwareFault::Overload)
        .unwrap();
    // Raised in the simulator's state at once: the next reply carries the alert.

    let mut states: Vec<Result<ServoState, DriverError>> = ids
        .iter()
        .map(|&id| Err(DriverError::Aborted { id }))
        .collect();
    read_answered(&mut driver, &ids, &mut states);
    for (state, &id) in states.iter().zip(&ids) {
        let state = state
            .as_ref()
            .expect("values are still valid under an alert");
        assert_eq!(state.alert, id == 4, "servo {id}");
    }
    let status = answered(&mut driver, "hardware error status", |d| {
        d.hardware_error_status(4)
    });
    assert!(status.overload() && !status.overheating(), "{status}");
    // The alert is the result here: only a counted timeout is repeated.
    let alert = answered(&mut driver, "check hardware error", |d| {
        match d.check_hardware_error(4) {
            Err(DriverError::Timeout { id }) => Err(DriverError::Timeout { id }),
            other => Ok(other),
        }
    });
    assert!(
        matches!(alert, Err(DriverError::HardwareAlert { id: 4, .. })),
        "{alert:?}"
    );
    // The servo dropped torque, as a real one does on overload (Shutdown register default).
    let torque = answered(&mut driver, "torque enable", |d| {
        d.read_u8(4, ct::TORQUE_ENABLE.address)
    });
    assert_eq!(torque, 0);
    // Reboot clears it. The simulator resets the servo as it answers the reboot, before it
    // serves the next request (a reboot repeated after a lost reply is another reset).
    answered(&mut driver, "reboot", |d| d.reboot(4));
    let status = answered(&mut driver, "hardware error status", |d| {
        d.hardware_error_status(4)
    });
    assert_eq!(status.0, 0, "{status}");
}

/// The bus disappearing mid-run (adapter unplugged; here the pty goes away) ends the loop
/// with a link error naming it — no hang, no made-up readings.
#[test]
fn a_bus_that_disappears_mid_run_ends_the_loop_with_a_link_error() {
    use runtime::bus_cycle::{BusCycleConfig, BusCycleError, run_bus_cycles};
    use std::sync::mpsc::TryRecvError;
    let deadline = Instant::now() + HANG;
    // A bring-up whose ping or first read timed out is tried again on a fresh simulator, as
    // the runtime's start-up does: the loop is what this test is about.
    let (sim, done_rx, cycler) = 'bring_up: loop {
        let (arm, sim, driver) = aloha_on_pty();
        let bring_up_and_more = 2 * arm.all_ids().len() as u64 + 20;
        let before = sim.stats().requests;
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let cycler = std::thread::spawn(move || {
            // An hour of cycles: ending at all means the link error ended it.
            let cfg = BusCycleConfig {
                cycles: 50 * 3600,
                ..BusCycleConfig::default()
            };
            let _ = done_tx.send(run_bus_cycles(driver, &arm, &MonotonicClock, &cfg));
        });
        // Mid-run: the bus goes away once the loop's cycles (past its bring-up) reach it.
        while sim.stats().requests < before + bring_up_and_more {
            assert!(Instant::now() < deadline, "the loop never reached the bus");
            match done_rx.try_recv() {
                Err(TryRecvError::Empty) => std::thread::sleep(Duration::from_millis(10)),
                Ok(Err(BusCycleError::Setup(e))) if e.is_retryable() => {
                    eprintln!("bring-up again: {e}");
                    cycler.join().unwrap();
                    sim.stop().expect("simulator stops");
                    continue 'bring_up;
                }
                other => panic!("the loop ended before its bus went away: {other:?}"),
            }
        }
        break (sim, done_rx, cycler);
    };
    sim.stop().expect("simulator stops");
    // Only a hang fails this bound.
    let result = done_rx
        .recv_timeout(HANG)
        .expect("the loop did not end 2 min after its bus disappeared");
    cycler.join().unwrap();
    assert!(matches!(result, Err(BusCycleError::Link(_))), "{result:?}");
}
