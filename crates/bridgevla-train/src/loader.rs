//! The data loader: the batch of each step, made on worker threads and handed to the
//! training loop in step order. The batch of step `s` depends only on the run seed and
//! `s`, so a resumed run sees exactly the data the uninterrupted run would have, whatever
//! the number of workers.

use crate::colour_swap::ColourSwap;
use crate::config::{GROUNDING_CAMERA_SIZE, TrainConfig};
use crate::inputs::{Batch, GroundingBatch, GroundingInputs, Inputs, Preparer};
use crate::samples::Dataset;
use crate::{Result, TrainError};
use bridgevla_data::fused_cloud;
use bridgevla_data::grounding::GroundingSet;
use bridgevla_geom::WorldPoint;
use bridgevla_sim::grounding::grounding_scene;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, sync_channel};
use std::thread::Scope;

/// Salts the run seed for the colour swap's random stream.
const COLOUR_SWAP_STREAM: u64 = 0xc010_0125;

fn mix(seed: u64, step: usize, item: usize) -> u64 {
    let mut z = seed
        ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (item as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The inputs of item `item` of step `step`: a task drawn uniformly, then a pair of it
/// (as `cfg.keyframe_sampling` says).
fn make_item(
    data: &Dataset,
    prep: &Preparer,
    cfg: &TrainConfig,
    step: usize,
    item: usize,
) -> Result<Inputs> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, step, item));
    let task = rng.random_range(0..data.by_task.len());
    let pair = data.draw(task, cfg.keyframe_sampling, &mut rng);
    let mut sample = data.sample_pair(pair, rng.random_range(0..16), &prep.bounds)?;
    if let Some(share) = cfg.colour_swap {
        // Its own stream: the samples and their rigid transforms stay those of the same
        // run without the swap.
        let mut swap_rng =
            ChaCha8Rng::seed_from_u64(mix(cfg.seed ^ COLOUR_SWAP_STREAM, step, item));
        if swap_rng.random_bool(share) {
            ColourSwap::benchmark().apply(&mut sample, &mut swap_rng);
        }
    }
    Inputs::training(prep, &sample, &cfg.augmentation(), rng.random())
}

/// Objects asked about per grounding scene in one batch: the same views with different
/// phrases and targets make the words matter (and a scene costs more to make than a
/// sample).
const OBJECTS_PER_SCENE: usize = 4;

/// The grounding items of step `step`: fresh labelled scenes, up to
/// [`OBJECTS_PER_SCENE`] of each one's objects, each with its own augmentation.
fn grounding_items(
    prep: &Preparer,
    cfg: &TrainConfig,
    step: usize,
) -> Result<Vec<GroundingInputs>> {
    let mut items = Vec::with_capacity(cfg.batch);
    let mut scene_index = 0;
    while items.len() < cfg.batch {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, step, scene_index));
        scene_index += 1;
        let scene = grounding_scene(rng.random(), GROUNDING_CAMERA_SIZE, cfg.grounding_objects)?;
        let cloud = fused_cloud(&scene.cameras)?;
        let mut objects: Vec<_> = scene.objects.iter().collect();
        objects.shuffle(&mut rng);
        let take = OBJECTS_PER_SCENE.min(cfg.batch - items.len());
        for object in objects.into_iter().take(take) {
            items.push(GroundingInputs::of_scene(
                prep,
                &cloud,
                WorldPoint(object.centre),
                &object.phrase,
                rng.random(),
            )?);
        }
    }
    Ok(items)
}

/// The items of a grounding step made of 2D records: `cfg.batch` of them, drawn with
/// replacement.
fn record_items(
    records: &GroundingSet,
    prep: &Preparer,
    cfg: &TrainConfig,
    step: usize,
) -> Result<Vec<GroundingInputs>> {
    (0..cfg.batch)
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, step, i));
            let record = &records.records[rng.random_range(0..records.records.len())];
            GroundingInputs::of_record(prep, record)
        })
        .collect()
}

/// Whether grounding step `step` is made of 2D records rather than generated scenes.
fn uses_records(cfg: &TrainConfig, step: usize) -> bool {
    let share = cfg.records_share();
    let draw = mix(cfg.seed ^ 0x5eed, step, usize::MAX) as f64 / u64::MAX as f64;
    share >= 1.0 || draw < share
}

/// One step's batch.
pub(crate) enum Work {
    Actions(Batch),
    Grounding(GroundingBatch),
}

/// What batches are made of: demos (`None` only in stage 1, which never reads them) and
/// the 2D grounding records, if any.
#[derive(Clone, Copy)]
pub(crate) struct Sources<'a> {
    pub demos: Option<&'a Dataset>,
    pub records: Option<&'a GroundingSet>,
}

/// The batch of step `step`.
fn make_batch(sources: Sources, prep: &Preparer, cfg: &TrainConfig, step: usize) -> Result<Work> {
    match (sources.demos, sources.records) {
        (Some(data), _) if !cfg.is_grounding_step(step) => {
            let items = (0..cfg.batch)
                .map(|i| make_item(data, prep, cfg, step, i))
                .collect::<Result<Vec<_>>>()?;
            Ok(Work::Actions(Batch::stack(&items)?))
        }
        (_, Some(records)) if uses_records(cfg, step) => Ok(Work::Grounding(
            GroundingBatch::stack(&record_items(records, prep, cfg, step)?)?,
        )),
        _ => Ok(Work::Grounding(GroundingBatch::stack(&grounding_items(
            prep, cfg, step,
        )?)?)),
    }
}

/// Batches of steps `first..cfg.steps`, made by `cfg.workers` threads of `scope` and
/// returned in step order.
pub(crate) struct Loader {
    rx: Receiver<(usize, Result<Work>)>,
    /// Batches that arrived before their turn.
    waiting: BTreeMap<usize, Result<Work>>,
}

impl Loader {
    /// Starts the workers; they stop when the loader is dropped.
    pub(crate) fn spawn<'scope>(
        scope: &'scope Scope<'scope, '_>,
        sources: Sources<'scope>,
        prep: &'scope Preparer,
        cfg: &'scope TrainConfig,
        first: usize,
    ) -> Self {
        let workers = cfg.workers.max(1);
        let (tx, rx) = sync_channel::<(usize, Result<Work>)>(2 * workers);
        for w in 0..workers {
            let tx = tx.clone();
            scope.spawn(move || {
                for step in (first + w..cfg.steps).step_by(workers) {
                    if tx
                        .send((step, make_batch(sources, prep, cfg, step)))
                        .is_err()
                    {
                        break;
                    }
                }
            });
        }
        Self {
            rx,
            waiting: BTreeMap::new(),
        }
    }

    /// The batch of `step` (the next one the loop needs).
    pub(crate) fn batch(&mut self, step: usize) -> Result<Work> {
        loop {
            if let Some(batch) = self.waiting.remove(&step) {
                return batch;
            }
            let (s, batch) = self
                .rx
                .recv()
                .map_err(|_| TrainError::Invalid("the data loaders stopped early".into()))?;
            self.waiting.insert(s, batch);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_model::PromptTokenizer;
    use bridgevla_model::preset::preset;
    use bridgevla_model::tokenizer::instruction_tokenizer;
    use bridgevla_sim::demos::{GenSettings, generate_episode};
    use bridgevla_sim::task_by_name;
    use candle_core::Device;

    /// With the colour swap a step's items are the same samples under the same rigid
    /// transforms as without it; only some colours and the colour words differ.
    #[test]
    fn the_colour_swap_changes_colours_and_words_alone() {
        let tmp = tempfile::tempdir().unwrap();
        let settings = GenSettings {
            seed: 0,
            image_size: 32,
            perturbation: Default::default(),
        };
        let task = task_by_name("stack_blocks").unwrap();
        generate_episode(task, 0, &settings, tmp.path()).unwrap();
        let tasks = vec![task.name().to_string()];
        let data = Dataset::open(tmp.path(), &tasks, None).unwrap();
        let config = preset("tiny").unwrap();
        let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
        let prep = Preparer::new(&config, tokenizer, &Device::Cpu).unwrap();
        let plain = TrainConfig::new(tmp.path().into(), tasks, "tiny");
        let swapped = TrainConfig {
            colour_swap: Some(1.0),
            ..plain.clone()
        };
        let mut renamed = 0;
        for item in 0..6 {
            let a = make_item(&data, &prep, &plain, 3, item).unwrap();
            let b = make_item(&data, &prep, &swapped, 3, item).unwrap();
            assert_eq!(
                (a.positions, a.rotation, a.gripper, a.collision),
                (b.positions, b.rotation, b.gripper, b.collision)
            );
            assert_eq!(a.points, b.points);
            if a.prompt != b.prompt {
                renamed += 1;
                let pixels = |i: &Inputs| i.pixels[0].flatten_all().unwrap().to_vec1::<f32>();
                assert_ne!(pixels(&a).unwrap(), pixels(&b).unwrap());
            }
        }
        assert!(renamed >= 3, "{renamed} of 6 prompts renamed");
    }

    #[test]
    fn the_records_share_of_grounding_steps_is_the_mix() {
        let mut cfg = TrainConfig::grounding("tiny");
        assert!(!(0..100).any(|s| uses_records(&cfg, s)));
        cfg.grounding_data = Some("/r.jsonl".into());
        assert!((0..100).all(|s| uses_records(&cfg, s)));
        cfg.grounding_mix = Some(0.3);
        let n = (0..1000).filter(|&s| uses_records(&cfg, s)).count();
        assert!((240..360).contains(&n), "{n} of 1000");
        cfg.grounding_mix = Some(0.0);
        assert!(!(0..100).any(|s| uses_records(&cfg, s)));
    }
}
