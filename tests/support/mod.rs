//! What the CLI test files share: run the `midmoe` binary, read its stderr, check that it
//! failed cleanly (a failure exit code and an error naming the problem, never a panic).

use std::process::{Command, Output};

pub fn midmoe(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_midmoe"))
        .args(args)
        .output()
        .expect("the binary runs")
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

pub fn assert_clean_failure(out: &Output, needle: &str) {
    let err = stderr(out);
    assert!(!out.status.success(), "should fail: {err}");
    assert!(!err.contains("panicked"), "panicked: {err}");
    assert!(
        err.contains(needle),
        "error should mention {needle:?}: {err}"
    );
}
