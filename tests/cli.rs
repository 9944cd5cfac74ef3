//! The `midmoe` binary on bad input: a clear error naming what is wrong, a failure exit
//! code, never a panic. And `midmoe run` checked at the wire, against simulated arms this
//! test process serves on pseudo-terminals: the goals that reach them, and torque at the
//! end of a run stopped by Ctrl-C.
//!
//! The runs here go side by side (libtest's threads) and say `--no-realtime`: one run's
//! SCHED_FIFO control, bus and simulator threads starve another's lavapipe workers. Four
//! `midmoe run --backend wgpu` side by side on 2 cores made 0, 0, 7, 190 chunks in 8 s with
//! SCHED_FIFO (experts 0–41 runs) and 53–81 chunks without (experts 39–40 runs, their full
//! 5 Hz), so the wgpu run below once made no chunk in CI.

use std::process::Command;

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::{Driver, DriverConfig};
use firmware_bridge::sim::{PtySim, SimConfig, serve_pty};
use firmware_bridge::transport::serial::SerialTransport;

mod support;
use support::{assert_clean_failure, midmoe, stderr};
#[path = "support/wire.rs"]
mod wire;

fn temp_file(name: &str, contents: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path
}

#[test]
fn malformed_arm_toml_names_the_line() {
    let path = temp_file("bad.toml", "name = \"x\"\nbaud_rate = [\n");
    let out = midmoe(&[
        "bus-cycle",
        "--seconds",
        "0.1",
        "--arm",
        path.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "line");
}

#[test]
fn unknown_servo_model_is_named() {
    let good = firmware_bridge::arm::ArmDescription::aloha_follower()
        .to_toml_string()
        .unwrap();
    let bad = good.replacen("XM540-W270", "XM999-W000", 1);
    assert_ne!(good, bad, "the default arm names XM540-W270");
    let path = temp_file("unknown_model.toml", &bad);
    let out = midmoe(&[
        "servo-sim",
        "--duration-s",
        "0",
        "--arm",
        path.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "XM999-W000");
}

#[test]
fn missing_device_path_is_named() {
    let out = midmoe(&["scan", "--port", "/dev/midmoe-no-such-device"]);
    assert_clean_failure(&out, "/dev/midmoe-no-such-device");
}

#[test]
fn out_of_range_options_are_refused() {
    assert_clean_failure(
        &midmoe(&["servo-sim", "--return-delay-us", "3"]),
        "return-delay",
    );
    assert_clean_failure(&midmoe(&["servo-sim", "--drop-rate", "1.5"]), "1.5");
    assert_clean_failure(&midmoe(&["bus-cycle", "--seconds=-1"]), "--seconds");
    assert_clean_failure(
        &midmoe(&["bus-cycle", "--seconds", "1", "--rate-hz", "0"]),
        "rate",
    );
}

#[test]
fn servo_sim_prints_its_device_and_stops() {
    let out = midmoe(&["servo-sim", "--duration-s", "0.2"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let path = String::from_utf8_lossy(&out.stdout);
    assert!(path.trim().starts_with("/dev/pts/"), "{path}");
}

#[test]
fn bus_cycle_drives_the_simulated_arm() {
    let out = midmoe(&["bus-cycle", "--seconds", "1"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", stderr(&out));
    assert!(text.contains("cycles: 50"), "{text}");
    assert!(text.contains("bus cycle (write+read)"), "{text}");
}

/// Two simulated ALOHA follower arms served on pseudo-terminals by this test process, for
/// a `midmoe run --bus serial:…` in another: what reaches them is recorded, so the test
/// sees the wire from the servos' side.
struct ServedArms {
    arm: ArmDescription,
    sims: Vec<PtySim>,
    /// Per arm: the Goal Position sync writes recorded so far, and what was wrong with them.
    goal_writes: Vec<u64>,
    violations: Vec<String>,
}

impl ServedArms {
    fn new() -> Self {
        let arm = ArmDescription::aloha_follower();
        let sims = (0..2)
            .map(|_| {
                let mut config = SimConfig::from_arm(&arm);
                config.return_delay = Some(0);
                let sim = serve_pty(config, None).expect("a simulated arm on a pty");
                // As `midmoe run` does for its own: the stand-in for hardware answers on
                // time where permitted (the run copes with late replies where not).
                let _ = sim.set_realtime(78);
                sim.control().record_requests(true);
                sim
            })
            .collect();
        Self {
            arm,
            sims,
            goal_writes: vec![0; 2],
            violations: Vec::new(),
        }
    }

    /// `midmoe run` on these arms, untrained weights allowed, for `duration` seconds.
    fn run_command(&self, duration: &str, extra: &[&str]) -> Command {
        self.run_command_on(self.sims.len(), duration, extra)
    }

    /// [`run_command`](Self::run_command) on the first `buses` arms only.
    fn run_command_on(&self, buses: usize, duration: &str, extra: &[&str]) -> Command {
        let mut command = Command::new(env!("CARGO_BIN_EXE_midmoe"));
        command.args([
            "run",
            "--no-realtime",
            "--model",
            "tiny",
            "--camera-size",
            "48x64",
            "--duration",
            duration,
            "--allow-untrained",
        ]);
        for sim in &self.sims[..buses] {
            command
                .arg("--bus")
                .arg(format!("serial:{}", sim.client_path().display()));
        }
        command.args(extra);
        command
    }

    /// Takes what reached the arms since the last call: counts the goal writes and checks
    /// every goal against the joint limits.
    fn drain(&mut self) {
        for (a, sim) in self.sims.iter().enumerate() {
            for request in sim.control().take_requests() {
                let violations = &mut self.violations;
                let goal_write =
                    wire::each_goal(request.instruction, &request.params, |id, pulses| {
                        if let Some(v) = wire::limit_violation(&self.arm, id, pulses) {
                            violations.push(format!("arm {a}: {v}"));
                        }
                    });
                if goal_write {
                    self.goal_writes[a] += 1;
                }
            }
        }
    }

    /// Waits until each simulator has served everything the run sent it: a ping of our
    /// own is answered only after every request before it (a simulator serves in order).
    fn settle(&self) {
        for sim in &self.sims {
            let transport = SerialTransport::open(sim.client_path(), self.arm.baud_rate())
                .expect("the pty opens after the run");
            let mut driver = Driver::new(transport, DriverConfig::default()).expect("driver");
            // Replies to the run's last requests may still arrive first and fail a ping.
            let answered = (0..50).any(|_| driver.ping(1).is_ok());
            assert!(answered, "the simulated arm stopped answering");
        }
    }

    /// Waits until the run moves the arms: the control loop's goals reach both and every
    /// servo holds torque. The deadline only bounds a broken run; a healthy one gets there
    /// in seconds.
    fn wait_until_moving(&mut self) {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
        loop {
            self.drain();
            let torque_on = self.torque().iter().flatten().all(|(_, on)| *on);
            if torque_on && self.goal_writes.iter().all(|w| *w >= 2) {
                return;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "the run never moved the arms: {:?} goal writes, torque {:?}",
                self.goal_writes,
                self.torque()
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    }

    /// Runs `command`, sends it Ctrl-C once it moves the arms, and returns its output; a
    /// run still going 5 min after Ctrl-C ignored it (a hang, not a slow machine).
    fn interrupt_once_moving(&mut self, mut command: Command) -> std::process::Output {
        let child = command
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let pid = child.id();
        let running = Running(Some(child));
        self.wait_until_moving();
        // SAFETY: signalling our own child by its pid.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGINT) };
        running.wait(
            std::time::Duration::from_secs(300),
            "midmoe run still running 5 min after Ctrl-C",
        )
    }

    /// Torque Enable of every servo of every arm, as the simulators hold it.
    fn torque(&self) -> Vec<Vec<(u8, bool)>> {
        self.sims
            .iter()
            .map(|sim| {
                sim.control().with_bus(|bus| {
                    bus.servos()
                        .iter()
                        .map(|s| (s.id(), s.torque_enabled()))
                        .collect()
                })
            })
            .collect()
    }
}

impl ServedArms {
    /// Every Torque Enable write that reached the arms since the last call, per arm:
    /// `(servo id, on)` in order.
    fn torque_writes(&self) -> Vec<Vec<(u8, bool)>> {
        self.sims
            .iter()
            .map(|sim| {
                let mut writes = Vec::new();
                for request in sim.control().take_requests() {
                    wire::each_torque_enable(request.instruction, &request.params, |id, on| {
                        writes.push((id, on))
                    });
                }
                writes
            })
            .collect()
    }
}

/// A run its configuration refuses is refused before any arm is torqued: a 14-joint model
/// on one arm, a gripper step bound that is not a number, a safety layer that would stop
/// at zero failed reads. Each exits with an error naming the problem, and no Torque Enable
/// = 1 ever reaches a servo (decoded at the wire).
#[test]
fn a_refused_configuration_never_torques_an_arm() {
    let cases: [(&str, usize, &str); 3] = [
        ("", 1, "the model's actions have 14 values"),
        ("[run]\ngripper_max_step = nan\n", 2, "arm left"),
        ("[run.safety]\nmax_failed_reads = 0\n", 2, "arm left"),
    ];
    for (config, buses, needle) in cases {
        let arms = ServedArms::new();
        let path = temp_file("refused.toml", config);
        let mut command = arms.run_command_on(buses, "2", &["--config", path.to_str().unwrap()]);
        let out = command.output().unwrap();
        assert_clean_failure(&out, needle);
        arms.settle();
        let writes = arms.torque_writes();
        assert!(
            writes.iter().flatten().all(|(_, on)| !on),
            "{config:?}: torque went on before the run was refused: {writes:?}"
        );
        assert!(
            arms.torque().iter().flatten().all(|(_, on)| !on),
            "{config:?}: a servo holds torque after the refusal: {:?}",
            arms.torque()
        );
    }
}

/// A child process that is killed if the test fails before it ends.
struct Running(Option<std::process::Child>);

impl Running {
    /// Its output once it has exited; fails the test if it is still running after
    /// `bound` (a hang, not a slow machine: `bound` is minutes).
    fn wait(mut self, bound: std::time::Duration, what: &str) -> std::process::Output {
        let deadline = std::time::Instant::now() + bound;
        let child = self.0.as_mut().unwrap();
        while child.try_wait().unwrap().is_none() {
            assert!(std::time::Instant::now() < deadline, "{what}");
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        self.0.take().unwrap().wait_with_output().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(child) = &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// `midmoe run` on real serial ports (ptys the test serves): goals reach both arms and
/// every one is within the joint limits, checked at the wire.
#[test]
fn run_drives_the_simulated_arm() {
    let mut arms = ServedArms::new();
    let report = std::env::temp_dir().join(format!("midmoe-run-wire-{}.json", std::process::id()));
    let out = arms
        .run_command("8", &["--report", report.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", stderr(&out));
    assert!(text.contains("2 arms"), "{text}");
    arms.settle();
    arms.drain();
    let r = report_of(&report);
    assert_eq!(r["ticks"], 400, "{r}");
    for (a, writes) in arms.goal_writes.iter().enumerate() {
        // The first is bring-up's (the arm's own position, before torque on): more means
        // the control loop commanded the arm.
        assert!(
            *writes >= 2,
            "arm {a}: {writes} goal writes reached it; {r}"
        );
    }
    assert!(arms.violations.is_empty(), "{:?}", arms.violations);
}

/// Ctrl-C with the arms moving: Torque Enable 0 reaches every servo of both arms (shadows
/// included) and the run exits successfully; with `--keep-torque` torque stays on.
fn sigint_while_moving(keep_torque: bool) {
    let mut arms = ServedArms::new();
    let extra: &[&str] = if keep_torque { &["--keep-torque"] } else { &[] };
    // The run is 10 min long: still running 5 min after Ctrl-C, it ignored it.
    let out = arms.interrupt_once_moving(arms.run_command("600", extra));
    assert!(out.status.success(), "{}", stderr(&out));
    arms.settle();
    arms.drain();
    assert!(arms.violations.is_empty(), "{:?}", arms.violations);
    let torque = arms.torque();
    assert_eq!(torque.len(), 2);
    for (a, servos) in torque.iter().enumerate() {
        assert_eq!(servos.len(), 9, "arm {a}: {servos:?}");
        assert!(
            servos.iter().all(|(_, on)| *on == keep_torque),
            "arm {a}: torque after Ctrl-C (keep_torque {keep_torque}): {servos:?}"
        );
    }
}

#[test]
fn sigint_turns_torque_off_on_every_servo() {
    sigint_while_moving(false);
}

#[test]
fn sigint_with_keep_torque_leaves_torque_on() {
    sigint_while_moving(true);
}

/// Real arms (`serial:`, `can:`) without `--weights` are refused at start, before any
/// device is opened, unless untrained weights are allowed (flag or config file).
#[test]
fn run_refuses_untrained_weights_on_real_arms() {
    let missing = "/dev/midmoe-no-such-device";
    for bus in [
        format!("serial:{missing}"),
        "can:midmoe-no-such-can".to_owned(),
    ] {
        let out = midmoe(&["run", "--model", "tiny", "--bus", "sim", "--bus", &bus]);
        assert_clean_failure(&out, "--allow-untrained");
        let err = stderr(&out);
        assert!(err.contains("--weights"), "{err}");
        // Refused before opening: the device is not reported missing.
        assert!(!err.contains("midmoe-no-such"), "{err}");
    }
    let serial = format!("serial:{missing}");
    let allowing = temp_file("allow_untrained.toml", "allow_untrained = true\n");
    let weights = golden("weights.safetensors");
    for allowed in [
        &["--allow-untrained"][..],
        &["--config", allowing.to_str().unwrap()][..],
        &["--weights", weights.to_str().unwrap()][..],
    ] {
        let mut args = vec![
            "run",
            "--model",
            "tiny",
            "--camera-size",
            "48x64",
            "--bus",
            &serial,
            "--bus",
            &serial,
        ];
        args.extend_from_slice(allowed);
        // Allowed: the run goes on to open the device, and names it missing.
        assert_clean_failure(&midmoe(&args), missing);
    }
}

#[test]
fn schedule_json_matches_diffusers_for_tiny() {
    let out = midmoe(&["schedule", "--model", "tiny", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let got: Vec<i64> = report["timesteps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    // Produced by diffusers' DDIMScheduler (scripts/golden/make_goldens.py).
    let golden = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models/tests/golden/tiny/ddim_timesteps.npy");
    let want = models::npy::NpyArray::read(&golden)
        .unwrap()
        .to_i64()
        .unwrap();
    assert_eq!(got, want);
}

#[test]
fn schedule_refuses_more_inference_than_train_steps() {
    let out = midmoe(&[
        "schedule",
        "--model",
        "tiny",
        "--train-steps",
        "10",
        "--inference-steps",
        "20",
    ]);
    assert_clean_failure(&out, "20");
}

fn golden(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models/tests/golden/tiny")
        .join(name)
}

fn read_f32(path: &std::path::Path) -> Vec<f32> {
    models::npy::NpyArray::read(path).unwrap().to_f32().unwrap()
}

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    let err = got
        .iter()
        .zip(want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err / scale <= 1e-4,
        "{what}: max error {err} at scale {scale}"
    );
}

/// `midmoe forward` checks a PyTorch-written checkpoint in three lines: here the committed
/// tiny checkpoint and the reference's own inputs and outputs.
#[test]
fn forward_matches_the_pytorch_reference() {
    let dir = std::env::temp_dir().join(format!("midmoe-forward-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = golden("weights.safetensors");
    let w = weights.to_str().unwrap();

    let outs: Vec<_> = ["feature", "pooled", "head", "embed"]
        .iter()
        .map(|n| dir.join(format!("{n}.npy")))
        .collect();
    let input = golden("cam0_preprocessed.npy");
    let mut args = vec![
        "forward",
        "--model",
        "tiny",
        "--weights",
        w,
        "--module",
        "expert0",
        "--input",
        input.to_str().unwrap(),
    ];
    for o in &outs {
        args.extend(["--output", o.to_str().unwrap()]);
    }
    let out = midmoe(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    let names: Vec<String> = stderr(&out)
        .lines()
        .filter_map(|l| l.split(' ').next().map(str::to_owned))
        .collect();
    for (name, path) in names.iter().zip(&outs) {
        let want = golden(&format!("expert0_{name}.npy"));
        if want.exists() {
            assert_close(&read_f32(path), &read_f32(&want), name);
        }
    }
    assert!(names.iter().any(|n| n == "head"), "{names:?}");

    let actions = dir.join("actions.npy");
    let frames: Vec<_> = (0..4)
        .map(|i| golden(&format!("input_camera{i}.npy")))
        .collect();
    let mut args = vec![
        "forward",
        "--model",
        "tiny",
        "--weights",
        w,
        "--module",
        "policy",
    ];
    let (qpos, noise) = (golden("input_qpos.npy"), golden("input_noisy_actions.npy"));
    for p in frames.iter().chain([&qpos, &noise]) {
        args.extend(["--input", p.to_str().unwrap()]);
    }
    args.extend(["--output", actions.to_str().unwrap()]);
    let out = midmoe(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_close(
        &read_f32(&actions),
        &read_f32(&golden("ddim_final_actions.npy")),
        "final actions",
    );
}

#[test]
fn forward_names_its_inputs_when_they_do_not_fit() {
    let out = midmoe(&["forward", "--model", "tiny", "--module", "expert0"]);
    assert_clean_failure(&out, "image");
    let out = midmoe(&["forward", "--model", "tiny", "--module", "expert7"]);
    assert_clean_failure(&out, "2 experts");
    let bad = temp_file("bad.npy", "not numpy");
    let out = midmoe(&[
        "forward",
        "--model",
        "tiny",
        "--module",
        "expert0",
        "--input",
        bad.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "bad.npy");
    let truncated = temp_file("truncated.safetensors", "\u{8}\0\0\0\0\0\0\0{\"a\":");
    let out = midmoe(&[
        "inspect",
        "--model",
        "tiny",
        "--weights",
        truncated.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "weights");
}

#[test]
fn inspect_and_bench_report_the_tiny_model() {
    let out = midmoe(&["inspect", "--model", "tiny"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", stderr(&out));
    // The PyTorch reference's state dict holds 186 414 values (golden manifest; 56 of
    // them the normalisation statistics).
    assert!(
        text.lines()
            .any(|l| l.starts_with("total") && l.ends_with("186414")),
        "{text}"
    );
    assert!(text.contains("arena bytes"), "{text}");

    let json = std::env::temp_dir().join(format!("midmoe-bench-{}.json", std::process::id()));
    let out = midmoe(&[
        "bench",
        "--model",
        "tiny",
        "--backend",
        "cpu",
        "--runs",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(doc["backend"], "cpu");
    for m in [
        "expert0_f32",
        "observation",
        "denoise_step",
        "policy_inference",
    ] {
        assert!(
            doc["modules"][m]["p50_ms"]
                .as_f64()
                .is_some_and(|v| v > 0.0),
            "{m}: {doc}"
        );
    }
}

#[test]
fn quantize_calibrates_int8_experts_and_reports_accuracy() {
    let cfg = temp_file(
        "tiny_int8.toml",
        &std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/configs/tiny.toml"),
        )
        .unwrap()
        .replace("kind = \"bbox2d\"", "kind = \"bbox2d\"\nint8 = true"),
    );
    let json = std::env::temp_dir().join(format!("midmoe-quant-{}.json", std::process::id()));
    let out = midmoe(&[
        "quantize",
        "--model",
        cfg.to_str().unwrap(),
        "--out",
        json.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    let row = text
        .lines()
        .find(|l| l.starts_with("expert0"))
        .expect(&text);
    let cosine: f64 = row.split_whitespace().nth(4).unwrap().parse().unwrap();
    assert!(cosine > 0.99, "{row}");
    assert!(
        !text.lines().any(|l| l.starts_with("expert1")),
        "expert1 is f32: {text}"
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(doc["format"], "midmoe-calibration/1");
    assert_eq!(doc["model"], "tiny");
    let plans = doc["plans"].as_array().unwrap();
    assert_eq!(plans.len(), 1, "only expert0 is int8: {doc}");
    assert_eq!(plans[0]["name"], "expert0");
    assert!(!plans[0]["ranges"].as_array().unwrap().is_empty());

    // The run builds its int8 plans from the file instead of its own frames…
    let report = std::env::temp_dir().join(format!("midmoe-quant-run-{}.json", std::process::id()));
    let out = midmoe(&[
        "run",
        "--no-realtime",
        "--model",
        cfg.to_str().unwrap(),
        "--calibration",
        json.to_str().unwrap(),
        "--camera-size",
        "48x64",
        "--duration",
        "1",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(report_of(&report)["ticks"], 50);
    // …and refuses one made for another model, naming both.
    let out = midmoe(&[
        "run",
        "--model",
        "tiny",
        "--calibration",
        json.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "calibration");
    let err = stderr(&out);
    assert!(err.contains("expert0"), "{err}");
    let broken = temp_file("broken_calib.json", "{\"format\": ");
    let out = midmoe(&[
        "run",
        "--model",
        cfg.to_str().unwrap(),
        "--calibration",
        broken.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "broken_calib.json");
}

fn report_of(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).expect("the report was written")).unwrap()
}

/// `midmoe run` with a config file (flags win over it): the report carries every field the
/// README documents, with values that follow from the run.
#[test]
fn run_writes_the_report_from_a_config_file() {
    let report = std::env::temp_dir().join(format!("midmoe-run-{}.json", std::process::id()));
    let cfg = temp_file(
        "run.toml",
        &format!(
            "model = \"tiny\"\ncamera_size = \"96x128\"\nreport = \"{}\"\n[run]\nduration_s = 30.0\nrate_hz = 50.0\nexpert_hz = 10.0\nblend = \"ensemble\"\n",
            report.display()
        ),
    );
    let out = midmoe(&[
        "run",
        "--no-realtime",
        "--config",
        cfg.to_str().unwrap(),
        "--duration",
        "2",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", stderr(&out));
    assert!(text.contains("tick jitter"), "{text}");
    let r = report_of(&report);
    assert_eq!(r["model"], "tiny");
    assert_eq!(r["backend"], "cpu");
    assert_eq!(r["ticks"], 100, "--duration 2 overrides the file's 30 s");
    for key in ["p50", "p99", "p999", "max"] {
        assert!(r["tick_jitter_us"][key].is_number(), "{r}");
    }
    for key in ["p50", "p99", "max"] {
        assert!(r["control_tick_us"][key].is_number() && r["policy_ms"][key].is_number());
    }
    assert!(r["policy_ms"]["p50"].as_f64().unwrap() > 0.0);
    let experts = r["experts"].as_object().unwrap();
    assert_eq!(experts.len(), 2);
    for e in experts.values() {
        assert!(
            e["ms"]["p50"].is_number() && e["ms"]["p99"].is_number(),
            "{e}"
        );
        assert!(e["staleness_ms"]["p50"].is_number() && e["staleness_ms"]["max"].is_number());
    }
    for key in [
        "missed_ticks",
        "chunks_starved",
        "safety_interventions",
        "bus_errors",
    ] {
        assert!(r[key].is_u64(), "{key}: {r}");
    }
    assert_eq!(r["allocations_after_start"], 0, "{r}");
    assert!(r["chunks"].as_u64().unwrap() > 5);
}

/// Frames without pixels and arrays larger than memory are refused by name, never run.
#[test]
fn model_commands_refuse_empty_frames_and_overflowing_shapes() {
    let npy = |name: &str, descr: &str, shape: &str| {
        let header =
            format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}\n");
        let mut file = b"\x93NUMPY\x01\x00".to_vec();
        file.extend_from_slice(&(header.len() as u16).to_le_bytes());
        file.extend_from_slice(header.as_bytes());
        let path = temp_file(name, "");
        std::fs::write(&path, file).unwrap();
        path
    };
    let empty = npy("empty_frame.npy", "|u1", "(0, 0, 3)");
    assert_clean_failure(
        &midmoe(&[
            "quantize",
            "--model",
            "tiny",
            "--calibration",
            empty.to_str().unwrap(),
        ]),
        "a frame needs at least one pixel",
    );
    let huge = npy("huge.npy", "<f4", "(4611686018427387905, 12288)");
    assert_clean_failure(
        &midmoe(&[
            "forward",
            "--model",
            "tiny",
            "--module",
            "expert0",
            "--input",
            huge.to_str().unwrap(),
        ]),
        "larger than any memory",
    );
}

#[test]
fn run_refuses_bad_options() {
    assert_clean_failure(&midmoe(&["run", "--bus", "usb:/dev/x"]), "--bus");
    assert_clean_failure(&midmoe(&["run", "--blend", "average"]), "blend");
    assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--rate", "0"]),
        "rate_hz",
    );
    // Absurd rates are refused with the range, before anything runs: one tick of 0.02 Hz
    // would sleep 50 s with torque on, 1e9 Hz would overrun its duration by minutes.
    for rate in ["0.02", "1e-9", "1e9", "100000"] {
        assert_clean_failure(
            &midmoe(&["run", "--model", "tiny", "--rate", rate, "--sim-bus"]),
            "is outside 1–1000 Hz",
        );
    }
    assert_clean_failure(
        &midmoe(&["bus-cycle", "--rate-hz", "1e300", "--seconds", "1"]),
        "is outside 1–1000 Hz",
    );
    // Fault injection and blends that name nothing real.
    assert_clean_failure(
        &midmoe(&[
            "run",
            "--model",
            "tiny",
            "--sim-bus",
            "--stall-expert",
            "9@1",
        ]),
        "stall_expert 9: the model has",
    );
    assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--sim-bus", "--nan-after=-1"]),
        "nan_after_s -1",
    );
    assert_clean_failure(
        &midmoe(&[
            "run",
            "--model",
            "tiny",
            "--sim-bus",
            "--blend",
            "crossfade:0",
        ]),
        "ticks ≥ 1",
    );
    // A report that could not be written is refused before the run, not after it.
    let dir = std::env::temp_dir();
    assert_clean_failure(
        &midmoe(&[
            "run",
            "--model",
            "tiny",
            "--sim-bus",
            "--report",
            dir.to_str().unwrap(),
        ]),
        "is a directory",
    );
    // A world of no episodes, records into a file.
    assert_clean_failure(&midmoe(&["world", "--episodes", "0"]), "--episodes 0");
    let file = temp_file("records-file", "");
    assert_clean_failure(
        &midmoe(&["world", "--records", file.to_str().unwrap()]),
        "not a directory",
    );
    // Durations a clock cannot count are errors, not panics.
    for command in ["servo-sim", "world"] {
        assert_clean_failure(
            &midmoe(&[command, "--duration-s", "1e300"]),
            "too long for the clock",
        );
    }
    for command in ["servo-sim", "world", "bus-cycle"] {
        assert_clean_failure(&midmoe(&[command, "--late-by-ms", "1e300"]), "--late-by-ms");
    }
    assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--late-by-ms", "1e300"]),
        "--late-by-ms",
    );
    assert_clean_failure(&midmoe(&["run", "--camera-size", "10"]), "HEIGHTxWIDTH");
    let bad = temp_file(
        "bad_run.toml",
        "[run]\nrate_hz = 50.0\nno_such_option = 1\n",
    );
    assert_clean_failure(
        &midmoe(&["run", "--config", bad.to_str().unwrap()]),
        "no_such_option",
    );
    // One arm's worth of joints against a 14-wide model.
    assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--bus", "sim", "--duration", "1"]),
        "14 values",
    );
}

/// Ctrl-C (SIGINT) ends a long run cleanly: success, the table, the report file. Sent once
/// the run moves the arms (an event, not a guess at how long start-up takes).
#[test]
fn run_stops_cleanly_on_sigint() {
    let mut arms = ServedArms::new();
    let report = std::env::temp_dir().join(format!("midmoe-sigint-{}.json", std::process::id()));
    let out =
        arms.interrupt_once_moving(arms.run_command("60", &["--report", report.to_str().unwrap()]));
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("ticks "));
    let r = report_of(&report);
    let ticks = r["ticks"].as_u64().unwrap();
    assert!(ticks > 0 && ticks < 3000, "stopped early: {ticks} ticks");
}

#[cfg(feature = "hdf5")]
#[test]
fn run_replays_an_aloha_episode() {
    let episode =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("runtime/tests/data/aloha_tiny.hdf5");
    let out = midmoe(&[
        "run",
        "--no-realtime",
        "--model",
        "tiny",
        "--duration",
        "1",
        "--camera",
        &format!("replay:{}", episode.display()),
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", stderr(&out));
    assert!(text.contains("4 cameras 48x64"), "{text}");
    let bad = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("runtime/tests/data/bad_no_action.hdf5");
    assert_clean_failure(
        &midmoe(&[
            "run",
            "--model",
            "tiny",
            "--camera",
            &format!("replay:{}", bad.display()),
        ]),
        "action",
    );
    assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--camera", "usb:0"]),
        "expected synthetic, replay:FILE or world:SOCKET",
    );
    assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--world", "stack"]),
        "unknown task \"stack\"",
    );
    assert_clean_failure(
        &midmoe(&[
            "run",
            "--model",
            "tiny",
            "--bus",
            "world:/dev/null",
            "--bus",
            "world:/dev/null",
        ]),
        "not a pseudo-terminal",
    );
}

/// Whether a wgpu adapter exists for the binary; `false` prints a loud SKIPPED, and with
/// `MIDMOE_REQUIRE_GPU=1` a missing adapter fails the test instead.
fn wgpu_adapter_or_skip(what: &str) -> bool {
    if kernels::gpu::GpuContext::new().is_ok() {
        return true;
    }
    let required = std::env::var("MIDMOE_REQUIRE_GPU").is_ok_and(|v| v == "1");
    assert!(
        !required,
        "MIDMOE_REQUIRE_GPU=1 but there is no GPU adapter"
    );
    eprintln!("SKIPPED {what}: no GPU adapter; set MIDMOE_REQUIRE_GPU=1 to make this fail");
    false
}

/// `bench --backend wgpu` times every module on the GPU executor (lavapipe here), the
/// DDIM loop included, and names the adapter.
#[test]
fn bench_on_wgpu_times_every_module_on_the_gpu() {
    if !wgpu_adapter_or_skip("bench_on_wgpu_times_every_module_on_the_gpu") {
        return;
    }
    let json = std::env::temp_dir().join(format!("midmoe-bench-wgpu-{}.json", std::process::id()));
    let out = midmoe(&[
        "bench",
        "--model",
        "tiny",
        "--backend",
        "wgpu",
        "--runs",
        "2",
        "--per-kernel",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.starts_with("backend: wgpu on "), "{text}");
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(doc["backend"], "wgpu");
    assert!(
        doc["adapter"].as_str().is_some_and(|a| !a.is_empty()),
        "{doc}"
    );
    let modules = doc["modules"].as_object().unwrap();
    for m in [
        "expert0_f32",
        "expert1_f32",
        "observation",
        "denoise_step",
        "ddim_loop",
        "policy_inference",
    ] {
        assert!(modules.contains_key(m), "{m} missing: {doc}");
    }
    for (name, m) in modules {
        assert_eq!(m["backend"], "wgpu", "{name}: {doc}");
        assert!(
            m["p50_ms"].as_f64().is_some_and(|v| v > 0.0),
            "{name}: {doc}"
        );
    }
    // Per kernel: either timings of real op kinds (the loop's own kernels in ddim_loop) or
    // the adapter's reason why not, for every module.
    // (policy_inference is many submits — experts, observation, the loop — timed whole.)
    let kernels = doc["per_kernel"].as_object().unwrap();
    assert_eq!(kernels.len(), modules.len() - 1, "{doc}");
    assert!(kernels.get("policy_inference").is_none(), "{doc}");
    match kernels["ddim_loop"].get("error") {
        Some(e) => assert!(e.as_str().unwrap().contains("timestamp"), "{doc}"),
        None => {
            assert!(
                kernels["ddim_loop"]["Linear"]
                    .as_f64()
                    .is_some_and(|v| v > 0.0)
            );
            assert!(kernels["ddim_loop"]["DdimLoop"].as_f64().is_some());
        }
    }
}

/// `forward --backend wgpu` of a single plan equals the CPU's outputs within 1e-3 of their
/// scale, on the forward test's checkpoint and input, and the whole policy the reference's.
#[test]
fn forward_on_wgpu_equals_the_cpu() {
    if !wgpu_adapter_or_skip("forward_on_wgpu_equals_the_cpu") {
        return;
    }
    let dir = std::env::temp_dir().join(format!("midmoe-forward-wgpu-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = golden("weights.safetensors");
    let input = golden("cam0_preprocessed.npy");
    let names = ["feature", "pooled", "head", "embed"];
    let run = |backend: &str| -> Vec<Vec<f32>> {
        let outs: Vec<_> = names
            .iter()
            .map(|n| dir.join(format!("{backend}_{n}.npy")))
            .collect();
        let mut args = vec![
            "forward",
            "--model",
            "tiny",
            "--weights",
            weights.to_str().unwrap(),
            "--module",
            "expert0",
            "--backend",
            backend,
            "--input",
            input.to_str().unwrap(),
        ];
        for o in &outs {
            args.extend(["--output", o.to_str().unwrap()]);
        }
        let out = midmoe(&args);
        assert!(out.status.success(), "{backend}: {}", stderr(&out));
        outs.iter().map(|p| read_f32(p)).collect()
    };
    let (cpu, gpu) = (run("cpu"), run("wgpu"));
    assert_eq!(cpu.len(), gpu.len());
    for ((name, want), got) in names.iter().zip(&cpu).zip(&gpu) {
        assert_eq!(got.len(), want.len(), "{name}");
        assert!(!want.is_empty(), "{name}");
        let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = got
            .iter()
            .zip(want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-3 * scale,
            "{name}: max error {err} at scale {scale}"
        );
    }
    // The whole policy on wgpu (experts, observation, the DDIM loop in one submit) gives the
    // PyTorch reference's final actions.
    let actions = dir.join("wgpu_actions.npy");
    let frames: Vec<_> = (0..4)
        .map(|i| golden(&format!("input_camera{i}.npy")))
        .collect();
    let (qpos, noise) = (golden("input_qpos.npy"), golden("input_noisy_actions.npy"));
    let mut args = vec![
        "forward",
        "--model",
        "tiny",
        "--weights",
        weights.to_str().unwrap(),
        "--module",
        "policy",
        "--backend",
        "wgpu",
    ];
    for p in frames.iter().chain([&qpos, &noise]) {
        args.extend(["--input", p.to_str().unwrap()]);
    }
    args.extend(["--output", actions.to_str().unwrap()]);
    let out = midmoe(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    let (got, want) = (
        read_f32(&actions),
        read_f32(&golden("ddim_final_actions.npy")),
    );
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= 1e-3 * scale,
        "policy on wgpu: max error {err} at scale {scale}"
    );
}

/// `midmoe run --backend wgpu` runs the experts and the policy's plans on the adapter
/// (lavapipe in CI) and drives the simulated arms; `auto` on a CPU adapter says why it runs
/// on the CPU.
#[test]
fn run_on_wgpu_drives_the_arms() {
    if !wgpu_adapter_or_skip("run_on_wgpu_drives_the_arms") {
        return;
    }
    let report = std::env::temp_dir().join(format!("midmoe-run-wgpu-{}.json", std::process::id()));
    let out = midmoe(&[
        "run",
        "--no-realtime",
        "--model",
        "tiny",
        "--backend",
        "wgpu",
        "--camera-size",
        "48x64",
        "--duration",
        "8",
        "--report",
        report.to_str().unwrap(),
    ]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", stderr(&out));
    let r = report_of(&report);
    assert!(text.contains("backend wgpu (on "), "{text}");
    assert_eq!(r["backend"], "wgpu");
    assert_eq!(r["ticks"], 400, "{r}");
    assert!(r["chunks"].as_u64().unwrap() >= 1, "{r}");
    assert!(r["policy_ms"]["p50"].as_f64().unwrap() > 0.0, "{r}");
    for e in r["experts"].as_object().unwrap().values() {
        assert!(e["runs"].as_u64().unwrap() > 0, "{e}");
    }

    let out = midmoe(&[
        "run",
        "--no-realtime",
        "--model",
        "tiny",
        "--camera-size",
        "48x64",
        "--duration",
        "1",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", stderr(&out));
    assert!(text.contains("backend cpu (auto: "), "{text}");
}

/// `--kernels` and `--tuning`: the measured choices are listed, written, read back (and
/// said to be), and a file for another CPU, a misspelt selection or ISA tier is refused
/// by name.
#[test]
fn kernel_choices_are_listed_saved_and_checked() {
    let tuning =
        std::env::temp_dir().join(format!("midmoe-tuning-cli-{}.json", std::process::id()));
    let _ = std::fs::remove_file(&tuning);
    let path = tuning.to_str().unwrap();
    let args = [
        "inspect",
        "--model",
        "tiny",
        "--kernels",
        "measure",
        "--tuning",
        path,
    ];
    let out = midmoe(&args);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(text.contains("kernels (measured, ISA "), "{text}");
    assert!(text.contains("choices written to"), "{text}");
    // One line per shape: its label, the chosen form, each candidate's median.
    assert!(
        text.lines()
            .any(|l| l.contains("f32-packed") && l.contains(" µs")),
        "{text}"
    );
    let file: serde_json::Value = serde_json::from_slice(&std::fs::read(&tuning).unwrap()).unwrap();
    assert_eq!(file["format"], "midmoe-tuning/1");
    assert!(
        file["choices"].as_array().is_some_and(|c| !c.is_empty()),
        "{file}"
    );

    let out = midmoe(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("from the tuning file"));

    let mut other = file.clone();
    other["cpu"] = "another CPU".into();
    std::fs::write(&tuning, other.to_string()).unwrap();
    assert_clean_failure(&midmoe(&args), "made for CPU \"another CPU\"");
    std::fs::remove_file(&tuning).unwrap();

    let out = midmoe(&["inspect", "--model", "tiny", "--kernels", "fastest"]);
    assert_clean_failure(&out, "--kernels \"fastest\"");
    let out = Command::new(env!("CARGO_BIN_EXE_midmoe"))
        .args(["inspect", "--model", "tiny"])
        .env("MIDMOE_ISA", "avx-512")
        .output()
        .unwrap();
    assert_clean_failure(&out, "MIDMOE_ISA=\"avx-512\"");
}
