//! `midmoe demos` then `midmoe relabel` on its episodes: the labels take the simulator's
//! recorded camera models and arm bases, so the achieved trace puts the right gripper on
//! the cube at the moment it grasps it (the hand-edited rig's bases are 0.35 m from the
//! centre, the world's 0.469 m). Needs the world's Python (see world/tests/support).

mod support;

use std::path::PathBuf;

use support::midmoe;

fn world_python_or_skip() -> bool {
    let python = midmoe_world::physics::choose_python(None);
    let ok = midmoe_world::physics::has_world_packages(&python);
    assert!(
        ok || std::env::var_os("MIDMOE_REQUIRE_WORLD").is_none(),
        "MIDMOE_REQUIRE_WORLD is set but {} lacks mujoco, gym_aloha or dm_control",
        python.display()
    );
    if !ok {
        eprintln!(
            "SKIPPED: {} lacks the world's packages (set MIDMOE_WORLD_PYTHON)",
            python.display()
        );
    }
    ok
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-world-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn relabelled_demos_put_the_right_gripper_on_the_cube_when_it_grasps() {
    if !world_python_or_skip() {
        return;
    }
    let demos = scratch("demos");
    let labels = demos.with_extension("labels");
    let out = midmoe(&[
        "demos",
        "--count",
        "1",
        "--camera-size",
        "96x128",
        "--out",
        demos.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", support::stderr(&out));
    let out = midmoe(&[
        "relabel",
        "--dataset",
        demos.to_str().unwrap(),
        "--out",
        labels.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", support::stderr(&out));
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(labels.join("episode_0/labels.json")).unwrap())
            .unwrap();
    assert_eq!(info["camera_models"], "episode", "{info}");

    let file = hdf5::File::open(demos.join("episode_0.hdf5")).unwrap();
    let contacts: Vec<u8> = file.dataset("world/contacts").unwrap().read_raw().unwrap();
    let boxes: Vec<f64> = file
        .dataset("world/boxes/cam_high")
        .unwrap()
        .read_raw()
        .unwrap();
    let trace = models::npy::NpyArray::read(&labels.join("episode_0/cam_high_right_trace2d.npy"))
        .unwrap()
        .to_f32()
        .unwrap();
    let stride = 10;
    let grasp = (0..contacts.len() / 2)
        .find(|&k| contacts[2 * k + 1] == 1 && k >= stride)
        .expect("the right gripper touches the cube");
    // Trace point 0 of frame `grasp − stride` is the end effector at `grasp`.
    let t = grasp - stride;
    let (u, v) = (
        f64::from(trace[t * 20]) * 128.0,
        f64::from(trace[t * 20 + 1]) * 96.0,
    );
    let b = &boxes[grasp * 4..grasp * 4 + 4];
    let slack = 2.0;
    assert!(
        u > b[0] - slack && u < b[2] + slack && v > b[1] - slack && v < b[3] + slack,
        "frame {grasp}: the gripper at ({u:.1}, {v:.1}) px, the cube's box {b:?}"
    );
}

#[test]
fn demos_refuse_bad_input_by_name_before_starting_the_world() {
    let dir = scratch("refusals");
    let out = dir.to_str().unwrap();
    support::assert_clean_failure(
        &midmoe(&["demos", "--out", dir.join("absent").to_str().unwrap()]),
        "no such directory",
    );
    support::assert_clean_failure(
        &midmoe(&["demos", "--out", out, "--first-seed", "1000000"]),
        "evaluation seeds",
    );
    support::assert_clean_failure(
        &midmoe(&["demos", "--out", out, "--task", "stack"]),
        "unknown task \"stack\"",
    );
    support::assert_clean_failure(
        &midmoe(&["world", "--task", "lift", "--clock", "fast"]),
        "expected real-time or lockstep",
    );
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "nothing written"
    );
}

/// The world simulates a rig whose cameras name the scene's; the bench's do not, and an
/// unknown rig is named.
#[test]
fn the_world_refuses_a_rig_it_cannot_simulate_before_starting() {
    support::assert_clean_failure(
        &midmoe(&["world", "--rig", "aloha-bench", "--episodes", "1"]),
        "rig aloha-bench: camera \"cam_high\" names no scene camera",
    );
    support::assert_clean_failure(
        &midmoe(&["run", "--world", "lift", "--rig", "aloha-bench"]),
        "names no scene camera",
    );
    support::assert_clean_failure(
        &midmoe(&["world", "--rig", "aloha-moon"]),
        "unknown rig \"aloha-moon\"",
    );
    support::assert_clean_failure(
        &midmoe(&["run", "--rig", "aloha-moon"]),
        "unknown rig \"aloha-moon\"",
    );
}

/// The episode line a `midmoe run --world lift:3 --lockstep` prints: its verdict and its
/// trajectory's digest.
fn lockstep_episode_line() -> String {
    let out = midmoe(&[
        "run",
        "--world",
        "lift:3",
        "--lockstep",
        "--model",
        "tiny",
        "--duration",
        "0.6",
        "--no-realtime",
    ]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", support::stderr(&out));
    assert!(text.contains("lockstep: experts on Threads"), "{text}");
    // The world's cameras and clock channel allocate nothing on the run's threads.
    assert!(text.contains("allocations after start 0"), "{text}");
    text.lines()
        .find(|l| l.starts_with("episode seed 3:"))
        .unwrap_or_else(|| panic!("no episode line in {text}"))
        .to_owned()
}

#[test]
fn a_lockstep_run_in_the_world_repeats_to_the_bit() {
    if !world_python_or_skip() {
        return;
    }
    let first = lockstep_episode_line();
    assert!(
        first.contains("failure"),
        "seeded weights do not lift: {first}"
    );
    assert_eq!(lockstep_episode_line(), first, "same seeds, same run");
    support::assert_clean_failure(
        &midmoe(&["run", "--model", "tiny", "--lockstep"]),
        "--lockstep needs --world",
    );
}

fn json(path: &std::path::Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap()
}

/// CI's short closed-loop evaluation: the committed Mid-Level MoE checkpoint lifts the cube
/// on two seeds it lifts with margin (by step 172 of the 400 allowed, in lockstep), and
/// seeded untrained weights on the same world do not; an evaluation run again resumes from
/// its per-episode results instead of running them again.
#[test]
fn the_trained_policy_lifts_the_cube_in_closed_loop_and_untrained_weights_do_not() {
    if !world_python_or_skip() {
        return;
    }
    let dir = scratch("eval");
    let out = dir.join("out");
    let table = dir.join("table.json");
    let root = env!("CARGO_MANIFEST_DIR");
    let moe = format!("{root}/checkpoints/sim-lift/moe/policy.safetensors");
    // `eval --world lift` from seed 1000006 into `out`, clean episodes only, then `extra`.
    let eval = |episodes: &str, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--world",
            "lift",
            "--episodes",
            episodes,
            "--seed",
            "1000006",
            "--realisations",
            "0",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        midmoe(&args)
    };
    let trained = |json_path: &std::path::Path| {
        eval(
            "2",
            &[
                "--weights",
                &moe,
                "--label",
                "moe",
                "--json",
                json_path.to_str().unwrap(),
            ],
        )
    };
    let run = trained(&table);
    let text = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(run.status.success(), "{text}{}", support::stderr(&run));
    let row = &json(&table)["rows"][0];
    let world = &row["world"];
    assert_eq!(world["successes"], 2, "{world}");
    assert_eq!(world["episodes"], 2);
    for ep in world["per_episode"].as_array().unwrap() {
        assert_eq!(ep["success"], true, "{ep}");
        assert!(
            ep["steps"].as_u64().unwrap() < 300,
            "lifted with margin: {ep}"
        );
        let record = json(std::path::Path::new(ep["record"].as_str().unwrap()));
        assert_eq!(record["success"], true);
        assert_eq!(
            record["commanded"].as_array().unwrap().len() as u64,
            ep["steps"].as_u64().unwrap()
        );
        // The first chunk is the chunk × 14 actions the policy published first.
        assert_eq!(ep["first_chunk"].as_array().unwrap().len(), 20 * 14, "{ep}");
        assert!(ep["jerk_commanded"].as_f64().unwrap() > 0.0);
    }
    // SS from the episodes' expert outputs in the world's cameras.
    for e in row["experts"].as_array().unwrap() {
        assert!(e["samples"].as_u64().unwrap() > 0, "{e}");
        assert!(e["ss"].as_f64().is_some_and(f64::is_finite), "{e}");
    }
    let interval = world["wilson95"].as_array().unwrap();
    assert!(interval[0].as_f64().unwrap() > 0.3 && interval[1].as_f64().unwrap() == 1.0);
    assert!(text.contains("success 2/2"), "{text}");

    // Again into the same --out: read back, not run again (the files stay as they were).
    let first = out.join("moe/clean/seed_1000006.json");
    let written = std::fs::metadata(&first).unwrap().modified().unwrap();
    let again = dir.join("again.json");
    let run = trained(&again);
    assert!(run.status.success(), "{}", support::stderr(&run));
    assert_eq!(
        std::fs::metadata(&first).unwrap().modified().unwrap(),
        written
    );
    assert_eq!(
        json(&again)["rows"][0]["world"]["per_episode"],
        world["per_episode"]
    );
    // … but not into results of other settings.
    let other = eval(
        "1",
        &["--weights", &moe, "--label", "moe", "--blend", "none"],
    );
    support::assert_clean_failure(&other, "other settings");
    // Weights are known by content: the same checkpoint (and int8 ranges) under another
    // path reads the results back; other weights under the first path are refused by name.
    let copy = dir.join("copy.safetensors");
    std::fs::copy(&moe, &copy).unwrap();
    std::fs::copy(
        std::path::Path::new(&moe).with_extension("calibration.json"),
        copy.with_extension("calibration.json"),
    )
    .unwrap();
    let by_copy = dir.join("by-copy.json");
    let run = eval(
        "2",
        &[
            "--weights",
            copy.to_str().unwrap(),
            "--label",
            "moe",
            "--json",
            by_copy.to_str().unwrap(),
        ],
    );
    assert!(run.status.success(), "{}", support::stderr(&run));
    assert_eq!(
        std::fs::metadata(&first).unwrap().modified().unwrap(),
        written,
        "the same weights by another path ran the episodes again"
    );
    let baseline = format!("{root}/checkpoints/sim-lift/no-experts/policy.safetensors");
    std::fs::copy(&baseline, &copy).unwrap();
    std::fs::remove_file(copy.with_extension("calibration.json")).unwrap();
    let other = eval(
        "1",
        &["--weights", copy.to_str().unwrap(), "--label", "moe"],
    );
    support::assert_clean_failure(&other, "weights:");
    // A result file is counted only for the seed it is of.
    let second = out.join("moe/clean/seed_1000007.json");
    std::fs::copy(&second, &first).unwrap();
    let swapped = trained(&dir.join("swapped.json"));
    support::assert_clean_failure(&swapped, "holds the result of world seed 1000007");

    // Seeded untrained weights on the same seed: the arms never lift it.
    let untrained = dir.join("untrained.json");
    let run = eval(
        "1",
        &[
            "--model",
            "sim",
            "--label",
            "untrained",
            "--json",
            untrained.to_str().unwrap(),
        ],
    );
    assert!(run.status.success(), "{}", support::stderr(&run));
    let world = &json(&untrained)["rows"][0]["world"];
    assert_eq!(world["successes"], 0, "{world}");
    let ep = &world["per_episode"][0];
    assert_eq!(ep["end"], "time_limit", "{ep}");
    // A failure leaves a picture: a PNG strip of the experts' camera.
    let strip = std::fs::read(ep["strip"].as_str().unwrap()).unwrap();
    assert_eq!(&strip[..8], b"\x89PNG\r\n\x1a\n");
}

/// The committed trajectory digests (`scripts/golden/make_digests.py`, which checks all of
/// them): the same motion to the bit, whatever the code around the run became.
fn committed_digests() -> serde_json::Value {
    json(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("checkpoints/sim-lift/digests.json"))
}

/// `midmoe ARGS` with the kernels' ISA pinned as the committed digests were made.
fn midmoe_pinned(args: &[&str], isa: &str) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_midmoe"))
        .args(args)
        .env("MIDMOE_ISA", isa)
        .output()
        .expect("the binary runs")
}

/// The README's main job: a bare `midmoe run` starts the world with *lift* and the
/// committed checkpoint and ends with the cube lifted and the verdict printed, along the
/// very trajectory committed for it.
#[test]
fn a_bare_run_lifts_the_cube_in_the_world_with_the_committed_checkpoint() {
    if !world_python_or_skip() {
        return;
    }
    let digests = committed_digests();
    let isa = digests["isa"].as_str().unwrap();
    let out = midmoe_pinned(&["run", "--no-realtime"], isa);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", support::stderr(&out));
    assert!(text.starts_with("rig aloha-sim (built in)\n"), "{text}");
    assert!(text.contains("world: lift seed 1000000"), "{text}");
    assert!(text.contains("model sim (4 experts"), "{text}");
    assert!(text.contains("episode seed 1000000: success"), "{text}");
    // The run ends with the episode, long before its 10 s.
    assert!(text.contains("4.9 s at 50 Hz"), "{text}");
    let want = digests["bare_run"].as_str().unwrap();
    assert!(
        text.contains(&format!("trajectory {want}")),
        "the bare run's trajectory moved from the committed {want}: {text}"
    );
}

/// The no-experts baseline's first evaluation seed follows its committed trajectory too
/// (the MoE's first seed is the bare run's).
#[test]
fn the_baseline_episode_repeats_its_committed_trajectory() {
    if !world_python_or_skip() {
        return;
    }
    let digests = committed_digests();
    let isa = digests["isa"].as_str().unwrap();
    let dir = scratch("digest");
    let root = env!("CARGO_MANIFEST_DIR");
    let weights = format!("{root}/checkpoints/sim-lift/no-experts/policy.safetensors");
    let out = midmoe_pinned(
        &[
            "eval",
            "--world",
            "lift",
            "--episodes",
            "1",
            "--seed",
            "1000000",
            "--realisations",
            "0",
            "--weights",
            &weights,
            "--label",
            "no-experts",
            "--out",
            dir.to_str().unwrap(),
        ],
        isa,
    );
    assert!(out.status.success(), "{}", support::stderr(&out));
    let ep = json(&dir.join("no-experts/clean/seed_1000000.json"));
    assert_eq!(
        ep["digest"], digests["lift"]["no-experts"]["1000000"],
        "the baseline's trajectory on seed 1000000 moved: {ep}"
    );
}
