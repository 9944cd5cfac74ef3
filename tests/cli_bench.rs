//! `midmoe bench --system` and `midmoe bench --png`: the whole run time reported per
//! component (JSON with every component, ordered quantiles, a PNG that decodes), and bad
//! arguments refused before anything runs, leaving no file behind.

use models::config::ModelConfig;
use std::path::{Path, PathBuf};

mod support;
use support::{assert_clean_failure, midmoe, stderr};

/// A fresh, empty directory for one test.
fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-cli-bench-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// The PNG decodes, and the chart drew each of its bar colours (p50, p99, max) and, with
/// `histogram`, the histograms' colour.
fn assert_chart(path: &Path, histogram: bool) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size().expect("a buffer size")];
    let info = reader.next_frame(&mut buf).expect("a PNG frame");
    assert!(info.width > 100 && info.height > 100, "{info:?}");
    assert_eq!(info.color_type, png::ColorType::Rgb, "{info:?}");
    let pixels: Vec<[u8; 3]> = buf[..info.buffer_size()]
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    for colour in [[40, 90, 200], [240, 150, 30], [200, 40, 40]] {
        assert!(
            pixels.iter().filter(|p| **p == colour).count() > 50,
            "no bars of colour {colour:?} in {}",
            path.display()
        );
    }
    let histogram_pixels = pixels.iter().filter(|p| **p == [150, 190, 150]).count();
    assert_eq!(
        histogram_pixels > 50,
        histogram,
        "histogram pixels: {histogram_pixels} in {}",
        path.display()
    );
}

fn quantiles(doc: &serde_json::Value, name: &str) -> [f64; 3] {
    let m = &doc["modules"][name];
    ["p50_ms", "p99_ms", "max_ms"].map(|k| {
        m[k].as_f64()
            .unwrap_or_else(|| panic!("{name}.{k} is not a number: {doc}"))
    })
}

#[test]
fn system_bench_reports_every_component_as_json_and_png() {
    let dir = scratch("system");
    let (json, png) = (dir.join("system.json"), dir.join("system.png"));
    let out = midmoe(&[
        "bench",
        "--system",
        "--model",
        "tiny",
        "--backend",
        "cpu",
        "--duration",
        "2",
        "--json",
        json.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("component") && text.contains("ddim_step"),
        "{text}"
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(doc["model"], "tiny");
    assert_eq!(doc["backend"], "cpu");
    assert!(doc["threads"].as_u64().is_some_and(|t| t >= 1), "{doc}");

    let modules = doc["modules"].as_object().expect("modules");
    let experts = ModelConfig::load("tiny").unwrap().experts.len();
    let expert_rows = modules.keys().filter(|k| k.starts_with("expert.")).count();
    assert_eq!(expert_rows, experts, "one row per expert: {doc}");
    let fixed = [
        "trunks",
        "encoder_fusion_kv",
        "ddim_step",
        "policy",
        "control_tick_wall",
        "control_tick_cpu",
        "bus_cycle.left",
        "bus_cycle.right",
        "chunk_age",
    ];
    assert_eq!(modules.len(), experts + fixed.len(), "{doc}");
    for name in modules.keys() {
        let [p50, p99, max] = quantiles(&doc, name);
        assert!(
            p50.is_finite() && p99.is_finite() && max.is_finite(),
            "{name}: {doc}"
        );
        assert!(
            0.0 <= p50 && p50 <= p99 && p99 <= max,
            "{name}: {p50} {p99} {max}"
        );
        assert!(max > 0.0, "{name} was never measured: {doc}");
    }
    for name in fixed {
        assert!(modules.contains_key(name), "{name}: {doc}");
    }
    // A whole inference holds its DDIM steps: it cannot be faster than one of them.
    assert!(quantiles(&doc, "policy")[0] >= quantiles(&doc, "ddim_step")[0]);
    assert_chart(&png, true);
    assert_eq!(
        entries(&dir),
        ["system.json", "system.png"],
        "no temporary files left"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn module_bench_draws_its_png() {
    let dir = scratch("modules");
    let png = dir.join("modules.png");
    let out = midmoe(&[
        "bench",
        "--model",
        "tiny",
        "--backend",
        "cpu",
        "--runs",
        "2",
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_chart(&png, false);
    assert_eq!(entries(&dir), ["modules.png"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn system_bench_refuses_bad_arguments_and_writes_nothing() {
    let dir = scratch("bad");
    let json = dir.join("out.json");
    let json = json.to_str().unwrap();
    let system = |extra: &[&str]| {
        let mut args = vec!["bench", "--system", "--model", "tiny"];
        args.extend_from_slice(extra);
        midmoe(&args)
    };
    for duration in ["0", "-1", "nan", "inf"] {
        let out = system(&["--duration", duration, "--json", json]);
        assert_clean_failure(&out, "--duration");
    }
    let missing = dir.join("no-such-dir").join("x.json");
    let out = system(&["--duration", "1", "--json", missing.to_str().unwrap()]);
    assert_clean_failure(&out, "does not exist");
    // A bad PNG path stops the run before the (good) JSON path is written.
    let out = system(&[
        "--duration",
        "1",
        "--json",
        json,
        "--png",
        dir.to_str().unwrap(),
    ]);
    assert_clean_failure(&out, "is a directory");
    // --runs and --per-kernel belong to the per-module bench, --duration to --system.
    for flag in [&["--runs", "3"][..], &["--per-kernel"][..]] {
        let out = system(flag);
        assert_clean_failure(&out, flag[0]);
    }
    let out = midmoe(&["bench", "--model", "tiny", "--duration", "1"]);
    assert_clean_failure(&out, "--system");
    assert!(entries(&dir).is_empty(), "{:?}", entries(&dir));
    std::fs::remove_dir_all(&dir).unwrap();
}
