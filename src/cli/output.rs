//! Every JSON and PNG file the commands write goes through one atomic writer
//! ([`midmoe_plot::write_atomic`]): a temporary sibling renamed over the target, so a failed
//! write leaves nothing half-written.

use std::path::Path;

use midmoe_plot::PlotError;
use serde::Serialize;

use super::CliError;

/// Why an output file was not written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("serialising JSON")]
    Json(#[source] serde_json::Error),
    #[error(transparent)]
    Plot(#[from] PlotError),
}

fn write_err(flag: &'static str, path: &Path) -> impl FnOnce(WriteError) -> CliError {
    let path = path.to_path_buf();
    move |source| CliError::Write { flag, path, source }
}

/// `value` as pretty JSON at `path` (given by `flag`), whole or not at all.
pub fn write_json(flag: &'static str, path: &Path, value: &impl Serialize) -> Result<(), CliError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(WriteError::Json)
        .map_err(write_err(flag, path))?;
    midmoe_plot::write_atomic(path, text.as_bytes())
        .map_err(WriteError::from)
        .map_err(write_err(flag, path))
}

/// A PNG drawn by midmoe-plot at `path` (given by `flag`): the drawing's error, named.
pub fn png_result(
    flag: &'static str,
    path: &Path,
    r: Result<(), PlotError>,
) -> Result<(), CliError> {
    r.map_err(WriteError::from).map_err(write_err(flag, path))
}

/// Refuses, before anything runs, an output path that cannot be written: a missing
/// directory or a directory in the file's place.
pub fn check_output(flag: &str, path: &Path) -> Result<(), CliError> {
    if path.is_dir() {
        return Err(CliError::Argument(format!(
            "{flag} {}: is a directory",
            path.display()
        )));
    }
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) if !dir.is_dir() => Err(CliError::Argument(format!(
            "{flag} {}: directory {} does not exist",
            path.display(),
            dir.display()
        ))),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_is_written_whole_or_not_at_all() {
        let dir = std::env::temp_dir().join(format!("midmoe-output-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.json");
        write_json("--json", &path, &serde_json::json!({"a": 1})).unwrap();
        let back: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(back["a"], 1);
        let missing = dir.join("no").join("b.json");
        let e = write_json("--json", &missing, &serde_json::json!({})).unwrap_err();
        assert!(
            matches!(&e, CliError::Write { path, .. } if *path == missing),
            "{e}"
        );
        assert!(e.to_string().contains("--json"), "{e}");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "only a.json");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
