//! `midmoe eval` end to end: bad arguments are clear errors; offline over the fixture
//! dataset (feature `hdf5`) the JSON holds every expert's SS and RI, SS equals the mean
//! adherence recomputed here from the models API and the seed's formulas, RI(0) is exactly
//! 1, RI(σ > 0) differs from 1 and is reproducible for a seed; a short closed-loop run
//! gives finite SS and RI; plots are valid PNGs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn midmoe(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_midmoe"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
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

/// The first (only) row of the table `--json` wrote.
fn read_json(path: &Path) -> serde_json::Value {
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 1);
    rows[0].clone()
}

#[test]
fn bad_arguments_are_clear_errors() {
    let out = midmoe(&["eval", "--model", "tiny", "--sigma=-0.1"]);
    assert_clean_failure(&out, "--sigma");
    let out = midmoe(&["eval", "--model", "tiny", "--sigma", "NaN"]);
    assert_clean_failure(&out, "--sigma");
    let out = midmoe(&["eval", "--model", "tiny", "--realisations", "0"]);
    assert_clean_failure(&out, "--realisations");
    let out = midmoe(&["eval", "--model", "tiny", "--dataset", "/no/such/dataset"]);
    assert_clean_failure(&out, "/no/such/dataset");
    let out = midmoe(&["eval", "--model", "tiny", "--duration", "0"]);
    assert_clean_failure(&out, "--duration");
    let out = midmoe(&["eval", "--model", "no-such-model"]);
    assert_clean_failure(&out, "no-such-model");
    let out = midmoe(&["eval", "--model", "tiny", "--json", "/no/such/dir/out.json"]);
    assert_clean_failure(&out, "/no/such/dir");
    let out = midmoe(&["eval", "--model", "tiny", "--label", "a", "--label", "b"]);
    assert_clean_failure(&out, "--label");
    let out = midmoe(&["eval", "--model", "tiny", "--lambda-depth", "NaN"]);
    assert_clean_failure(&out, "--lambda-depth");
    let out = midmoe(&["eval", "--model", "tiny", "--horizon-stride", "0"]);
    assert_clean_failure(&out, "--horizon-stride");
}

/// Every plot is a PNG that decodes, of the scaled-up camera frame's size.
fn check_pngs(report: &serde_json::Value, frame_h: usize, frame_w: usize) -> usize {
    let plots = report["plots"].as_array().unwrap();
    for p in plots {
        let path = p.as_str().unwrap();
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{path}");
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        let scale = 480usize.div_ceil(frame_w).clamp(1, 8);
        assert_eq!(
            (info.width as usize, info.height as usize),
            (frame_w * scale, frame_h * scale),
            "{path}"
        );
        // Not a blank canvas: the drawing changed pixels of more than one colour.
        let distinct: std::collections::HashSet<&[u8]> = buf.chunks(3).collect();
        assert!(distinct.len() > 4, "{path}: {} colours", distinct.len());
    }
    plots.len()
}

#[test]
fn closed_loop_short_run_gives_finite_ss_and_ri() {
    let dir = temp_dir("closed");
    let json = dir.join("eval.json");
    let plots = dir.join("plots");
    let out = midmoe(&[
        "eval",
        "--model",
        "tiny",
        "--duration",
        "2.5",
        "--camera-size",
        "48x64",
        "--expert-hz",
        "0",
        "--horizon-stride",
        "5",
        "--realisations",
        "1",
        "--json",
        json.to_str().unwrap(),
        "--plots",
        plots.to_str().unwrap(),
        "--plot-frames",
        "1",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("SS: Bounding Box"), "{stdout}");
    assert!(stdout.contains("SS: Trace 2D"), "{stdout}");
    let r = read_json(&json);
    assert_eq!(r["mode"], "closed_loop");
    let experts = r["experts"].as_array().unwrap();
    assert_eq!(experts.len(), 2);
    for e in experts {
        let ss = e["ss"].as_f64().unwrap_or(f64::NAN);
        assert!(ss.is_finite() && ss >= 0.0, "{e}");
        assert!(e["samples"].as_u64().unwrap() > 0, "{e}");
    }
    let ri = r["robustness"]["ri"].as_f64().unwrap();
    assert!(ri.is_finite() && ri > 0.0, "{ri}");
    assert_eq!(r["runs"].as_array().unwrap().len(), 2);
    assert_eq!(check_pngs(&r, 48, 64), 2);
}

#[cfg(feature = "hdf5")]
mod offline {
    use super::*;
    use models::config::{ModelConfig, RepresentationKind};
    use models::geometry::{ArmSide, Horizon, RigConfig, TracePoint, achieved_trace};
    use models::policy::{Frame, Policy, policy_spec};
    use models::representation::Representation;
    use models::weights::WeightSet;
    use runtime::observe::Episode;

    fn dataset() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/aloha_small")
    }

    /// The fixture's readable episodes, in name order (the truncated one left out).
    fn episodes() -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dataset())
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "hdf5"))
            .filter(|p| Episode::open(p).is_ok())
            .collect();
        v.sort();
        assert!(v.len() >= 2, "{v:?}");
        v
    }

    fn eval(extra: &[&str], json: &Path) -> serde_json::Value {
        let ds = dataset();
        let mut args = vec![
            "eval",
            "--model",
            "tiny",
            "--dataset",
            ds.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let out = midmoe(&args);
        assert!(out.status.success(), "{}", stderr(&out));
        read_json(json)
    }

    fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    }

    /// The seed's formulas, written out here (normalised coordinates): the smallest
    /// distance from any point of τ to any of the box's four corners.
    fn bbox_adherence(min: [f32; 2], max: [f32; 2], tau: &[TracePoint]) -> f32 {
        let corners = [
            [min[0], min[1]],
            [min[0], max[1]],
            [max[0], min[1]],
            [max[0], max[1]],
        ];
        tau.iter()
            .flat_map(|p| corners.iter().map(move |c| dist(p.uv.to_array(), *c)))
            .fold(f32::INFINITY, f32::min)
    }

    /// The mean distance between corresponding points.
    fn trace_adherence(points: &[[f32; 2]], tau: &[TracePoint]) -> f32 {
        assert_eq!(points.len(), tau.len());
        points
            .iter()
            .zip(tau)
            .map(|(p, t)| dist(*p, t.uv.to_array()))
            .sum::<f32>()
            / points.len() as f32
    }

    #[test]
    fn ss_is_the_mean_adherence_recomputed_independently() {
        let dir = temp_dir("offline-ss");
        let r = eval(&["--realisations", "1"], &dir.join("eval.json"));
        assert_eq!(r["mode"], "offline");
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
        let mut parts = Policy::new(&cfg, &ws, &[], 0).unwrap().into_parts();
        let rig = RigConfig::aloha();
        let horizon = Horizon::SEED;
        let mut sums = vec![0.0f64; cfg.experts.len()];
        let mut count = 0u64;
        let mut tau = Vec::new();
        for path in episodes() {
            let ep = Episode::open(&path).unwrap();
            let (h, w) = ep.image_shape();
            let mut buf = vec![0u8; h * w * 3];
            for t in 0..ep.len() {
                for (j, runner) in parts.experts.iter_mut().enumerate() {
                    ep.read_frame(runner.camera(), t, &mut buf).unwrap();
                    runner
                        .run(&Frame {
                            data: &buf,
                            height: h,
                            width: w,
                        })
                        .unwrap();
                    let kind = cfg.experts[j].kind;
                    let rep = Representation::decode(kind, runner.head_output(), 1.0, 1.0).unwrap();
                    let mut best = f32::INFINITY;
                    for side in [ArmSide::Left, ArmSide::Right] {
                        let qpos = |k: usize| ep.qpos(k);
                        achieved_trace(
                            &rig,
                            "cam_high",
                            side,
                            qpos,
                            ep.len(),
                            t,
                            horizon,
                            &mut tau,
                        )
                        .unwrap();
                        let a = match (kind, rep) {
                            (RepresentationKind::Bbox2d, Representation::BoundingBox2D(b)) => {
                                bbox_adherence(b.min.to_array(), b.max.to_array(), &tau)
                            }
                            (RepresentationKind::Trace2d, Representation::Trace2D(tr)) => {
                                trace_adherence(&tr.points.map(|p| p.to_array()), &tau)
                            }
                            other => panic!("tiny has no {other:?}"),
                        };
                        best = best.min(a);
                    }
                    sums[j] += f64::from(best);
                }
                count += 1;
            }
        }
        let experts = r["experts"].as_array().unwrap();
        assert_eq!(experts.len(), cfg.experts.len());
        for (j, e) in experts.iter().enumerate() {
            assert_eq!(e["kind"], cfg.experts[j].kind.name());
            assert_eq!(e["samples"].as_u64().unwrap(), count, "{e}");
            let ss = e["ss"].as_f64().unwrap();
            let want = sums[j] / count as f64;
            assert!(
                (ss - want).abs() <= 1e-5 * want.max(1e-3),
                "expert {j}: SS {ss}, recomputed {want}"
            );
        }
        assert_eq!(r["frames"].as_u64().unwrap(), count);
        assert_eq!(r["episodes"].as_u64().unwrap(), episodes().len() as u64);
        // The corrupt episode is reported, not silently dropped.
        let skipped = r["skipped_episodes"].as_array().unwrap();
        assert_eq!(skipped.len(), 1, "{skipped:?}");
        assert!(skipped[0].as_str().unwrap().contains("episode_3_truncated"));
        let ri = r["robustness"]["ri"].as_f64().unwrap();
        assert!(ri.is_finite() && ri > 0.0);
    }

    #[test]
    fn ri_is_exactly_one_without_noise() {
        let dir = temp_dir("offline-sigma0");
        let r = eval(
            &["--sigma", "0", "--realisations", "2", "--stride", "3"],
            &dir.join("eval.json"),
        );
        let rob = &r["robustness"];
        assert_eq!(rob["ri"].as_f64().unwrap(), 1.0, "{rob}");
        let p0 = rob["p0"].as_f64().unwrap();
        assert!(p0 > 0.0 && p0 <= 1.0);
        for p in rob["perturbed"].as_array().unwrap() {
            assert_eq!(p.as_f64().unwrap(), p0);
        }
    }

    #[test]
    fn ri_moves_with_sigma_and_is_reproducible_for_a_seed() {
        let dir = temp_dir("offline-sigma");
        let args = [
            "--sigma",
            "0.5",
            "--realisations",
            "2",
            "--stride",
            "3",
            "--seed",
            "5",
        ];
        let a = eval(&args, &dir.join("a.json"));
        let b = eval(&args, &dir.join("b.json"));
        assert_eq!(a["robustness"], b["robustness"], "same seed, same RI");
        let ri = a["robustness"]["ri"].as_f64().unwrap();
        assert!(ri.is_finite() && ri != 1.0, "{ri}");
        let perturbed = a["robustness"]["perturbed"].as_array().unwrap();
        assert_ne!(perturbed[0], perturbed[1], "realisations differ in ε");
        let mut other = args;
        other[7] = "6";
        let c = eval(&other, &dir.join("c.json"));
        assert_ne!(a["robustness"]["perturbed"], c["robustness"]["perturbed"]);
        // SS does not depend on the probe.
        assert_eq!(a["experts"], c["experts"]);
    }

    #[test]
    fn several_models_make_one_row_each() {
        let dir = temp_dir("offline-rows");
        let tiny = std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/configs/tiny.toml"),
        )
        .unwrap();
        let concat = dir.join("tiny_concat.toml");
        std::fs::write(
            &concat,
            tiny.replace("fusion = \"moe\"", "fusion = \"concat\""),
        )
        .unwrap();
        let json = dir.join("eval.json");
        let ds = dataset();
        let out = midmoe(&[
            "eval",
            "--dataset",
            ds.to_str().unwrap(),
            "--model",
            "tiny",
            "--model",
            concat.to_str().unwrap(),
            "--label",
            "MoE",
            "--label",
            "Concatenation",
            "--stride",
            "20",
            "--realisations",
            "1",
            "--json",
            json.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", stderr(&out));
        let stdout = String::from_utf8_lossy(&out.stdout);
        let lines: Vec<&str> = stdout.lines().collect();
        assert!(
            lines[0].starts_with("Method") && lines[0].contains("SS: Trace 2D"),
            "{stdout}"
        );
        assert!(lines[2].starts_with("MoE "), "{stdout}");
        assert!(lines[3].starts_with("Concatenation "), "{stdout}");
        let table: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let rows = table["rows"].as_array().unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0]["label"], "MoE");
        assert_eq!(rows[1]["label"], "Concatenation");
        // The experts (and so SS) are the same networks: the fusion is downstream of them.
        assert_eq!(rows[0]["experts"], rows[1]["experts"]);
        assert_ne!(rows[0]["robustness"]["p0"], rows[1]["robustness"]["p0"]);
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

    /// The same evaluation on the WGSL backend (lavapipe here) agrees with the CPU's.
    #[test]
    fn wgpu_backend_agrees_with_the_cpu() {
        if !wgpu_adapter_or_skip("wgpu_backend_agrees_with_the_cpu") {
            return;
        }
        let dir = temp_dir("offline-wgpu");
        let args = ["--stride", "20", "--realisations", "1"];
        let cpu = eval(&args, &dir.join("cpu.json"));
        let mut gpu_args = args.to_vec();
        gpu_args.extend(["--backend", "wgpu"]);
        let gpu = eval(&gpu_args, &dir.join("gpu.json"));
        assert!(
            gpu["backend"].as_str().unwrap().starts_with("wgpu (on "),
            "{}",
            gpu["backend"]
        );
        let close = |a: &serde_json::Value, b: &serde_json::Value| {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            (a - b).abs() <= 1e-4 * a.abs().max(1e-3)
        };
        for (c, g) in cpu["experts"]
            .as_array()
            .unwrap()
            .iter()
            .zip(gpu["experts"].as_array().unwrap())
        {
            assert!(close(&c["ss"], &g["ss"]), "{c} vs {g}");
        }
        assert!(close(&cpu["robustness"]["p0"], &gpu["robustness"]["p0"]));
        assert!(close(&cpu["robustness"]["ri"], &gpu["robustness"]["ri"]));
    }

    #[test]
    fn plots_are_valid_pngs() {
        let dir = temp_dir("offline-plots");
        let plots = dir.join("plots");
        let r = eval(
            &[
                "--realisations",
                "1",
                "--stride",
                "5",
                "--plots",
                plots.to_str().unwrap(),
                "--plot-frames",
                "2",
            ],
            &dir.join("eval.json"),
        );
        let first = Episode::open(&episodes()[0]).unwrap();
        let (h, w) = first.image_shape();
        // Two frames of the first episode, one plot per expert.
        assert_eq!(check_pngs(&r, h, w), 4);
    }
}
