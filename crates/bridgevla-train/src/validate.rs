//! Offline validation: the policy's action at each keyframe of held-out demos against
//! the expert's, without the simulator. Where `eval` says *whether* an episode
//! succeeds, this says *which* step goes wrong and how: pass 1's and pass 2's position
//! error, the rotation error, the gripper and collision flags.
//!
//! [`grounding_accuracy`] does the same for stage 1: how often pass 1 finds the named
//! object of held-out labelled scenes.
//!
//! Each episode is replayed along its keyframe chain as the policy meets it at test
//! time: the first frame -> keyframe 1 -> keyframe 2 -> ..., each observation scored
//! against the next keyframe.

use crate::samples::{Dataset, Pair};
use crate::{Result, TrainError};
use bridgevla_data::fused_cloud;
use bridgevla_policy::Policy;
use bridgevla_sim::grounding::{GroundingObjects, grounding_scene};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;

/// One scored observation.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Scored {
    coarse_m: f32,
    fine_m: f32,
    rotation_deg: f32,
    gripper_ok: bool,
    collision_ok: bool,
    /// The final position is nearer another keyframe of the episode than the target.
    wrong_step: bool,
}

/// Errors at one keyframe of a task, over the validation episodes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct KeyframeStats {
    /// 1 for the first keyframe after the episode's start.
    pub keyframe: usize,
    pub samples: usize,
    /// Mean distance of pass 1's position (the zoom centre) to the target (mm).
    pub coarse_mm: f64,
    /// Mean distance of the final position to the target (mm).
    pub fine_mm: f64,
    /// Fraction of final positions within 1 cm of the target.
    pub within_1cm: f64,
    /// Mean angle between the predicted and the target rotation (degrees).
    pub rotation_deg: f64,
    pub gripper_accuracy: f64,
    pub collision_accuracy: f64,
    /// Fraction of final positions nearer another keyframe of the episode (or its start)
    /// than the target: the policy did some other step of the task.
    pub wrong_step: f64,
}

/// `{"tasks": {"<task>": [KeyframeStats, ...]}}`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ValidationReport {
    pub tasks: BTreeMap<String, Vec<KeyframeStats>>,
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { 0.0 } else { sum / n as f64 }
}

fn stats(keyframe: usize, scored: &[Scored]) -> KeyframeStats {
    let frac = |f: &dyn Fn(&Scored) -> bool| mean(scored.iter().map(|s| f64::from(u8::from(f(s)))));
    KeyframeStats {
        keyframe,
        samples: scored.len(),
        coarse_mm: mean(scored.iter().map(|s| 1e3 * f64::from(s.coarse_m))),
        fine_mm: mean(scored.iter().map(|s| 1e3 * f64::from(s.fine_m))),
        within_1cm: frac(&|s| s.fine_m <= 0.01),
        rotation_deg: mean(scored.iter().map(|s| f64::from(s.rotation_deg))),
        gripper_accuracy: frac(&|s| s.gripper_ok),
        collision_accuracy: frac(&|s| s.collision_ok),
        wrong_step: frac(&|s| s.wrong_step),
    }
}

/// Scores `policy` on every keyframe of every episode in `data` (instruction phrasing
/// 0). `done` is called after each observation.
pub fn validate(
    policy: &Policy,
    data: &Dataset,
    done: &(dyn Fn() + Sync),
) -> Result<ValidationReport> {
    // Per episode, where the gripper is at the start and at each keyframe.
    let stops: Vec<Vec<glam::Vec3>> = data
        .episodes
        .iter()
        .zip(&data.keyframes)
        .map(|(lazy, keys)| {
            std::iter::once(0)
                .chain(keys.iter().copied())
                .filter_map(|f| lazy.episode.frames.get(f))
                .map(|frame| frame.gripper_pose.translation)
                .collect()
        })
        .collect();
    // (keyframe number, pair) along each episode's chain from its first frame.
    let jobs: Vec<(usize, Pair)> = (0..data.episodes.len())
        .flat_map(|e| data.first_chain(e).into_iter().enumerate())
        .map(|(k, pair)| (k + 1, pair))
        .collect();
    if jobs.is_empty() {
        return Err(TrainError::Invalid(
            "the validation episodes have no keyframes".into(),
        ));
    }
    let bounds = policy.preparer.bounds;
    let scored = jobs
        .par_iter()
        .map(|&(k, pair)| {
            let sample = data.sample_pair(pair, 0, &bounds)?;
            let prediction =
                policy.act_on_cloud(sample.cloud, &sample.instruction, sample.state)?;
            let target = sample.target;
            let action = prediction.action;
            let fine_m = action.pose.translation.distance(target.pose.translation);
            let wrong_step = stops[pair.episode]
                .iter()
                .any(|p| action.pose.translation.distance(*p) < fine_m);
            done();
            Ok((
                data.episodes[pair.episode].episode.task.clone(),
                k,
                Scored {
                    coarse_m: prediction.coarse.0.distance(target.pose.translation),
                    fine_m,
                    rotation_deg: action
                        .pose
                        .rotation
                        .angle_between(target.pose.rotation)
                        .to_degrees(),
                    gripper_ok: action.gripper_open == target.gripper_open,
                    collision_ok: action.ignore_collisions == target.ignore_collisions,
                    wrong_step,
                },
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut grouped: BTreeMap<String, BTreeMap<usize, Vec<Scored>>> = BTreeMap::new();
    for (task, k, s) in scored {
        grouped
            .entry(task)
            .or_default()
            .entry(k)
            .or_default()
            .push(s);
    }
    Ok(ValidationReport {
        tasks: grouped
            .into_iter()
            .map(|(task, by_key)| {
                let rows = by_key.iter().map(|(k, s)| stats(*k, s)).collect();
                (task, rows)
            })
            .collect(),
    })
}

/// The names of the grounding accuracies in a run's `success.jsonl`: within 3 cm, and
/// nearest to the right object.
pub const GROUNDING_SERIES: [&str; 2] = ["grounding", "grounding_object"];
/// A grounding guess counts when it is this close to the named object's centre (m).
pub const GROUNDING_HIT_M: f32 = 0.03;

/// The simulator seed of held-out grounding scene `i` (training scenes draw 64-bit
/// seeds at random, so these are as good as unseen).
fn held_out_scene_seed(i: usize) -> u64 {
    0x6e0d_0000_0000_0000 | i as u64
}

/// How often the questions naming one colour (whose colour no other object in the
/// scene has) found the named object, and what the wrong guesses landed on.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ColourScore {
    pub asked: usize,
    pub right: usize,
    /// The colour of the object nearest each wrong guess ("gripper" for the gripper),
    /// with how often.
    pub mistaken_for: BTreeMap<String, usize>,
}

/// How well pass 1 finds named objects in held-out labelled scenes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct GroundingReport {
    pub scenes: usize,
    /// Found within [`GROUNDING_HIT_M`] of the named object's centre.
    pub hits: f64,
    /// The object nearest the guess is the named one (right object, however imprecise).
    pub right_object: f64,
    /// Mean distance of the guess to the named object's centre (mm).
    pub error_mm: f64,
    /// `right_object` over the questions whose colour no other object in the scene has
    /// (the colour word alone names the object), and how many of the scenes those are.
    pub right_object_unique_colour: f64,
    pub unique_colour_scenes: usize,
    /// The unique-colour questions by the colour they name: which colours the model
    /// knows and which it takes for which.
    pub by_colour: BTreeMap<String, ColourScore>,
}

impl GroundingReport {
    /// The colours found least often (at most `n`, worst first), each as
    /// "navy 7/12 (blue 3, purple 2)".
    pub fn weakest_colours(&self, n: usize) -> Vec<String> {
        let mut scores: Vec<_> = self.by_colour.iter().filter(|(_, s)| s.asked > 0).collect();
        scores.sort_by(|a, b| {
            let rate = |s: &ColourScore| s.right as f64 / s.asked as f64;
            rate(a.1).total_cmp(&rate(b.1)).then(a.0.cmp(b.0))
        });
        scores
            .into_iter()
            .take(n)
            .map(|(colour, s)| {
                let mut wrong: Vec<_> = s.mistaken_for.iter().collect();
                wrong.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
                let wrong: Vec<String> = wrong.iter().map(|(c, k)| format!("{c} {k}")).collect();
                if wrong.is_empty() {
                    format!("{colour} {}/{}", s.right, s.asked)
                } else {
                    format!("{colour} {}/{} ({})", s.right, s.asked, wrong.join(", "))
                }
            })
            .collect()
    }
}

/// One grounding question's outcome.
struct Question {
    /// Distance of the guess to the named object's centre (m).
    error_m: f32,
    /// The object nearest the guess is the named one.
    right: bool,
    /// Where the named colour is unique in the scene: it, and the colour of the object
    /// nearest the guess.
    unique_colour: Option<(&'static str, &'static str)>,
}

/// Asks about one object (in turn) in each of `scenes` held-out labelled scenes of
/// `objects`.
pub fn grounding_accuracy(
    policy: &Policy,
    scenes: usize,
    camera_size: usize,
    objects: GroundingObjects,
) -> Result<GroundingReport> {
    if scenes == 0 {
        return Err(TrainError::Invalid(
            "grounding accuracy needs at least one scene".into(),
        ));
    }
    let scored = (0..scenes)
        .into_par_iter()
        .map(|i| {
            let scene = grounding_scene(held_out_scene_seed(i), camera_size, objects)?;
            let asked = i % scene.objects.len();
            let centre = scene.objects[asked].centre;
            let colour = scene.objects[asked].colour;
            let unique_colour = colour.is_some()
                && scene.objects.iter().filter(|o| o.colour == colour).count() == 1;
            let found = policy
                .locate(fused_cloud(&scene.cameras)?, &scene.objects[asked].phrase)?
                .0;
            let nearest = scene
                .objects
                .iter()
                .enumerate()
                .min_by(|a, b| {
                    found
                        .distance(a.1.centre)
                        .total_cmp(&found.distance(b.1.centre))
                })
                .map_or(asked, |(k, _)| k);
            // A grocery item, named without a colour, is told by its noun.
            let of = |k: usize| scene.objects[k].colour.unwrap_or(scene.objects[k].noun);
            Ok(Question {
                error_m: found.distance(centre),
                right: nearest == asked,
                unique_colour: unique_colour.then(|| (of(asked), of(nearest))),
            })
        })
        .collect::<Result<Vec<Question>>>()?;
    let mut by_colour: BTreeMap<String, ColourScore> = BTreeMap::new();
    for q in &scored {
        let Some((named, nearest)) = q.unique_colour else {
            continue;
        };
        let score = by_colour.entry(named.to_string()).or_default();
        score.asked += 1;
        if q.right {
            score.right += 1;
        } else {
            *score.mistaken_for.entry(nearest.to_string()).or_default() += 1;
        }
    }
    let (asked, right) = by_colour
        .values()
        .fold((0, 0), |(a, r), s| (a + s.asked, r + s.right));
    Ok(GroundingReport {
        scenes,
        hits: mean(
            scored
                .iter()
                .map(|s| f64::from(u8::from(s.error_m <= GROUNDING_HIT_M))),
        ),
        right_object: mean(scored.iter().map(|s| f64::from(u8::from(s.right)))),
        error_mm: mean(scored.iter().map(|s| 1e3 * f64::from(s.error_m))),
        // The unique-colour totals are the sums of the per-colour counts.
        right_object_unique_colour: if asked == 0 {
            0.0
        } else {
            right as f64 / asked as f64
        },
        unique_colour_scenes: asked,
        by_colour,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_average_errors_and_count_hits() {
        let s = |fine_m: f32, gripper_ok: bool| Scored {
            coarse_m: 0.05,
            fine_m,
            rotation_deg: 10.0,
            gripper_ok,
            collision_ok: true,
            wrong_step: !gripper_ok,
        };
        let row = stats(2, &[s(0.005, true), s(0.02, false)]);
        assert_eq!(row.keyframe, 2);
        assert_eq!(row.samples, 2);
        assert!((row.coarse_mm - 50.0).abs() < 1e-6);
        assert!((row.fine_mm - 12.5).abs() < 1e-4);
        assert_eq!(row.within_1cm, 0.5);
        assert_eq!(row.gripper_accuracy, 0.5);
        assert_eq!(row.collision_accuracy, 1.0);
        assert_eq!(row.wrong_step, 0.5);
        assert!((row.rotation_deg - 10.0).abs() < 1e-9);
    }

    #[test]
    fn weakest_colours_come_first_with_what_they_were_taken_for() {
        let score = |asked, right, wrong: &[(&str, usize)]| ColourScore {
            asked,
            right,
            mistaken_for: wrong.iter().map(|&(c, k)| (c.to_string(), k)).collect(),
        };
        let report = GroundingReport {
            scenes: 30,
            hits: 0.5,
            right_object: 0.7,
            error_mm: 40.0,
            right_object_unique_colour: 0.7,
            unique_colour_scenes: 30,
            by_colour: BTreeMap::from([
                ("red".to_string(), score(10, 10, &[])),
                (
                    "navy".to_string(),
                    score(12, 7, &[("purple", 2), ("blue", 3)]),
                ),
                ("olive".to_string(), score(8, 7, &[("gripper", 1)])),
            ]),
        };
        assert_eq!(
            report.weakest_colours(2),
            ["navy 7/12 (blue 3, purple 2)", "olive 7/8 (gripper 1)"]
        );
        assert_eq!(report.weakest_colours(5).len(), 3);
    }
}

/// How well a checkpoint grounds held-out 2D records ([`bridgevla_data::grounding`]).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RecordReport {
    pub records: usize,
    /// The share whose heatmap peak falls inside one of the record's boxes.
    pub inside: f64,
    /// What the file held that could not be used, by reason.
    pub skipped: BTreeMap<String, usize>,
}

/// The share of `set`'s records whose heatmap peak (the image letterboxed to the
/// preset's view size) falls inside a target box.
pub fn record_accuracy(
    policy: &Policy,
    set: &bridgevla_data::grounding::GroundingSet,
) -> Result<RecordReport> {
    let size = policy.preparer.renderer.size();
    let hits = set
        .records
        .par_iter()
        .map(|r| {
            let view = bridgevla_data::grounding::letterbox(r, size)?;
            let (col, row) = policy.locate_in_image(&view.rgb, &r.prompt)?;
            Ok(view.inside(col, row))
        })
        .collect::<Result<Vec<bool>>>()?;
    Ok(RecordReport {
        records: hits.len(),
        inside: hits.iter().filter(|&&h| h).count() as f64 / hits.len().max(1) as f64,
        skipped: set.skipped.clone(),
    })
}
