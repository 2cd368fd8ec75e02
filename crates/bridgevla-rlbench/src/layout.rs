//! Where RLBench's episodes are. Two layouts, under one folder per task:
//!
//! ```text
//! <task>/all_variations/episodes/episode<N>/   PerAct's generator: variation_number.pkl
//!                                              and variation_descriptions.pkl per episode
//! <task>/variation<K>/episodes/episode<N>/     upstream RLBench: variation_descriptions.pkl
//!                                              in variation<K>/
//! ```
//!
//! Each episode folder holds `low_dim_obs.pkl` and `<camera>_{rgb,depth,mask}/<i>.png`.

use crate::{Result, RlbenchError};
use bridgevla_geom::WithPath;
use std::path::{Path, PathBuf};

pub const LOW_DIM_PICKLE: &str = "low_dim_obs.pkl";
pub const VARIATION_NUMBER: &str = "variation_number.pkl";
pub const VARIATION_DESCRIPTIONS: &str = "variation_descriptions.pkl";

/// One episode folder of an RLBench dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceEpisode {
    pub task: String,
    /// The `episode<N>` folder.
    pub dir: PathBuf,
    /// `N`.
    pub number: usize,
    /// `K` of upstream's `variation<K>` folder; PerAct's layout reads it from the episode.
    pub variation: Option<usize>,
    /// Where `variation_descriptions.pkl` is.
    pub descriptions: PathBuf,
}

impl SourceEpisode {
    /// The folder relative to the dataset root, as import records it.
    pub fn relative(&self, root: &Path) -> String {
        self.dir
            .strip_prefix(root)
            .unwrap_or(&self.dir)
            .to_string_lossy()
            .into_owned()
    }
}

/// `prefix<N>` -> `N`.
fn numbered(name: &str, prefix: &str) -> Option<usize> {
    let digits = name.strip_prefix(prefix)?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The sub-folders of `dir` named `prefix<N>`, by `N`.
fn numbered_dirs(dir: &Path, prefix: &str) -> Result<Vec<(usize, PathBuf)>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).with_path(dir)? {
        let entry = entry.with_path(dir)?;
        let name = entry.file_name();
        if let Some(n) = name.to_str().and_then(|n| numbered(n, prefix))
            && entry.path().is_dir()
        {
            found.push((n, entry.path()));
        }
    }
    found.sort();
    Ok(found)
}

/// The episodes of one task folder, PerAct's layout first, then each variation's.
fn task_episodes(task: &str, dir: &Path) -> Result<Vec<SourceEpisode>> {
    let mut episodes = Vec::new();
    let all = dir.join("all_variations").join("episodes");
    if all.is_dir() {
        for (number, dir) in numbered_dirs(&all, "episode")? {
            episodes.push(SourceEpisode {
                task: task.to_string(),
                descriptions: dir.join(VARIATION_DESCRIPTIONS),
                dir,
                number,
                variation: None,
            });
        }
    }
    for (variation, vdir) in numbered_dirs(dir, "variation")? {
        let eps = vdir.join("episodes");
        if !eps.is_dir() {
            continue;
        }
        for (number, dir) in numbered_dirs(&eps, "episode")? {
            episodes.push(SourceEpisode {
                task: task.to_string(),
                descriptions: vdir.join(VARIATION_DESCRIPTIONS),
                dir,
                number,
                variation: Some(variation),
            });
        }
    }
    Ok(episodes)
}

/// Every episode under `root`, task by task in name order, of the named `tasks` (all
/// task folders when `None`). A named task without a folder, or no episode at all, is
/// an error.
pub fn find_episodes(root: &Path, tasks: Option<&[String]>) -> Result<Vec<SourceEpisode>> {
    if !root.is_dir() {
        return Err(RlbenchError::invalid(root, "not a folder"));
    }
    let names: Vec<String> = match tasks {
        Some(tasks) => tasks.to_vec(),
        None => {
            let mut names = Vec::new();
            for entry in std::fs::read_dir(root).with_path(root)? {
                let entry = entry.with_path(root)?;
                if entry.path().is_dir()
                    && let Some(name) = entry.file_name().to_str()
                {
                    names.push(name.to_string());
                }
            }
            names.sort();
            names
        }
    };
    let mut episodes = Vec::new();
    for task in &names {
        let dir = root.join(task);
        if !dir.is_dir() {
            return Err(RlbenchError::invalid(
                &dir,
                format!("no folder for task {task:?}"),
            ));
        }
        episodes.extend(task_episodes(task, &dir)?);
    }
    if episodes.is_empty() {
        return Err(RlbenchError::invalid(
            root,
            "no RLBench episodes: expected <task>/all_variations/episodes/episode<N>/ \
             or <task>/variation<K>/episodes/episode<N>/",
        ));
    }
    Ok(episodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbered_names_need_digits_only() {
        assert_eq!(numbered("episode12", "episode"), Some(12));
        assert_eq!(numbered("episode", "episode"), None);
        assert_eq!(numbered("episode1b", "episode"), None);
        assert_eq!(numbered("variation3", "episode"), None);
    }

    #[test]
    fn both_layouts_are_found_in_order() {
        let root = tempfile::tempdir().unwrap();
        for d in [
            "a/all_variations/episodes/episode10",
            "a/all_variations/episodes/episode2",
            "a/variation1/episodes/episode0",
            "a/variation0/episodes/episode0",
            "b/variation0/episodes/episode0",
            "b/variation0/episodes/not_an_episode",
        ] {
            std::fs::create_dir_all(root.path().join(d)).unwrap();
        }
        let found = find_episodes(root.path(), None).unwrap();
        let names: Vec<String> = found.iter().map(|e| e.relative(root.path())).collect();
        assert_eq!(
            names,
            [
                "a/all_variations/episodes/episode2",
                "a/all_variations/episodes/episode10",
                "a/variation0/episodes/episode0",
                "a/variation1/episodes/episode0",
                "b/variation0/episodes/episode0",
            ]
        );
        assert_eq!(found[3].variation, Some(1));
        assert!(
            found[3]
                .descriptions
                .ends_with("a/variation1/variation_descriptions.pkl")
        );
        let only_b = find_episodes(root.path(), Some(&["b".to_string()])).unwrap();
        assert_eq!(only_b.len(), 1);
        let err = find_episodes(root.path(), Some(&["c".to_string()])).unwrap_err();
        assert!(
            err.to_string().contains("no folder for task \"c\""),
            "{err}"
        );
    }
}
