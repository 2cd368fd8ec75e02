//! Generalisation suites, each cell the evaluation protocol of [`crate::eval`]: the
//! COLOSSEUM grid, every task under each perturbation factor (and none, and all at
//! once), and GemBench's four levels of held-out tasks.

use crate::Result;
use crate::eval::{Agent, Protocol, TaskResult, evaluate};
use bridgevla_sim::perturb::{Factor, Perturbation};
use bridgevla_sim::{Env, SimError, Task};
use serde::Serialize;
use std::collections::BTreeMap;

/// One cell: measured, or why the setting cannot apply to the task.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(untagged)]
pub enum Cell {
    Measured(TaskResult),
    NotApplicable { not_applicable: String },
}

impl Cell {
    pub fn success(&self) -> Option<f64> {
        match self {
            Self::Measured(r) => Some(r.success_mean),
            Self::NotApplicable { .. } => None,
        }
    }
}

/// `{"suite", "settings", "rows": {"<task>": {"<setting>": cell}}, "mean": {"<setting>": f},
/// "ratio": {"<setting>": f}}`: `mean` over the tasks a setting applies to, `ratio`
/// that mean over the same tasks' unperturbed mean.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SuiteReport {
    pub suite: String,
    pub settings: Vec<String>,
    pub rows: BTreeMap<String, BTreeMap<String, Cell>>,
    pub mean: BTreeMap<String, f64>,
    pub ratio: BTreeMap<String, f64>,
}

/// The settings of a COLOSSEUM run over `factors`: none, each factor, and (with more
/// than one) all of them at once.
pub fn colosseum_settings(factors: &[Factor]) -> Vec<Perturbation> {
    let mut settings = vec![Perturbation::None];
    settings.extend(factors.iter().map(|&f| Perturbation::Factors(vec![f])));
    if factors.len() > 1 {
        settings.push(match factors.len() == Factor::ALL.len() {
            true => Perturbation::All,
            false => Perturbation::Factors(factors.to_vec()),
        });
    }
    settings
}

/// Why `setting` cannot apply to `task` (tried on its first variation), if it cannot.
fn not_applicable(task: &Task, setting: &Perturbation) -> Result<Option<String>> {
    match Env::perturbed(task.name(), 0, 0, 16, setting) {
        Ok(_) => Ok(None),
        Err(SimError::Config(why)) if why.contains("cannot apply") => Ok(Some(why)),
        Err(e) => Err(e.into()),
    }
}

/// Runs `agent` on every task under every setting of `factors`: `protocol`'s episodes
/// per cell (its perturbation is replaced by each setting's). `progress` is called per
/// episode.
pub fn colosseum(
    agent: &Agent,
    tasks: &[&'static Task],
    factors: &[Factor],
    protocol: &Protocol,
    progress: &(dyn Fn() + Sync),
) -> Result<SuiteReport> {
    let settings = colosseum_settings(factors);
    let mut rows: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
    for setting in &settings {
        let mut runnable = Vec::new();
        for &task in tasks {
            match not_applicable(task, setting)? {
                Some(why) => {
                    let cell = Cell::NotApplicable {
                        not_applicable: why,
                    };
                    rows.entry(task.name().into())
                        .or_default()
                        .insert(setting.name(), cell);
                }
                None => runnable.push(task),
            }
        }
        let cell_protocol = Protocol {
            perturbation: setting.clone(),
            ..protocol.clone()
        };
        let report = evaluate(agent, &runnable, &cell_protocol, None, progress)?;
        for (task, result) in report.tasks {
            rows.entry(task)
                .or_default()
                .insert(setting.name(), Cell::Measured(result));
        }
    }
    let names: Vec<String> = settings.iter().map(Perturbation::name).collect();
    let (mean, ratio) = summarise(&rows, &names);
    Ok(SuiteReport {
        suite: "colosseum".into(),
        settings: names,
        rows,
        mean,
        ratio,
    })
}

/// Runs `agent` on GemBench's levels for a policy trained on `trained`
/// ([`bridgevla_sim::gembench_levels`]): each task of each level under `protocol`. The
/// settings are the levels that hold a task (`L1` ... `L4`); `ratio` is each level's
/// mean over level 1's.
pub fn gembench(
    agent: &Agent,
    trained: &[&'static Task],
    protocol: &Protocol,
    progress: &(dyn Fn() + Sync),
) -> Result<SuiteReport> {
    let mut rows: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
    let (mut settings, mut mean, mut ratio) = (Vec::new(), BTreeMap::new(), BTreeMap::new());
    for (k, level) in bridgevla_sim::gembench_levels(trained).iter().enumerate() {
        if level.is_empty() {
            continue;
        }
        let name = format!("L{}", k + 1);
        let report = evaluate(agent, level, protocol, None, progress)?;
        for (task, result) in report.tasks {
            let row = rows.entry(task).or_default();
            row.insert(name.clone(), Cell::Measured(result));
        }
        mean.insert(name.clone(), report.mean);
        if let Some(&first) = mean.get("L1").filter(|&&m| m > 0.0) {
            ratio.insert(name.clone(), report.mean / first);
        }
        settings.push(name);
    }
    Ok(SuiteReport {
        suite: "gembench".into(),
        settings,
        rows,
        mean,
        ratio,
    })
}

/// Each setting's mean success over the tasks it applies to, and that mean over the
/// same tasks' unperturbed one.
fn summarise(
    rows: &BTreeMap<String, BTreeMap<String, Cell>>,
    settings: &[String],
) -> (BTreeMap<String, f64>, BTreeMap<String, f64>) {
    let mut mean = BTreeMap::new();
    let mut ratio = BTreeMap::new();
    for setting in settings {
        let pairs: Vec<(f64, f64)> = rows
            .values()
            .filter_map(|row| Some((row.get(setting)?.success()?, row.get("none")?.success()?)))
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let n = pairs.len() as f64;
        let perturbed = pairs.iter().map(|p| p.0).sum::<f64>() / n;
        let plain = pairs.iter().map(|p| p.1).sum::<f64>() / n;
        mean.insert(setting.clone(), perturbed);
        if plain > 0.0 {
            ratio.insert(setting.clone(), perturbed / plain);
        }
    }
    (mean, ratio)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expert_passes_the_grid_and_doing_nothing_fails_it() {
        let tasks = vec![
            bridgevla_sim::task_by_name("push_buttons").unwrap(),
            bridgevla_sim::task_by_name("stack_blocks").unwrap(),
        ];
        let factors = [
            Factor::ManipObjColor,
            Factor::LightColor,
            Factor::DistractorObject,
        ];
        let protocol = Protocol::new(1, 1, 16);
        let expert = colosseum(&Agent::Expert, &tasks, &factors, &protocol, &|| {}).unwrap();
        assert_eq!(expert.settings.len(), 5, "none, three factors, all three");
        let push = &expert.rows["push_buttons"];
        assert!(
            matches!(&push["manip_obj_color"], Cell::NotApplicable { not_applicable } if not_applicable.contains("names")),
            "{push:?}"
        );
        for (setting, mean) in &expert.mean {
            assert_eq!(*mean, 1.0, "{setting}");
        }
        let noop = colosseum(&Agent::Noop, &tasks, &factors, &protocol, &|| {}).unwrap();
        assert!(noop.mean.values().all(|&m| m == 0.0), "{:?}", noop.mean);
        let json = serde_json::to_value(&expert).unwrap();
        assert_eq!(json["rows"]["stack_blocks"]["light_color"]["episodes"], 1);
        assert_eq!(json["ratio"]["light_color"], 1.0);
    }

    #[test]
    fn the_expert_passes_every_gembench_level_and_doing_nothing_fails_them() {
        let trained = [
            bridgevla_sim::task_by_name("push_buttons").unwrap(),
            bridgevla_sim::task_by_name("open_drawer").unwrap(),
        ];
        let protocol = Protocol::new(2, 1, 16);
        let expert = gembench(&Agent::Expert, &trained, &protocol, &|| {}).unwrap();
        assert_eq!(expert.settings, ["L1", "L2", "L3", "L4"]);
        assert_eq!(
            expert.rows["close_drawer"].keys().collect::<Vec<_>>(),
            ["L3"]
        );
        for (level, mean) in &expert.mean {
            assert_eq!(*mean, 1.0, "{level}");
        }
        let noop = gembench(&Agent::Noop, &trained, &protocol, &|| {}).unwrap();
        assert!(noop.mean.values().all(|&m| m == 0.0), "{:?}", noop.mean);
        assert!(noop.ratio.is_empty(), "no ratio over a level 1 of 0 %");
    }
}
