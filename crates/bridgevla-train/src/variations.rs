//! Success in the variations a run's demos show against the others. With 3 demos a
//! task of six variations (six button colours, say) is evaluated mostly on variations
//! it never saw: there only what stage 1 grounded can name the object, and this split
//! says how much of a result is that.

use crate::Result;
use crate::config::Stage;
use crate::eval::EpisodeRecord;
use crate::samples::Dataset;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Per task, the variation indices of the demos a run trained on.
pub type TrainedVariations = BTreeMap<String, BTreeSet<usize>>;

/// The variations of the demos that the training run in `run` selected (the same
/// episodes `train` opens); `None` when `run` is not a fine-tuning run folder (a
/// checkpoint folder, a stage-1 run).
pub fn trained_variations(run: &Path) -> Result<Option<TrainedVariations>> {
    let Some(cfg) = crate::train::stored_config(run)? else {
        return Ok(None);
    };
    if cfg.stage != Stage::Actions {
        return Ok(None);
    }
    let roots: Vec<&Path> = std::iter::once(&cfg.data)
        .chain(&cfg.more_data)
        .map(PathBuf::as_path)
        .collect();
    let data = Dataset::open_roots(&roots, &cfg.tasks, cfg.demos)?;
    let mut seen = TrainedVariations::new();
    for e in data.episodes() {
        let task = seen.entry(e.episode.task.clone()).or_default();
        task.insert(e.episode.variation);
    }
    Ok(Some(seen))
}

/// Episodes and successes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Tally {
    pub episodes: usize,
    pub successes: usize,
}

impl Tally {
    fn add(&mut self, success: bool) {
        self.episodes += 1;
        self.successes += usize::from(success);
    }

    /// The success rate (0 of no episodes).
    pub fn rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
}

/// "71.7 % of 594": how `eval` and a recipe's summary word a tally.
impl std::fmt::Display for Tally {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.1} % of {}", 100.0 * self.rate(), self.episodes)
    }
}

/// A task's episodes in the variations its demos show and in the others.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct VariationSplit {
    pub seen: Tally,
    pub unseen: Tally,
}

/// Per task of `episodes`, success split by whether `trained` holds the variation.
pub fn split_by_variation(
    episodes: &[EpisodeRecord],
    trained: &TrainedVariations,
) -> BTreeMap<String, VariationSplit> {
    let mut split: BTreeMap<String, VariationSplit> = BTreeMap::new();
    for e in episodes {
        let task = split.entry(e.task.clone()).or_default();
        let shown = trained
            .get(&e.task)
            .is_some_and(|v| v.contains(&e.variation));
        let tally = if shown {
            &mut task.seen
        } else {
            &mut task.unseen
        };
        tally.add(e.success);
    }
    split
}

/// The tasks' tallies summed.
pub fn total(split: &BTreeMap<String, VariationSplit>) -> VariationSplit {
    let mut all = VariationSplit::default();
    for s in split.values() {
        for (sum, part) in [(&mut all.seen, s.seen), (&mut all.unseen, s.unseen)] {
            sum.episodes += part.episodes;
            sum.successes += part.successes;
        }
    }
    all
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use bridgevla_sim::demos::{GenSettings, generate};

    fn record(task: &str, variation: usize, success: bool) -> EpisodeRecord {
        EpisodeRecord {
            task: task.into(),
            seed: 0,
            episode: 0,
            variation,
            instruction: String::new(),
            success,
            steps: Vec::new(),
        }
    }

    #[test]
    fn episodes_split_by_the_variations_the_demos_show() {
        let trained = TrainedVariations::from([("push_buttons".into(), BTreeSet::from([0, 1]))]);
        let episodes = [
            record("push_buttons", 0, true),
            record("push_buttons", 1, false),
            record("push_buttons", 4, true),
            record("turn_tap", 0, false),
        ];
        let split = split_by_variation(&episodes, &trained);
        let buttons = split["push_buttons"];
        assert_eq!((buttons.seen.episodes, buttons.seen.successes), (2, 1));
        assert_eq!((buttons.unseen.episodes, buttons.unseen.successes), (1, 1));
        // A task the run never trained on has no seen variation.
        assert_eq!(split["turn_tap"].unseen.episodes, 1);
        let all = total(&split);
        assert_eq!((all.seen.episodes, all.unseen.episodes), (2, 2));
        assert_eq!(all.unseen.rate(), 0.5);
    }

    #[test]
    fn a_run_folder_names_the_variations_of_the_demos_it_selected() {
        let data = tempfile::tempdir().unwrap();
        let settings = GenSettings {
            seed: 0,
            image_size: 16,
            perturbation: Default::default(),
        };
        let task = bridgevla_sim::task_by_name("push_buttons").unwrap();
        generate(&[task], 3, &settings, data.path(), &|_, _| {}).unwrap();
        let run = tempfile::tempdir().unwrap();
        let mut cfg = TrainConfig::new(data.path().into(), vec!["push_buttons".into()], "tiny");
        cfg.demos = Some(2);
        let write = |cfg: &TrainConfig| {
            let text = serde_json::to_string(cfg).unwrap();
            std::fs::write(run.path().join("config.json"), text).unwrap();
        };
        write(&cfg);
        let seen = trained_variations(run.path()).unwrap().unwrap();
        // Episode i of `gen` is variation i (mod the task's count): two demos, two.
        assert_eq!(seen["push_buttons"], BTreeSet::from([0, 1]));
        cfg.stage = Stage::Grounding;
        write(&cfg);
        assert_eq!(trained_variations(run.path()).unwrap(), None);
        assert_eq!(trained_variations(data.path()).unwrap(), None);
    }
}
