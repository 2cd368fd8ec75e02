//! Recorded evaluations read back with rerun's own decoder: one file per episode, each
//! holding what the crate's docs promise, one row per action on the `action` timeline.

use bridgevla_model::{BridgeVla, PromptTokenizer, preset, tokenizer::instruction_tokenizer};
use bridgevla_policy::Policy;
use bridgevla_record::{RerunRecorder, TIMELINE};
use bridgevla_sim::perturb::{Factor, Perturbation};
use bridgevla_sim::{CAMERA_NAMES, task_by_name};
use bridgevla_train::eval::{Agent, EvalReport, Protocol, evaluate};
use candle_core::Device;
use re_log_encoding::Decoder;
use re_sdk::log::{Chunk, LogMsg};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Rows per entity path, and whether every one of its temporal chunks is on the
/// actions' timeline.
fn entities(path: &Path) -> BTreeMap<String, (usize, bool)> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut found: BTreeMap<String, (usize, bool)> = BTreeMap::new();
    for message in Decoder::<LogMsg>::decode_eager(std::io::BufReader::new(file)).unwrap() {
        if let LogMsg::ArrowMsg(_, arrow) = message.unwrap() {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            let timed = chunk.is_static() || chunk.timelines().contains_key(&TIMELINE.into());
            let entry = found
                .entry(
                    chunk
                        .entity_path()
                        .to_string()
                        .trim_start_matches('/')
                        .to_string(),
                )
                .or_insert((0, true));
            entry.0 += chunk.num_rows();
            entry.1 &= timed;
        }
    }
    found
}

/// `entity` has `steps` rows, all on the actions' timeline.
fn assert_one_row_per_action(found: &BTreeMap<String, (usize, bool)>, entity: &str, steps: usize) {
    assert_eq!(
        found.get(entity),
        Some(&(steps, true)),
        "{entity}: {found:?}"
    );
}

/// `agent` on `task` under `protocol`, each episode recorded under `dir`.
fn recorded(
    agent: &Agent,
    task: &str,
    protocol: Protocol,
    dir: &Path,
) -> bridgevla_train::Result<EvalReport> {
    let protocol = Protocol {
        recorder: Some(Arc::new(RerunRecorder::new(dir))),
        ..protocol
    };
    let tasks = [task_by_name(task).unwrap()];
    evaluate(agent, &tasks, &protocol, None, &|| {})
}

#[test]
fn each_expert_episode_is_one_file_with_a_row_per_action() {
    let dir = tempfile::tempdir().unwrap();
    let protocol = Protocol::new(2, 1, 16);
    let report = recorded(&Agent::Expert, "open_drawer", protocol, dir.path()).unwrap();
    for record in &report.episodes {
        let file = format!("none/open_drawer/seed0_episode{:03}.rrd", record.episode);
        let found = entities(&dir.path().join(file));
        let steps = record.steps.len();
        assert!(steps > 1 && record.success);
        for camera in CAMERA_NAMES {
            for part in ["", "/image", "/image/rgb", "/image/depth"] {
                let entity = format!("world/cameras/{camera}{part}");
                assert_one_row_per_action(&found, &entity, steps);
            }
        }
        assert_eq!(found["world/cloud"], (steps, true));
        assert_eq!(found["world/action/point"], (steps, true));
        assert_eq!(found["world/expert/point"], (steps, true));
        assert_eq!(found["errors/position_m"], (steps, true));
        // The instruction, each action and the success check; after the last action.
        assert_eq!(found["log"], (steps + 2, true));
        assert_eq!(found["success"], (1, true));
        // The expert has no heatmaps to show.
        assert!(!found.keys().any(|k| k.starts_with("views/")), "{found:?}");
    }
}

#[test]
fn a_model_episode_shows_both_passes_under_its_setting() {
    let config = preset::preset("tiny").unwrap();
    let (model, _) = BridgeVla::random(&config, 0, &Device::Cpu, false).unwrap();
    let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
    let policy = Policy::new(model, tokenizer, &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let protocol = Protocol {
        perturbation: Perturbation::Factors(vec![Factor::TableColor]),
        ..Protocol::new(1, 1, 16)
    };
    let report = recorded(&Agent::Model(&policy), "push_buttons", protocol, dir.path()).unwrap();
    let steps = report.episodes[0].steps.len();
    let found = entities(
        &dir.path()
            .join("table_color/push_buttons/seed0_episode000.rrd"),
    );
    for pass in ["pass1", "pass2"] {
        for view in ["top", "front", "right"] {
            for layer in ["rgb", "heatmap"] {
                let entity = format!("views/{pass}/{view}/{layer}");
                assert_one_row_per_action(&found, &entity, steps);
            }
        }
    }
    assert_eq!(found["world/coarse"], (steps, true));
}

#[test]
fn a_folder_that_cannot_be_made_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("a_file");
    std::fs::write(&blocker, b"not a folder").unwrap();
    let protocol = Protocol::new(1, 1, 16);
    let error = recorded(&Agent::Noop, "open_drawer", protocol, &blocker).unwrap_err();
    assert!(error.to_string().contains("a_file"), "{error}");
}
