//! The world behind the robot's interfaces: its buses, its cameras, its lockstep clock and
//! its episodes, against the real MuJoCo and gym-aloha (see `support::world_python`).

mod support;

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::{Driver, DriverConfig, ServoState, SyncReadMode};
use firmware_bridge::transport::serial::SerialTransport;
use midmoe_world::client::WorldClient;
use midmoe_world::episode::{EpisodeEnd, EpisodeRecord};
use midmoe_world::server::{ClockMode, World};
use support::{config, scratch, world_python};

type Bus = Driver<SerialTransport>;

fn open_bus(path: &std::path::Path) -> Bus {
    let t = SerialTransport::open(path, 1_000_000).expect("open the world's bus");
    Driver::new(t, DriverConfig::default()).expect("driver")
}

fn read_positions(bus: &mut Bus, ids: &[u8]) -> Vec<i32> {
    let mut out: Vec<_> = ids
        .iter()
        .map(|&id| Err(firmware_bridge::driver::DriverError::Aborted { id }))
        .collect();
    bus.read_state(ids, SyncReadMode::Plain, &mut out)
        .expect("state read");
    out.into_iter()
        .map(|s: Result<ServoState, _>| s.expect("every servo answers").position_raw)
        .collect()
}

/// The arm's Goal Positions for gym-aloha's START_ARM_POSE plus `delta` rad on each joint.
fn goals(arm: &ArmDescription, delta: f64) -> Vec<(u8, i32)> {
    let start = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0];
    let mut g: Vec<(u8, i32)> = arm.joints()[..6]
        .iter()
        .zip(start)
        .map(|(j, q)| (j.id, j.goal_pulses(q + delta).expect("inside the limits")))
        .collect();
    g.push((
        9,
        arm.joints()[6].gripper_goal_pulses(0.5).expect("gripper"),
    ));
    g
}

#[test]
fn a_lockstep_world_serves_its_buses_cameras_and_episodes() {
    let Some(python) = world_python() else { return };
    let dir = scratch("lockstep");
    let world = World::start(config(python, ClockMode::Lockstep, &dir, 3)).expect("world starts");
    let arm = ArmDescription::aloha_follower();
    let ids = arm.read_ids();
    let [left, right] = [0, 1].map(|i| open_bus(&world.bus_paths()[i]));
    let mut buses = [left, right];
    let mut clock = WorldClient::connect(world.socket()).expect("clock client");
    let hello = clock.hello().expect("hello");
    assert_eq!(hello.time_ns, 0);
    assert_eq!(hello.cameras, midmoe_rig::Rig::aloha_sim().camera_names());

    // Both arms report gym-aloha's start pose, shadows as their joints.
    for bus in &mut buses {
        let at = read_positions(bus, &ids);
        let expected: Vec<i32> = goals(&arm, 0.0).iter().take(6).map(|g| g.1).collect();
        for (got, want) in at.iter().zip(&expected) {
            assert!((got - want).abs() <= 1, "start pose {at:?} vs {expected:?}");
        }
        assert_eq!(read_positions(bus, &[3, 5]), read_positions(bus, &[2, 4]));
    }
    // No time passes without the clock: the world is still at 0 after bus traffic.
    assert_eq!(clock.hello().unwrap().time_ns, 0);

    // Torque on, goals 0.1 rad away on the right arm; one second of lockstep time.
    let target = goals(&arm, 0.1);
    buses[1]
        .torque_enable(&arm.write_ids(), true)
        .expect("torque on");
    buses[0]
        .torque_enable(&arm.write_ids(), true)
        .expect("torque on");
    buses[1].sync_write_goal_positions(&target).expect("goals");
    for k in 1..=50u64 {
        let a = clock.advance(k * 20_000_000).expect("advance");
        assert_eq!(a.time_ns, k * 20_000_000);
    }
    let moved = read_positions(&mut buses[1], &ids);
    for ((id, want), got) in target.iter().take(5).zip(&moved) {
        // Within 3° of the goal after 1 s (the wrist's gains are soft; gravity pulls).
        assert!(
            (want - got).abs() < 35,
            "ID {id}: at {got}, goal {want} ({moved:?})"
        );
    }

    // Frames are the world's state at the world's time.
    let mut camera = WorldClient::connect(world.socket()).expect("camera client");
    let mut pixels = Vec::new();
    let frames = camera.frames(&mut pixels).expect("frames");
    assert_eq!(frames.time_ns, 1_000_000_000);
    assert_eq!(
        (frames.height, frames.width, frames.cameras.len()),
        (48, 64, 4)
    );
    assert_eq!(pixels.len(), 4 * 48 * 64 * 3);
    let top = &pixels[..48 * 64 * 3];
    assert!(
        top.iter().any(|&p| p != top[0]),
        "the top camera sees a scene"
    );
    // A client that disconnects and comes back is served again.
    drop(camera);
    let mut camera = WorldClient::connect(world.socket()).expect("reconnect");
    let again = camera.frames(&mut pixels).expect("frames after reconnect");
    assert_eq!(again.seq, frames.seq + 1);
    assert!(
        camera.advance(0).is_ok(),
        "an advance into the past is a no-op"
    );

    // A bus client that vanishes mid-episode leaves the world running.
    drop(buses);
    assert!(clock.advance(1_100_000_000).is_ok());
    let ended = clock.end_episode().expect("end the episode");
    assert_eq!((ended.episodes_done, ended.seed), (1, 4));
    let summary = world.stop().expect("clean stop");
    assert_eq!(summary.episodes.len(), 2, "{summary:?}");
    let first = &summary.episodes[0];
    assert_eq!(
        (first.seed, first.end, first.success),
        (3, EpisodeEnd::SafetyStop, false)
    );
    let record: EpisodeRecord = serde_json::from_slice(
        &std::fs::read(first.record.as_ref().expect("record written")).unwrap(),
    )
    .unwrap();
    assert_eq!(record.commanded.len(), 55);
    assert_eq!(record.measured.len(), 55);
    assert_eq!(record.versions.mujoco, "3.8.1");
    assert!(record.initial_objects.contains_key("box"));
    // The commanded right waist is the goal's angle; the left arm held its start.
    assert!(
        (record.commanded[54][7] - 0.1).abs() < 2e-3,
        "{:?}",
        record.commanded[54]
    );
    assert!((record.commanded[54][0]).abs() < 2e-3);
    assert!(!dir.join("world.sock").exists(), "the socket is removed");
}

/// One lockstep episode driven through the right arm's bus: a fixed goal sequence, 2 s.
fn scripted_bus_episode(python: std::path::PathBuf, name: &str) -> EpisodeRecord {
    let dir = scratch(name);
    let mut cfg = config(python, ClockMode::Lockstep, &dir, 7);
    cfg.episodes = Some(1);
    let world = World::start(cfg).expect("world starts");
    let arm = ArmDescription::aloha_follower();
    let mut bus = open_bus(&world.bus_paths()[1]);
    let mut clock = WorldClient::connect(world.socket()).expect("clock");
    bus.torque_enable(&arm.write_ids(), true)
        .expect("torque on");
    for k in 1..=100u64 {
        let delta = 0.3 * (k as f64 * 0.05).sin();
        bus.sync_write_goal_positions(&goals(&arm, delta))
            .expect("goals");
        clock.advance(k * 20_000_000).expect("advance");
    }
    clock.end_episode().expect("end");
    let summary = world.stop().expect("stop");
    let path = summary.episodes[0].record.clone().expect("record");
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn a_lockstep_episode_replayed_with_the_same_seeds_is_identical_to_the_bit() {
    let Some(python) = world_python() else { return };
    let a = scripted_bus_episode(python.clone(), "replay-a");
    let b = scripted_bus_episode(python, "replay-b");
    assert_eq!(a.measured.len(), 100);
    let bits = |r: &EpisodeRecord| -> Vec<u64> {
        r.measured
            .iter()
            .chain(&r.commanded)
            .flatten()
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(
        bits(&a),
        bits(&b),
        "same seeds, same commands: same trajectory"
    );
    // And the commands moved the arm (the test is not comparing two idle arms).
    let waist: Vec<f64> = a.measured.iter().map(|m| m[7]).collect();
    let span = waist.iter().cloned().fold(f64::MIN, f64::max)
        - waist.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span > 0.3, "the right waist moved {span} rad");
}

#[test]
fn the_world_refuses_what_it_cannot_serve_by_name() {
    let dir = scratch("refusals");
    let missing = dir.join("no-such-python");
    let e = World::start(config(missing.clone(), ClockMode::Lockstep, &dir, 0)).unwrap_err();
    assert!(e.to_string().contains("no-such-python"), "{e}");
    let mut cfg = config(missing, ClockMode::Lockstep, &dir, 0);
    cfg.records = Some(dir.join("absent"));
    let e = World::start(cfg).unwrap_err();
    assert!(e.to_string().contains("absent"), "{e}");
    let Some(python) = world_python() else { return };
    // Something that is not a stale socket is never replaced.
    std::fs::write(dir.join("world.sock"), b"not a socket").unwrap();
    let e = World::start(config(python, ClockMode::Lockstep, &dir, 0)).unwrap_err();
    assert!(e.to_string().contains("world.sock"), "{e}");
    assert_eq!(
        std::fs::read(dir.join("world.sock")).unwrap(),
        b"not a socket"
    );
}

#[test]
fn a_real_time_world_advances_on_its_own_and_refuses_the_clock_channel() {
    let Some(python) = world_python() else { return };
    let dir = scratch("realtime");
    let world = World::start(config(python, ClockMode::RealTime, &dir, 0)).expect("world");
    let mut c = WorldClient::connect(world.socket()).expect("client");
    std::thread::sleep(std::time::Duration::from_millis(300));
    let t = c.hello().unwrap().time_ns;
    assert!(t >= 100_000_000, "real time moved the world to {t} ns");
    let e = c.advance(t + 1).unwrap_err();
    assert!(e.to_string().contains("real time"), "{e}");
    // Frames come from the render-only child, mirroring the stepping one's state.
    let mut pixels = Vec::new();
    let a = c.frames(&mut pixels).expect("frames");
    let top = &pixels[..48 * 64 * 3];
    assert!(
        top.iter().any(|&p| p != top[0]),
        "the top camera sees a scene"
    );
    let b = c.frames(&mut pixels).expect("frames");
    assert_eq!(b.seq, a.seq + 1);
    assert!(
        b.time_ns >= a.time_ns && a.time_ns >= t,
        "{} then {}",
        a.time_ns,
        b.time_ns
    );
    let summary = world.stop().unwrap();
    assert_eq!(summary.episodes[0].end, EpisodeEnd::Stopped);
}

fn sdk_python() -> Option<String> {
    let python = std::env::var("MIDMOE_SDK_PYTHON").unwrap_or_else(|_| "python3".to_owned());
    let ok = std::process::Command::new(&python)
        .args(["-c", "import dynamixel_sdk"])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some(python);
    }
    assert!(
        std::env::var_os("MIDMOE_REQUIRE_SDK").is_none(),
        "MIDMOE_REQUIRE_SDK is set but no Python with dynamixel_sdk was found"
    );
    eprintln!("SKIPPED: no Python with dynamixel_sdk (set MIDMOE_SDK_PYTHON)");
    None
}

#[test]
fn the_dynamixel_sdk_drives_the_worlds_buses_as_it_drives_servo_sim() {
    let Some(python) = world_python() else { return };
    let Some(sdk) = sdk_python() else { return };
    let dir = scratch("sdk");
    let world = World::start(config(python, ClockMode::RealTime, &dir, 0)).expect("world");
    let arm = ArmDescription::aloha_follower();
    let goals: Vec<String> = goals(&arm, 0.15)
        .iter()
        .map(|(id, p)| format!("{id}:{p}"))
        .collect();
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/sdk/world_sdk_client.py");
    let out = std::process::Command::new(&sdk)
        .arg(&script)
        .arg(&world.bus_paths()[1])
        .arg(goals.join(","))
        .output()
        .expect("the SDK client runs");
    let text = String::from_utf8_lossy(&out.stdout);
    let summary = world.stop().expect("stop");
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("all checks passed"), "{text}");
    // The world ran on its own while the SDK waited (loosely: a loaded machine slips steps).
    assert!(summary.sim_s > 0.5, "{summary:?}");
}

#[test]
fn bus_faults_work_on_the_worlds_buses_as_on_servo_sim() {
    let Some(python) = world_python() else { return };
    let dir = scratch("faults");
    let world = World::start(config(python, ClockMode::Lockstep, &dir, 0)).expect("world");
    let controls = world.bus_controls();
    let mut bus = open_bus(&world.bus_paths()[0]);
    assert!(bus.ping(1).is_ok());
    controls[0].set_silent(true);
    assert!(bus.ping(1).is_err(), "a silent bus does not answer");
    controls[0].set_silent(false);
    let all = firmware_bridge::sim::FaultRates {
        drop: 1.0,
        ..firmware_bridge::sim::FaultRates::NONE
    };
    controls[0].set_fault_rates(all).unwrap();
    assert!(bus.ping(1).is_err(), "every reply dropped");
    controls[0]
        .set_fault_rates(firmware_bridge::sim::FaultRates::NONE)
        .unwrap();
    assert!(bus.ping(1).is_ok(), "the bus answers again");
    // The other arm's bus never saw any of it.
    assert!(open_bus(&world.bus_paths()[1]).ping(1).is_ok());
    world.stop().unwrap();
}
