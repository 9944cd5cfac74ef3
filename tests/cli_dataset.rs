//! `midmoe relabel` and `midmoe weights` on the committed fixture dataset
//! (tests/fixtures/aloha_small, made by scripts/fixtures/make_aloha_fixture.py).
//!
//! Run with `cargo test --features hdf5 --test cli_dataset`. The oracle is the fixture's
//! `expected/` directory, computed by the script's own numpy FK and projection; the weights
//! are recomputed here from the experts' raw heads with the seed's formulas written out by
//! hand, not through the command's code.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn midmoe(args: &[&str], envs: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_midmoe"));
    cmd.args(args);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    cmd.output().expect("the binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[cfg_attr(not(feature = "hdf5"), allow(dead_code))]
fn assert_ok(out: &Output) {
    assert!(out.status.success(), "failed: {}", stderr(out));
}

fn assert_clean_failure(out: &Output, needle: &str) {
    let err = stderr(out);
    assert!(!out.status.success(), "should fail: {err}");
    assert!(!err.contains("panicked"), "panicked: {err}");
    assert!(
        err.contains(needle),
        "error should mention {needle:?}: {err}"
    );
}

/// A fresh directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-dataset-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[cfg(not(feature = "hdf5"))]
#[test]
fn without_hdf5_the_commands_say_what_they_need() {
    let dir = scratch("nohdf5");
    for cmd in ["relabel", "weights"] {
        let out = midmoe(
            &[cmd, "--dataset", s(&dir), "--out", s(&dir.join("o"))],
            &[],
        );
        assert_clean_failure(&out, "--features hdf5");
    }
}

#[cfg(feature = "hdf5")]
#[path = "cli_dataset/hand.rs"]
mod hand;

#[cfg(feature = "hdf5")]
mod with_hdf5 {
    use super::hand::*;
    use super::*;
    use kernels::cpu::image::{ResizeShape, resize_normalize};
    use models::config::ModelConfig;
    use models::exec_cpu::CpuExecutor;
    use models::npy::NpyArray;
    use models::weights::WeightSet;
    use runtime::observe::Episode;

    const EPISODES: [&str; 3] = ["episode_0", "episode_1", "episode_2"];
    const CORRUPT: &str = "episode_3_truncated.hdf5";
    const FIVE_EXPERTS: &str = "tests/fixtures/models/tiny_five_experts.toml";

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/aloha_small")
    }

    fn npy(path: &Path) -> (Vec<usize>, Vec<f32>) {
        let a = NpyArray::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let v = a.to_f32().unwrap();
        (a.shape, v)
    }

    fn json(path: &Path) -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    fn assert_corrupt_reported(summary: &serde_json::Value, err: &str) {
        let skipped = summary["skipped"].as_array().unwrap();
        assert_eq!(skipped.len(), 1, "{skipped:?}");
        assert_eq!(skipped[0]["file"], CORRUPT);
        let reason = skipped[0]["reason"].as_str().unwrap();
        assert!(reason.contains("truncated"), "{reason}");
        assert!(
            err.contains(CORRUPT) && err.contains("skipped"),
            "stderr: {err}"
        );
    }

    #[test]
    fn relabel_matches_the_python_oracle() {
        let out_dir = scratch("relabel");
        let out = midmoe(
            &["relabel", "--dataset", s(&fixture()), "--out", s(&out_dir)],
            &[],
        );
        assert_ok(&out);
        let summary = json(&out_dir.join("summary.json"));
        assert_corrupt_reported(&summary, &stderr(&out));
        assert_eq!(summary["episodes"].as_array().unwrap().len(), 3);
        let (mut compared, mut undefined) = (0usize, 0usize);
        for ep in EPISODES {
            let expected = fixture().join("expected").join(ep);
            // The fixture's rig (its oracle reads rig/aloha-bench.toml).
            let rig = midmoe_rig::Rig::aloha_bench();
            for cam in rig.camera_names() {
                for arm in rig.arms().iter().map(|a| &a.name) {
                    let base = format!("{cam}_{arm}");
                    let (shape, oracle) = npy(&expected.join(format!("{base}_trace_depth.npy")));
                    let (dshape, depth) =
                        npy(&out_dir.join(ep).join(format!("{base}_trace_depth.npy")));
                    let (tshape, trace) =
                        npy(&out_dir.join(ep).join(format!("{base}_trace2d.npy")));
                    let (pshape, pose) =
                        npy(&out_dir.join(ep).join(format!("{base}_trace_pose.npy")));
                    let t_len = shape[0];
                    assert_eq!(shape, [t_len, 10, 3]);
                    assert_eq!(dshape, shape);
                    assert_eq!(tshape, [t_len, 10, 2]);
                    assert_eq!(pshape, [t_len, 10, 6]);
                    for t in 0..t_len {
                        let o = &oracle[t * 30..t * 30 + 30];
                        if o.iter().any(|v| v.is_nan()) {
                            // A point behind the camera: no trace in this camera at t.
                            undefined += 1;
                            assert!(depth[t * 30..t * 30 + 30].iter().all(|v| v.is_nan()));
                            assert!(trace[t * 20..t * 20 + 20].iter().all(|v| v.is_nan()));
                            continue;
                        }
                        for i in 0..10 {
                            let (o, d) = (&o[i * 3..i * 3 + 3], &depth[t * 30 + i * 3..][..3]);
                            for k in 0..3 {
                                assert!(
                                    (o[k] - d[k]).abs() < 1e-4,
                                    "{ep} {base} t={t} i={i}: {o:?} vs {d:?}"
                                );
                            }
                            assert_eq!(&trace[t * 20 + i * 2..][..2], &d[..2]);
                            assert_eq!(&pose[t * 60 + i * 6..][..2], &d[..2]);
                        }
                        compared += 1;
                    }
                    if cam == "cam_high" {
                        let (_, opose) = npy(&expected.join(format!("{base}_trace_pose.npy")));
                        for (o, p) in opose.chunks_exact(6).zip(pose.chunks_exact(6)) {
                            // One rotation, two quaternions: compare up to sign.
                            let same: f32 = (2..6).map(|k| (o[k] - p[k]).abs()).fold(0.0, f32::max);
                            let flip: f32 = (2..6).map(|k| (o[k] + p[k]).abs()).fold(0.0, f32::max);
                            assert!(same.min(flip) < 1e-4, "{ep} {base}: {o:?} vs {p:?}");
                        }
                    }
                }
            }
        }
        // Both cases occur in the fixture (the wrist cameras see the arms from behind).
        assert!(
            compared > 1000 && undefined > 0,
            "{compared} compared, {undefined} undefined"
        );
    }

    /// Per episode: [T][expert] adherence (NaN where undefined), computed here.
    fn independent_adherence() -> (Vec<String>, Vec<Vec<Vec<f32>>>) {
        assert_eq!(models::metrics::SEED_LAMBDA_DEPTH, 1.0);
        let cfg = ModelConfig::from_path(&Path::new(env!("CARGO_MANIFEST_DIR")).join(FIVE_EXPERTS))
            .unwrap();
        let d = cfg.transformer.d_model;
        let spec: Vec<_> = cfg
            .experts
            .iter()
            .enumerate()
            .flat_map(|(j, e)| models::expert::expert_spec(e, d, &format!("experts.{j}.")))
            .collect();
        let ws = WeightSet::deterministic(&spec);
        let mut execs: Vec<CpuExecutor> = cfg
            .experts
            .iter()
            .enumerate()
            .map(|(j, e)| {
                CpuExecutor::new(
                    models::expert::expert_plan(e, d, &ws, &format!("experts.{j}.")).unwrap(),
                )
            })
            .collect();
        let kinds: Vec<String> = cfg
            .experts
            .iter()
            .map(|e| e.kind.name().to_owned())
            .collect();
        let mut all = Vec::new();
        for ep in EPISODES {
            let episode = Episode::open(&fixture().join(format!("{ep}.hdf5"))).unwrap();
            let (h, w) = episode.image_shape();
            let expected = fixture().join("expected").join(ep);
            let taus: Vec<(Vec<f32>, Vec<f32>)> = midmoe_rig::Rig::aloha_bench()
                .arms()
                .iter()
                .map(|arm| &arm.name)
                .map(|arm| {
                    (
                        npy(&expected.join(format!("cam_high_{arm}_trace_depth.npy"))).1,
                        npy(&expected.join(format!("cam_high_{arm}_trace_pose.npy"))).1,
                    )
                })
                .collect();
            let mut frame = vec![0u8; h * w * 3];
            let mut rows = Vec::new();
            for t in 0..episode.len() {
                episode.read_frame(0, t, &mut frame).unwrap();
                let mut row = Vec::new();
                for (j, e) in cfg.experts.iter().enumerate() {
                    let mut x = vec![0f32; 3 * e.height * e.width];
                    let shape = ResizeShape {
                        src_h: h,
                        src_w: w,
                        dst_h: e.height,
                        dst_w: e.width,
                    };
                    resize_normalize(&shape, &frame, cfg.cameras.mean, cfg.cameras.std, &mut x);
                    execs[j].set_input("image", &x).unwrap();
                    execs[j].run();
                    let head = hand_decode(&kinds[j], execs[j].output("head").unwrap());
                    let a = taus
                        .iter()
                        .filter_map(|(tau, rot)| {
                            hand_adherence(
                                &head,
                                &tau[t * 30..t * 30 + 30],
                                &rot[t * 60..t * 60 + 60],
                            )
                        })
                        .fold(f32::NAN, f32::min);
                    row.push(a);
                }
                rows.push(row);
            }
            all.push(rows);
        }
        (kinds, all)
    }

    fn run_weights(out_dir: &Path, lambda: &str, envs: &[(&str, &str)]) -> Output {
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join(FIVE_EXPERTS);
        midmoe(
            &[
                "weights",
                "--dataset",
                s(&fixture()),
                "--model",
                s(&model),
                "--lambda",
                lambda,
                "--out",
                s(out_dir),
            ],
            envs,
        )
    }

    #[test]
    fn weights_match_an_independent_computation() {
        let (kinds, expected) = independent_adherence();
        assert_eq!(
            kinds,
            ["bbox2d", "grasp", "trace2d", "trace_depth", "keypoints"]
        );
        let out_dir = scratch("weights");
        let max_per_expert: Vec<f32> = (0..kinds.len())
            .map(|j| {
                expected
                    .iter()
                    .flatten()
                    .map(|row| row[j])
                    .filter(|a| a.is_finite())
                    .fold(f32::NAN, f32::max)
            })
            .collect();
        let lambdas: [(&str, LambdaFn); 3] = [
            ("paper", Box::new(lambda_paper)),
            ("uniform", Box::new(|_: &str| 1.0)),
            ("scale", {
                let kinds = kinds.clone();
                let max = max_per_expert.clone();
                Box::new(move |k: &str| 1.0 / max[kinds.iter().position(|x| x == k).unwrap()])
            }),
        ];
        for (i, (name, lambda)) in lambdas.iter().enumerate() {
            let out = run_weights(&out_dir, name, &[]);
            assert_ok(&out);
            let err = stderr(&out);
            if i > 0 {
                // The expert pass does not depend on λ: reused.
                assert!(err.contains("episode_0: done earlier, reused"), "{err}");
            }
            let summary = json(&out_dir.join("summary.json"));
            assert_corrupt_reported(&summary, &err);
            assert_eq!(summary["episodes"], 3);
            assert_eq!(summary["frames"], 180);
            assert_eq!(summary["lambda"], *name);
            let columns = json(&out_dir.join("experts.json"));
            for (j, kind) in kinds.iter().enumerate() {
                assert_eq!(columns[j]["kind"], kind.as_str());
                assert_eq!(columns[j]["measured"], kind != "keypoints");
            }
            let mut all = Vec::new();
            for (ep, rows) in EPISODES.iter().zip(&expected) {
                let (ashape, adh) = npy(&out_dir.join(ep).join("adherence.npy"));
                let (wshape, weights) = npy(&out_dir.join(ep).join("weights.npy"));
                assert_eq!(ashape, [rows.len(), kinds.len()]);
                assert_eq!(wshape, [rows.len()]);
                for (t, row) in rows.iter().enumerate() {
                    for (j, want) in row.iter().enumerate() {
                        let got = adh[t * kinds.len() + j];
                        if want.is_nan() {
                            assert!(got.is_nan(), "{ep} t={t} {}: {got}, want NaN", kinds[j]);
                        } else {
                            assert!(
                                (got - want).abs() < 1e-4,
                                "{ep} t={t} {}: {got} vs {want}",
                                kinds[j]
                            );
                        }
                    }
                    let want = hand_weight(&kinds, row, lambda.as_ref());
                    let got = weights[t];
                    assert!(got > 0.0 && got <= 1.0, "{got}");
                    assert!(
                        (got - want).abs() < 1e-4 * want,
                        "{ep} t={t} λ={name}: {got} vs {want}"
                    );
                    all.push(got);
                }
            }
            // SS per expert = mean adherence over the dataset.
            for (j, kind) in kinds.iter().enumerate() {
                let vals: Vec<f64> = expected
                    .iter()
                    .flatten()
                    .map(|r| f64::from(r[j]))
                    .filter(|a| a.is_finite())
                    .collect();
                let ss = &summary["experts"][j]["sensitivity_score"];
                if vals.is_empty() {
                    assert!(ss.is_null(), "{kind}: {ss}");
                } else {
                    let want = vals.iter().sum::<f64>() / vals.len() as f64;
                    assert!(
                        (ss.as_f64().unwrap() - want).abs() < 1e-4,
                        "{kind}: {ss} vs {want}"
                    );
                }
            }
            let stats = &summary["weights_stats"];
            assert_eq!(stats["count"], 180);
            let max = all.iter().copied().fold(0.0f32, f32::max);
            assert!((stats["max"].as_f64().unwrap() - f64::from(max)).abs() < 1e-7);
            assert!(out_dir.join("weights_hist.png").is_file());
        }
    }

    /// Whether a wgpu adapter exists; `false` prints a loud SKIPPED, and with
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

    #[test]
    fn weights_on_wgpu_agree_with_the_cpu() {
        if !wgpu_adapter_or_skip("weights_on_wgpu_agree_with_the_cpu") {
            return;
        }
        let (cpu, gpu) = (scratch("backend-cpu"), scratch("backend-wgpu"));
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join(FIVE_EXPERTS);
        let data = fixture();
        for (dir, backend) in [(&cpu, "cpu"), (&gpu, "wgpu")] {
            let args = [
                "weights",
                "--dataset",
                s(&data),
                "--model",
                s(&model),
                "--backend",
                backend,
                "--out",
                s(dir),
            ];
            let out = midmoe(&args, &[]);
            assert_ok(&out);
            assert_eq!(json(&dir.join("summary.json"))["backend"], backend);
        }
        for ep in EPISODES {
            for file in ["adherence.npy", "weights.npy"] {
                let (sa, a) = npy(&cpu.join(ep).join(file));
                let (sb, b) = npy(&gpu.join(ep).join(file));
                assert_eq!(sa, sb);
                for (x, y) in a.iter().zip(&b) {
                    assert!(
                        x.is_nan() == y.is_nan() && (x.is_nan() || (x - y).abs() < 1e-5),
                        "{ep} {file}: {x} vs {y}"
                    );
                }
            }
        }
    }

    /// Every file under `dir`, relative, with its bytes; summary.json without its `run`
    /// section (timings and how many episodes this run computed).
    fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
        let mut files = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for entry in std::fs::read_dir(&d).unwrap() {
                let p = entry.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                    continue;
                }
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                let mut bytes = std::fs::read(&p).unwrap();
                if rel == "summary.json" {
                    let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                    v.as_object_mut().unwrap().remove("run");
                    bytes = serde_json::to_vec(&v).unwrap();
                }
                files.push((rel, bytes));
            }
        }
        files.sort();
        files
    }

    #[test]
    fn an_interrupted_run_resumes_to_identical_files() {
        let straight = scratch("straight");
        assert_ok(&run_weights(&straight, "scale", &[]));

        let resumed = scratch("resumed");
        let out = run_weights(
            &resumed,
            "scale",
            &[("MIDMOE_TEST_STOP_AFTER_EPISODES", "1")],
        );
        assert_eq!(out.status.code(), Some(75), "{}", stderr(&out));
        assert!(resumed.join("episode_0/episode.json").is_file());
        assert!(
            !resumed.join("episode_1").exists(),
            "half an episode must not appear"
        );
        assert!(!resumed.join("summary.json").exists());
        // What a kill in the middle of writing an episode leaves behind.
        std::fs::create_dir_all(resumed.join(".episode_1.partial")).unwrap();
        std::fs::write(resumed.join(".episode_1.partial/adherence.npy"), b"half").unwrap();

        let out = run_weights(&resumed, "scale", &[]);
        assert_ok(&out);
        let err = stderr(&out);
        assert!(err.contains("episode_0: done earlier, reused"), "{err}");
        assert!(!err.contains("episode_1: done earlier"), "{err}");
        assert_eq!(
            json(&resumed.join("summary.json"))["run"]["episodes_computed"],
            2
        );
        assert!(!resumed.join(".episode_1.partial").exists());
        assert_eq!(snapshot(&straight), snapshot(&resumed));

        // A changed episode file (new mtime) is recomputed, not reused.
        let data = scratch("touched-data");
        for entry in std::fs::read_dir(fixture()).unwrap() {
            let p = entry.unwrap().path();
            if p.is_file() {
                std::fs::copy(&p, data.join(p.file_name().unwrap())).unwrap();
            }
        }
        let out_dir = scratch("touched-out");
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join(FIVE_EXPERTS);
        let args = [
            "weights",
            "--dataset",
            s(&data),
            "--model",
            s(&model),
            "--out",
            s(&out_dir),
        ];
        assert_ok(&midmoe(&args, &[]));
        std::thread::sleep(std::time::Duration::from_millis(20));
        let bytes = std::fs::read(data.join("episode_1.hdf5")).unwrap();
        std::fs::write(data.join("episode_1.hdf5"), bytes).unwrap();
        let out = midmoe(&args, &[]);
        assert_ok(&out);
        let err = stderr(&out);
        assert!(err.contains("episode_0: done earlier, reused"), "{err}");
        assert!(err.contains("episode_1: 60 frames"), "{err}");
    }

    #[test]
    fn a_dataset_of_only_corrupt_episodes_fails_and_says_why() {
        let data = scratch("corrupt-only");
        std::fs::copy(fixture().join(CORRUPT), data.join(CORRUPT)).unwrap();
        std::fs::write(data.join("episode_9.hdf5"), b"not hdf5 at all").unwrap();
        let out_dir = scratch("corrupt-only-out");
        for cmd in ["weights", "relabel"] {
            let mut args = vec![cmd, "--dataset", s(&data), "--out", s(&out_dir)];
            if cmd == "weights" {
                args.extend(["--model", "tiny"]);
            }
            let out = midmoe(&args, &[]);
            assert_clean_failure(&out, "no episode could be processed (2 skipped");
            let err = stderr(&out);
            assert!(
                err.contains(CORRUPT) && err.contains("episode_9.hdf5"),
                "{err}"
            );
            let summary = json(&out_dir.join("summary.json"));
            assert_eq!(summary["skipped"].as_array().unwrap().len(), 2);
        }
    }

    /// `--calibration` (a `midmoe quantize --out` file) runs the experts the config marks
    /// int8 in int8: that expert's adherence moves a little, the f32 experts' not at all, and
    /// a file made for another model is refused.
    #[test]
    fn weights_with_a_calibration_file_run_the_int8_experts() {
        let dir = scratch("int8");
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join(FIVE_EXPERTS)).unwrap();
        let cfg = dir.join("int8.toml");
        std::fs::write(
            &cfg,
            text.replacen("kind = \"bbox2d\"", "kind = \"bbox2d\"\nint8 = true", 1),
        )
        .unwrap();
        let cal = dir.join("cal.json");
        assert_ok(&midmoe(
            &["quantize", "--model", s(&cfg), "--out", s(&cal)],
            &[],
        ));
        let data = fixture();
        let run = |out: &Path, extra: &[&str]| {
            let mut args = vec![
                "weights",
                "--dataset",
                s(&data),
                "--model",
                s(&cfg),
                "--out",
                s(out),
            ];
            args.extend_from_slice(extra);
            midmoe(&args, &[])
        };
        let (f32_dir, int8_dir) = (dir.join("f32"), dir.join("int8"));
        assert_ok(&run(&f32_dir, &[]));
        assert_ok(&run(&int8_dir, &["--calibration", s(&cal)]));
        let (mut moved, mut largest) = (0usize, 0f32);
        for ep in EPISODES {
            let (shape, a) = npy(&f32_dir.join(ep).join("adherence.npy"));
            let (_, b) = npy(&int8_dir.join(ep).join("adherence.npy"));
            let n = shape[1];
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                if i % n == 0 {
                    // bbox2d: int8 now.
                    if x != y {
                        moved += 1;
                        largest = largest.max((x - y).abs());
                    }
                } else {
                    assert!(
                        x == y || (x.is_nan() && y.is_nan()),
                        "{ep} column {}: {x} vs {y}",
                        i % n
                    );
                }
            }
        }
        assert!(moved > 0, "the int8 expert's adherence never changed");
        assert!(largest < 0.05, "int8 moved an adherence by {largest}");

        let other = dir.join("other.json");
        assert_ok(&midmoe(
            &["quantize", "--model", "tiny", "--out", s(&other)],
            &[],
        ));
        let out = run(&dir.join("refused"), &["--calibration", s(&other)]);
        assert_clean_failure(&out, "calibration");
    }

    #[test]
    fn bad_arguments_give_clear_errors() {
        let out_dir = scratch("bad-args");
        let fx = fixture();
        let data = s(&fx);
        let out = s(&out_dir);
        let missing = out_dir.join("no-such-dir");
        let empty = scratch("bad-args-empty");
        let bad_rig = out_dir.join("rig.toml");
        std::fs::write(&bad_rig, "[left_base]\nposition = [0.0, 0.0]\n").unwrap();
        let cases: Vec<(Vec<&str>, &str)> = vec![
            (
                vec!["weights", "--dataset", s(&missing), "--out", out],
                "not a directory",
            ),
            (
                vec![
                    "weights",
                    "--dataset",
                    s(&empty),
                    "--out",
                    out,
                    "--model",
                    "tiny",
                ],
                "no episode files",
            ),
            (
                vec![
                    "weights",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--horizon",
                    "15",
                ],
                "multiple of 10",
            ),
            (
                vec![
                    "weights",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--model",
                    "huge",
                ],
                "unknown built-in model",
            ),
            (
                vec![
                    "weights",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--lambda",
                    "median",
                ],
                "invalid value 'median'",
            ),
            (
                vec![
                    "weights",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--model",
                    "tiny",
                    "--weights",
                    s(&missing),
                ],
                "no-such-dir",
            ),
            (
                vec![
                    "weights",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--rig",
                    s(&bad_rig),
                ],
                "rig.toml",
            ),
            (
                vec![
                    "relabel",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--horizon-points",
                    "0",
                ],
                "at least 1",
            ),
            (
                vec![
                    "relabel",
                    "--dataset",
                    data,
                    "--out",
                    out,
                    "--rig",
                    s(&bad_rig),
                ],
                "rig.toml",
            ),
            (vec!["relabel", "--out", out], "--dataset"),
        ];
        for (args, needle) in cases {
            let result = midmoe(&args, &[]);
            assert_clean_failure(&result, needle);
        }
    }
}
