//! `bridgevla eval --suite colosseum|gembench`: the perturbation grid or GemBench's
//! levels, as a table on the terminal, a JSON and a heat-table picture.

use anyhow::{Context, Result};
use bridgevla_sim::perturb::Factor;
use bridgevla_train::eval::{Agent, Protocol};
use bridgevla_train::suite::{SuiteReport, colosseum, colosseum_settings, gembench};
use std::path::Path;

/// `--factors a,b` (every factor when absent).
pub fn parse_factors(list: Option<&str>) -> Result<Vec<Factor>> {
    match list {
        None | Some("all") => Ok(Factor::ALL.to_vec()),
        Some(list) => Ok(list
            .split(',')
            .map(|name| name.trim().parse::<Factor>())
            .collect::<Result<_, _>>()?),
    }
}

pub fn run_colosseum(
    agent: &Agent,
    tasks: &[&'static bridgevla_sim::Task],
    factors: &[Factor],
    protocol: &Protocol,
    json: Option<&Path>,
) -> Result<()> {
    let settings = colosseum_settings(factors).len();
    let total = (tasks.len() * settings * protocol.episodes * protocol.seeds) as u64;
    let pb =
        crate::train_cmds::bar("{spinner} colosseum [{bar:30}] {pos}/{len} episodes ETA {eta}")?;
    pb.set_length(total);
    let report = colosseum(agent, tasks, factors, protocol, &|| pb.inc(1))?;
    pb.finish_and_clear();
    report_out(&report, json)
}

/// GemBench's levels for a policy trained on `trained`.
pub fn run_gembench(
    agent: &Agent,
    trained: &[&'static bridgevla_sim::Task],
    protocol: &Protocol,
    json: Option<&Path>,
) -> Result<()> {
    let levels = bridgevla_sim::gembench_levels(trained);
    let total = levels.iter().map(Vec::len).sum::<usize>() * protocol.episodes * protocol.seeds;
    let pb =
        crate::train_cmds::bar("{spinner} gembench [{bar:30}] {pos}/{len} episodes ETA {eta}")?;
    pb.set_length(total as u64);
    let report = gembench(agent, trained, protocol, &|| pb.inc(1))?;
    pb.finish_and_clear();
    report_out(&report, json)
}

/// The table on the terminal, and with `json` the JSON and its heat table beside it.
fn report_out(report: &SuiteReport, json: Option<&Path>) -> Result<()> {
    print_table(report);
    if let Some(path) = json {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
        crate::write_json(path, report)?;
        let picture = path.with_extension("png");
        heat_table(report, &picture)?;
        println!("results -> {} and {}", path.display(), picture.display());
    }
    Ok(())
}

/// Success per setting (rows) and task (columns would not fit a terminal).
fn print_table(report: &SuiteReport) {
    println!("{:<22} {:>8} {:>8}  n/a", "setting", "success", "ratio");
    for setting in &report.settings {
        let na = report
            .rows
            .values()
            .filter(|row| row.get(setting).is_some_and(|c| c.success().is_none()))
            .count();
        let mean = report
            .mean
            .get(setting)
            .map_or("-".into(), |m| format!("{:.1}%", 100.0 * m));
        let ratio = report
            .ratio
            .get(setting)
            .map_or("-".into(), |r| format!("{r:.2}"));
        println!("{setting:<22} {mean:>8} {ratio:>8}  {na}");
    }
}

fn heat_table(report: &SuiteReport, path: &Path) -> Result<()> {
    let mut rows: Vec<(String, Vec<Option<f64>>)> = report
        .rows
        .iter()
        .map(|(task, row)| {
            let cells = report
                .settings
                .iter()
                .map(|s| row.get(s).and_then(|c| c.success()));
            (task.clone(), cells.collect())
        })
        .collect();
    let mean = report.settings.iter().map(|s| report.mean.get(s).copied());
    rows.push(("mean".into(), mean.collect()));
    let title = format!("{}: success per task and setting", report.suite);
    bridgevla_train::plot::heat_table(path, &title, &report.settings, &rows)
        .with_context(|| format!("cannot draw {}", path.display()))
}
