//! The command line's surface, pinned: every command's `--help` text and the JSON schema
//! (field names and JSON types, recursively) of every report a command writes, each
//! compared with a committed golden under `tests/golden/`. A change to either fails here
//! with a diff until it is accepted on purpose:
//!
//! ```text
//! MIDMOE_BLESS=1 cargo test --all-features --test cli_surface
//! ```
//!
//! rewrites the goldens from what the binary does now; review the diff and commit them.
//!
//! The command list comes from `midmoe --help` itself, so a new command without a golden
//! fails, and so does a golden left behind by a removed one.
//!
//! A schema golden is JSON: a scalar is its JSON type (`"integer"`, `"number"`,
//! `"string"`, `"boolean"`, `"null"`), or several joined by `|` where a field may be any
//! of them (`"integer|null"` for an optional count); an object lists its fields;
//! `{"*": S}` is a map whose keys depend on the data (experts, modules) and whose values
//! all have schema S (`{"*": null}`: only ever seen empty); `[S]` is an array of S, `[]`
//! an array only ever seen empty. A run that happens to leave a field null, or an array
//! empty, still fits the golden. Blessing keeps what the golden allows where the run
//! still fits it, so hand-written `|null`s and array element schemas survive a bless.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn golden_dir(kind: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(kind)
}

fn blessing() -> bool {
    std::env::var("MIDMOE_BLESS").is_ok_and(|v| v == "1")
}

const BLESS_HINT: &str = "if the change is intended, accept it with\n    MIDMOE_BLESS=1 cargo test --all-features --test cli_surface\nand commit the rewritten files under tests/golden/";

/// `midmoe ARGS`, its help laid out the same on every machine. Our clap has no
/// `wrap_help` feature: it never wraps and lays help out for 100 columns whatever the
/// terminal. Were the feature turned on, it would ask the terminal (stdout is a pipe
/// here, so none) and then `COLUMNS`: fixed at 100 too. Colour is off.
fn midmoe(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_midmoe"))
        .args(args)
        .env("COLUMNS", "100")
        .env_remove("LINES")
        .env("NO_COLOR", "1")
        .env_remove("CLICOLOR_FORCE")
        .output()
        .expect("the binary runs")
}

fn stdout_of(out: &Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).expect("UTF-8 output")
}

/// A line diff of `want` → `got` (longest common subsequence): `-` lines only in the
/// golden, `+` lines only in the output, a few unchanged lines around each change.
fn diff(want: &str, got: &str) -> String {
    let (a, b): (Vec<&str>, Vec<&str>) = (want.lines().collect(), got.lines().collect());
    let mut lcs = vec![vec![0usize; b.len() + 1]; a.len() + 1];
    for i in (0..a.len()).rev() {
        for j in (0..b.len()).rev() {
            lcs[i][j] = if a[i] == b[j] {
                lcs[i + 1][j + 1] + 1
            } else {
                lcs[i + 1][j].max(lcs[i][j + 1])
            };
        }
    }
    let mut lines: Vec<(char, &str)> = Vec::new();
    let (mut i, mut j) = (0, 0);
    while i < a.len() || j < b.len() {
        if i < a.len() && j < b.len() && a[i] == b[j] {
            lines.push((' ', a[i]));
            (i, j) = (i + 1, j + 1);
        } else if i < a.len() && (j == b.len() || lcs[i + 1][j] >= lcs[i][j + 1]) {
            lines.push(('-', a[i]));
            i += 1;
        } else {
            lines.push(('+', b[j]));
            j += 1;
        }
    }
    const CONTEXT: usize = 2;
    let near_change = |k: usize| {
        lines[k.saturating_sub(CONTEXT)..(k + CONTEXT + 1).min(lines.len())]
            .iter()
            .any(|(c, _)| *c != ' ')
    };
    let mut out = String::new();
    let mut skipped = false;
    for (k, (c, line)) in lines.iter().enumerate() {
        if near_change(k) {
            out.push_str(&format!("{c} {line}\n"));
            skipped = false;
        } else if !skipped {
            out.push_str("  …\n");
            skipped = true;
        }
    }
    out
}

/// Compares `got` with the golden file `path` (or, blessing, writes it there); returns
/// what is wrong, with the diff and how to bless.
fn compare_with_golden(path: &Path, got: &str) -> Result<(), String> {
    let want = std::fs::read_to_string(path).ok();
    if want.as_deref() == Some(got) {
        return Ok(());
    }
    if blessing() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, got).unwrap();
        eprintln!("blessed {}", path.display());
        return Ok(());
    }
    Err(match want {
        None => format!(
            "{}: no golden; the output is:\n{got}\n{BLESS_HINT}",
            path.display()
        ),
        Some(want) => format!(
            "{} differs from the output (- golden, + now):\n{}\n{BLESS_HINT}",
            path.display(),
            diff(&want, got)
        ),
    })
}

/// The subcommands `midmoe --help` lists, in its order.
fn subcommands(help: &str) -> Vec<String> {
    let commands: Vec<String> = help
        .lines()
        .skip_while(|l| l.trim_end() != "Commands:")
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        // A command's line starts two spaces in; a wrapped description would start further.
        .filter(|l| l.starts_with("  ") && !l.starts_with("   "))
        .filter_map(|l| l.split_whitespace().next().map(str::to_owned))
        .collect();
    assert!(
        commands.len() >= 10 && commands.iter().any(|c| c == "run"),
        "cannot find the command list in:\n{help}"
    );
    commands
}

#[test]
fn every_command_help_matches_its_golden() {
    let dir = golden_dir("help");
    let top = stdout_of(&midmoe(&["--help"]), "midmoe --help");
    let mut failures = Vec::new();
    let mut expected = BTreeSet::new();
    let mut check = |name: &str, text: &str| {
        let file = format!("{name}.txt");
        if let Err(e) = compare_with_golden(&dir.join(&file), text) {
            failures.push(e);
        }
        expected.insert(file);
    };
    check("midmoe", &top);
    // clap's own `help` command has no `--help` of its own (`midmoe help` is `--help`).
    for command in subcommands(&top).into_iter().filter(|c| c != "help") {
        let text = stdout_of(
            &midmoe(&[&command, "--help"]),
            &format!("midmoe {command} --help"),
        );
        check(&command, &text);
    }
    // A golden whose command is gone.
    for entry in std::fs::read_dir(&dir).into_iter().flatten() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        if !expected.contains(&name) {
            if blessing() {
                std::fs::remove_file(dir.join(&name)).unwrap();
                eprintln!("removed {name}: no such command");
            } else {
                failures.push(format!(
                    "{}: no command `{}` any more\n{BLESS_HINT}",
                    dir.join(&name).display(),
                    name.trim_end_matches(".txt")
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

/// The shape of a JSON value: see the module documentation.
#[derive(Debug, Clone, PartialEq)]
enum Schema {
    /// The JSON types a scalar may have.
    Scalar(BTreeSet<&'static str>),
    Object(BTreeMap<String, Schema>),
    /// Data-dependent keys, every value of this schema; `None`: only ever seen empty.
    Map(Option<Box<Schema>>),
    /// `None`: only ever seen empty.
    Array(Option<Box<Schema>>),
}

fn scalar(name: &'static str) -> Schema {
    Schema::Scalar(BTreeSet::from([name]))
}

const SCALARS: [&str; 5] = ["boolean", "integer", "null", "number", "string"];

impl Schema {
    /// The schema of `value`, whose objects at `maps` (paths as [`Schema::fit`] prints
    /// them) are maps. Array elements and map values are merged.
    fn of(value: &serde_json::Value, path: &str, maps: &[&str]) -> Self {
        use serde_json::Value;
        match value {
            Value::Null => scalar("null"),
            Value::Bool(_) => scalar("boolean"),
            Value::Number(n) if n.is_f64() => scalar("number"),
            Value::Number(_) => scalar("integer"),
            Value::String(_) => scalar("string"),
            Value::Array(items) => {
                let inner = format!("{path}[]");
                Schema::Array(
                    items
                        .iter()
                        .map(|v| Schema::of(v, &inner, maps))
                        .reduce(Schema::merge)
                        .map(Box::new),
                )
            }
            Value::Object(fields) if maps.contains(&path) => {
                let inner = format!("{path}/*");
                Schema::Map(
                    fields
                        .values()
                        .map(|v| Schema::of(v, &inner, maps))
                        .reduce(Schema::merge)
                        .map(Box::new),
                )
            }
            Value::Object(fields) => Schema::Object(
                fields
                    .iter()
                    .map(|(k, v)| (k.clone(), Schema::of(v, &format!("{path}/{k}"), maps)))
                    .collect(),
            ),
        }
    }

    /// Both shapes at once (elements of one array, values of one map).
    fn merge(self, other: Schema) -> Schema {
        match (self, other) {
            (Schema::Scalar(a), Schema::Scalar(b)) => Schema::Scalar(&a | &b),
            (Schema::Object(mut a), Schema::Object(b)) => {
                for (k, v) in b {
                    let merged = match a.remove(&k) {
                        Some(old) => old.merge(v),
                        None => v,
                    };
                    a.insert(k, merged);
                }
                Schema::Object(a)
            }
            (Schema::Map(a), Schema::Map(b)) => Schema::Map(merge_inner(a, b)),
            (Schema::Array(a), Schema::Array(b)) => Schema::Array(merge_inner(a, b)),
            (a, b) => panic!("one array or map holds both {a:?} and {b:?}"),
        }
    }

    /// Where `self` (a run's shape) does not fit `golden`, one line per place.
    fn fit(&self, golden: &Schema, path: &str, misfits: &mut Vec<String>) {
        let at = if path.is_empty() { "/" } else { path };
        match (self, golden) {
            (Schema::Scalar(got), Schema::Scalar(allowed)) => {
                if !got.is_subset(allowed) {
                    misfits.push(format!(
                        "{at}: {} where the golden allows {}",
                        join(got),
                        join(allowed)
                    ));
                }
            }
            (Schema::Object(got), Schema::Object(want)) => {
                for k in got.keys().filter(|k| !want.contains_key(*k)) {
                    misfits.push(format!("{path}/{k}: a new field"));
                }
                for (k, w) in want {
                    match got.get(k) {
                        Some(g) => g.fit(w, &format!("{path}/{k}"), misfits),
                        None => misfits.push(format!("{path}/{k}: missing")),
                    }
                }
            }
            (Schema::Map(got), Schema::Map(want)) => {
                fit_inner(got, want, &format!("{path}/*"), misfits);
            }
            (Schema::Array(got), Schema::Array(want)) => {
                fit_inner(got, want, &format!("{path}[]"), misfits);
            }
            (got, want) => misfits.push(format!(
                "{at}: {} where the golden has {}",
                got.kind(),
                want.kind()
            )),
        }
    }

    /// The new golden: `self` (a run's shape), keeping `old` wherever the run fits it.
    fn bless(self, old: Option<&Schema>) -> Schema {
        let Some(old) = old else { return self };
        match (self, old) {
            (Schema::Scalar(got), Schema::Scalar(allowed)) if got.is_subset(allowed) => {
                Schema::Scalar(allowed.clone())
            }
            (Schema::Object(got), Schema::Object(want)) => Schema::Object(
                got.into_iter()
                    .map(|(k, v)| {
                        let kept = v.bless(want.get(&k));
                        (k, kept)
                    })
                    .collect(),
            ),
            (Schema::Map(got), Schema::Map(want)) => Schema::Map(bless_inner(got, want)),
            (Schema::Array(got), Schema::Array(want)) => Schema::Array(bless_inner(got, want)),
            (got, _) => got,
        }
    }

    fn kind(&self) -> String {
        match self {
            Schema::Scalar(s) => join(s),
            Schema::Object(_) => "an object".into(),
            Schema::Map(_) => "a map".into(),
            Schema::Array(_) => "an array".into(),
        }
    }

    fn to_json(&self) -> serde_json::Value {
        use serde_json::Value;
        match self {
            Schema::Scalar(s) => Value::String(join(s)),
            Schema::Object(fields) => Value::Object(
                fields
                    .iter()
                    .map(|(k, v)| (k.clone(), v.to_json()))
                    .collect(),
            ),
            Schema::Map(None) => serde_json::json!({ "*": null }),
            Schema::Map(Some(v)) => serde_json::json!({ "*": v.to_json() }),
            Schema::Array(None) => Value::Array(Vec::new()),
            Schema::Array(Some(v)) => Value::Array(vec![v.to_json()]),
        }
    }

    fn from_json(value: &serde_json::Value, path: &str) -> Schema {
        use serde_json::Value;
        match value {
            Value::String(s) => Schema::Scalar(
                s.split('|')
                    .map(|t| {
                        *SCALARS
                            .iter()
                            .find(|n| **n == t)
                            .unwrap_or_else(|| panic!("golden {path}: unknown type {t:?}"))
                    })
                    .collect(),
            ),
            Value::Object(fields) if fields.len() == 1 && fields.contains_key("*") => {
                Schema::Map(match &fields["*"] {
                    Value::Null => None,
                    v => Some(Box::new(Schema::from_json(v, &format!("{path}/*")))),
                })
            }
            Value::Object(fields) => Schema::Object(
                fields
                    .iter()
                    .map(|(k, v)| (k.clone(), Schema::from_json(v, &format!("{path}/{k}"))))
                    .collect(),
            ),
            Value::Array(items) => match &items[..] {
                [] => Schema::Array(None),
                [item] => Schema::Array(Some(Box::new(Schema::from_json(
                    item,
                    &format!("{path}[]"),
                )))),
                _ => panic!("golden {path}: an array schema has one element"),
            },
            other => panic!("golden {path}: {other} is not a schema"),
        }
    }
}

/// The merged element (or value) schema of two arrays (or maps).
fn merge_inner(a: Option<Box<Schema>>, b: Option<Box<Schema>>) -> Option<Box<Schema>> {
    match (a, b) {
        (Some(a), Some(b)) => Some(Box::new(a.merge(*b))),
        (a, b) => a.or(b),
    }
}

/// [`Schema::fit`] for the elements (or values) of an array (or map): none always fit.
fn fit_inner(
    got: &Option<Box<Schema>>,
    want: &Option<Box<Schema>>,
    path: &str,
    misfits: &mut Vec<String>,
) {
    match (got, want) {
        (None, _) => {}
        (Some(_), None) => misfits.push(format!("{path}: where the golden has seen none")),
        (Some(got), Some(want)) => got.fit(want, path, misfits),
    }
}

/// [`Schema::bless`] for the elements (or values) of an array (or map).
fn bless_inner(got: Option<Box<Schema>>, old: &Option<Box<Schema>>) -> Option<Box<Schema>> {
    match got {
        None => old.clone(),
        Some(got) => Some(Box::new(got.bless(old.as_deref()))),
    }
}

fn join(types: &BTreeSet<&'static str>) -> String {
    types.iter().copied().collect::<Vec<_>>().join("|")
}

/// Checks the JSON file `report` (written by `what`) against the schema golden `name`;
/// `maps` are the paths of its data-keyed objects.
fn assert_schema(name: &str, what: &str, report: &Path, maps: &[&str]) {
    let text = std::fs::read_to_string(report)
        .unwrap_or_else(|e| panic!("{what} wrote no {}: {e}", report.display()));
    let value: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let got = Schema::of(&value, "", maps);
    let path = golden_dir("schema").join(format!("{name}.json"));
    let old = std::fs::read_to_string(&path)
        .ok()
        .map(|t| Schema::from_json(&serde_json::from_str(&t).expect("golden JSON"), ""));
    let pretty = |s: &Schema| serde_json::to_string_pretty(&s.to_json()).unwrap() + "\n";
    let mut misfits = Vec::new();
    match &old {
        Some(old) => got.fit(old, "", &mut misfits),
        None => misfits.push("no golden yet".into()),
    }
    if misfits.is_empty() {
        return;
    }
    let blessed = pretty(&got.bless(old.as_ref()));
    if blessing() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, blessed).unwrap();
        eprintln!("blessed {}", path.display());
        return;
    }
    let was = old.as_ref().map(pretty).unwrap_or_default();
    panic!(
        "the schema of {what}'s JSON does not fit {}:\n  {}\nthe golden blessing would write (- golden, + blessed):\n{}\n{BLESS_HINT}",
        path.display(),
        misfits.join("\n  "),
        diff(&was, &blessed)
    );
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midmoe-surface-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run_ok(args: &[&str]) {
    let out = midmoe(args);
    assert!(
        out.status.success(),
        "midmoe {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn run_report_schema_matches_its_golden() {
    let report = scratch("run").join("report.json");
    run_ok(&[
        "run",
        "--model",
        "tiny",
        "--camera-size",
        "96x128",
        "--duration",
        "1",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert_schema(
        "run_report",
        "midmoe run --report",
        &report,
        &["/experts", "/safety_by_kind"],
    );
}

#[test]
fn bench_json_schema_matches_its_golden() {
    let json = scratch("bench").join("bench.json");
    run_ok(&[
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
    assert_schema("bench", "midmoe bench --json", &json, &["/modules"]);
}

#[test]
fn system_bench_json_schema_matches_its_golden() {
    let json = scratch("bench-system").join("system.json");
    run_ok(&[
        "bench",
        "--system",
        "--model",
        "tiny",
        "--backend",
        "cpu",
        "--duration",
        "1",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_schema(
        "bench_system",
        "midmoe bench --system --json",
        &json,
        &["/modules"],
    );
}

#[test]
fn closed_loop_eval_json_schema_matches_its_golden() {
    let json = scratch("eval-closed").join("eval.json");
    run_ok(&[
        "eval",
        "--model",
        "tiny",
        "--duration",
        "1",
        "--camera-size",
        "48x64",
        "--realisations",
        "1",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_schema("eval_closed_loop", "midmoe eval --json", &json, &[]);
}

#[cfg(feature = "hdf5")]
#[test]
fn offline_eval_json_schema_matches_its_golden() {
    let json = scratch("eval-offline").join("eval.json");
    let dataset = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/aloha_small");
    run_ok(&[
        "eval",
        "--model",
        "tiny",
        "--dataset",
        dataset.to_str().unwrap(),
        "--realisations",
        "1",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_schema("eval_offline", "midmoe eval --dataset --json", &json, &[]);
}
