//! The episodes of a dataset, in natural name order, and which frames to plot.

use std::path::{Path, PathBuf};

use super::error::EvalError;

/// The episodes of `path`: every `*.hdf5` / `*.h5` in the directory in natural name order
/// (`episode_2` before `episode_10`), or `path` itself when it is a file.
pub(crate) fn list_episodes(path: &Path) -> Result<Vec<PathBuf>, EvalError> {
    let err = |why: String| EvalError::Dataset {
        path: path.to_path_buf(),
        why,
    };
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| err(e.to_string()))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| e == "hdf5" || e == "h5")
        })
        .collect();
    out.sort_by_cached_key(|p| natural_key(&p.file_name().unwrap_or_default().to_string_lossy()));
    if out.is_empty() {
        return Err(err("no .hdf5 episodes in the directory".into()));
    }
    Ok(out)
}

/// A name split into text and numbers, so numbers compare by value.
fn natural_key(name: &str) -> Vec<(String, u128)> {
    let mut key = Vec::new();
    let mut text = String::new();
    let mut chars = name.chars().peekable();
    while let Some(c) = chars.next() {
        if c.is_ascii_digit() {
            let mut n = u128::from(c as u8 - b'0');
            while let Some(d) = chars.peek().and_then(|d| d.to_digit(10)) {
                n = n.saturating_mul(10).saturating_add(u128::from(d));
                chars.next();
            }
            key.push((std::mem::take(&mut text), n));
        } else {
            text.push(c);
        }
    }
    key.push((text, 0));
    key
}

/// Frame indices to plot in an episode of `len` frames: `n` spread evenly, first and last
/// included.
pub(crate) fn plot_indices(len: usize, n: usize) -> Vec<usize> {
    match (len, n) {
        (0, _) | (_, 0) => Vec::new(),
        (_, 1) => vec![0],
        _ => {
            let mut v: Vec<usize> = (0..n).map(|k| k * (len - 1) / (n - 1)).collect();
            v.dedup();
            v
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{natural_key, plot_indices};

    #[test]
    fn episodes_sort_in_natural_order() {
        let mut names = vec![
            "episode_10.hdf5",
            "episode_2.hdf5",
            "episode_1.hdf5",
            "a.hdf5",
        ];
        names.sort_by_cached_key(|n| natural_key(n));
        assert_eq!(
            names,
            [
                "a.hdf5",
                "episode_1.hdf5",
                "episode_2.hdf5",
                "episode_10.hdf5"
            ]
        );
    }

    #[test]
    fn plot_frames_spread_over_the_episode() {
        assert_eq!(plot_indices(50, 3), vec![0, 24, 49]);
        assert_eq!(plot_indices(2, 3), vec![0, 1]);
        assert_eq!(plot_indices(10, 1), vec![0]);
        assert!(plot_indices(10, 0).is_empty());
        assert!(plot_indices(0, 3).is_empty());
    }
}
