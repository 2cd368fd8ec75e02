//! A tiny run end to end: demos -> train -> checkpoint -> resume -> evaluate.

use bridgevla_geom::Bounds;
use bridgevla_model::BridgeVla;
use bridgevla_model::TranslationHead;
use bridgevla_sim::demos::{GenSettings, generate};
use bridgevla_sim::{Task, task_by_name};
use bridgevla_train::Policy;
use bridgevla_train::colour_swap::ColourSwap;
use bridgevla_train::config::KeyframeSampling;
use bridgevla_train::eval::{Agent, EvalReport, Protocol, evaluate};
use bridgevla_train::optim::learning_rate;
use bridgevla_train::samples::Dataset;
use bridgevla_train::train::{
    Learner, Progress, StepMetrics, TrainConfig, checkpoint_dir, read_metrics, read_successes,
    train,
};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

/// Stops the run after step `stop_after` (an interruption).
struct Quiet {
    stop_after: usize,
}
impl Progress for Quiet {
    fn start(&mut self, _: usize, _: usize) {}
    fn step(&mut self, m: &StepMetrics) -> bool {
        m.step < self.stop_after
    }
    fn checkpoint(&mut self, _: usize) {}
}
fn run_on() -> Quiet {
    Quiet {
        stop_after: usize::MAX,
    }
}

/// The demos of these tests: seed 0, 32-pixel cameras.
fn small_cameras() -> GenSettings {
    GenSettings {
        seed: 0,
        image_size: 32,
        perturbation: Default::default(),
    }
}

/// One 32-pixel episode of each task, acted on by `policy`.
fn one_episode_each(policy: &Policy, tasks: &[&'static Task]) -> EvalReport {
    let protocol = Protocol::new(1, 1, 32);
    evaluate(&Agent::Model(policy), tasks, &protocol, None, &|| {}).unwrap()
}

/// A stage-1 run of the tiny preset for `steps` steps, checkpointed and measured (on 2
/// scenes) once at the end.
fn tiny_stage1(steps: usize, batch: usize) -> TrainConfig {
    let mut cfg = TrainConfig::grounding("tiny");
    cfg.steps = steps;
    cfg.batch = batch;
    cfg.warmup = 1;
    cfg.save_every = steps;
    cfg.eval_every = Some(steps);
    cfg.eval_episodes = 2;
    cfg
}

/// The keyframe groups split each task's pairs by target; drawn by keyframe, a task's
/// first action comes up as often as its others, where the chains draw it less.
fn keyframe_sampling_draws_each_action_alike(demos: &Dataset) {
    for (task, groups) in demos.by_keyframe.iter().enumerate() {
        let mut grouped = groups.concat();
        let mut all = demos.by_task[task].clone();
        grouped.sort_unstable();
        all.sort_unstable();
        assert_eq!(grouped, all);
        for group in groups {
            let target = |i: &usize| (demos.pairs[*i].episode, demos.pairs[*i].keyframe);
            assert!(group.iter().all(|i| target(i) == target(&group[0])));
        }
    }
    let stack_blocks = (demos.tasks.iter())
        .position(|t| t == "stack_blocks")
        .expect("the demos hold stack_blocks");
    let first_share = |sampling| {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let draws = 4000;
        let first = (0..draws)
            .map(|_| demos.draw(stack_blocks, sampling, &mut rng))
            .filter(|p| demos.keyframes[p.episode][0] == p.keyframe)
            .count();
        first as f64 / draws as f64
    };
    let keys = demos.keyframes[demos.pairs[demos.by_task[stack_blocks][0]].episode].len();
    let by_keyframe = first_share(KeyframeSampling::Keyframes);
    let by_chains = first_share(KeyframeSampling::Chains);
    assert!(
        (by_keyframe - 1.0 / keys as f64).abs() < 0.03,
        "{by_keyframe} of {keys}"
    );
    assert!(
        by_chains < by_keyframe - 0.05,
        "{by_chains} against {by_keyframe}"
    );
}

/// The colour swap finds the colours the demos' instructions name in their decoded
/// clouds (32-pixel cameras), and the colours it renames them to are then on camera.
fn the_colour_swap_repaints_the_demos(demos: &Dataset) {
    let swap = ColourSwap::benchmark();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut repainted = 0;
    for &pair in &demos.pairs {
        let mut sample = demos.sample_pair(pair, 0, &Bounds::RLBENCH).unwrap();
        let before = sample.clone();
        if !swap.apply(&mut sample, &mut rng) {
            continue;
        }
        repainted += 1;
        assert_eq!(sample.cloud.points(), before.cloud.points());
        for k in swap.named_in(&sample.instruction) {
            let shown = sample.cloud.colors().iter();
            let on_camera = shown.filter(|&&c| swap.shade_of(c).is_some_and(|s| s.0 == k));
            assert!(on_camera.count() > 0, "{:?}", sample.instruction);
        }
    }
    assert!(
        2 * repainted >= demos.pairs.len(),
        "{repainted} of {} samples repainted",
        demos.pairs.len()
    );
}

#[test]
fn train_checkpoint_resume_evaluate() {
    let data_tmp = tempfile::tempdir().unwrap();
    let data = data_tmp.path().join("data");
    let tasks = ["push_buttons", "stack_blocks"];
    let list: Vec<_> = tasks.iter().map(|t| task_by_name(t).unwrap()).collect();
    let report = generate(&list, 2, &small_cameras(), &data, &|_, _| {}).unwrap();
    assert!(report.tasks.values().all(|t| t.expert_success == 2));
    // Each pair asks for its keyframe with the keyframes before it counted as taken,
    // as an episode counts its actions.
    let demos = Dataset::open(&data, &tasks.map(String::from), None).unwrap();
    let taken = |pair| {
        let sample = demos.sample_pair(pair, 0, &Bounds::RLBENCH).unwrap();
        sample.state.actions_taken
    };
    for &pair in demos.pairs.iter().step_by(5) {
        let keys = &demos.keyframes[pair.episode];
        assert_eq!(taken(pair), keys.iter().position(|&k| k == pair.keyframe));
    }
    let chain: Vec<_> = demos.first_chain(0).into_iter().map(taken).collect();
    assert_eq!(chain, (0..chain.len()).map(Some).collect::<Vec<_>>());
    keyframe_sampling_draws_each_action_alike(&demos);
    the_colour_swap_repaints_the_demos(&demos);

    let mut cfg = TrainConfig::new(data.clone(), tasks.map(String::from).to_vec(), "tiny");
    cfg.steps = 6;
    cfg.batch = 2;
    cfg.save_every = 2;
    cfg.warmup = 2;
    cfg.eval_every = Some(4);
    cfg.eval_episodes = 1;
    let device = Device::Cpu;

    // Uninterrupted.
    let whole_tmp = tempfile::tempdir().unwrap();
    let whole = whole_tmp.path().join("whole");
    let all = train(&whole, &cfg, false, &device, &mut run_on()).unwrap();
    assert_eq!(all.len(), 6);
    assert!(all.iter().all(|m| m.loss.is_finite() && m.loss > 0.0));
    // Evaluated at step 4 and at the end.
    let curve = read_successes(&whole, usize::MAX).unwrap();
    assert_eq!(curve.iter().map(|p| p.step).collect::<Vec<_>>(), [4, 6]);
    assert!(
        curve
            .iter()
            .all(|p| (0.0..=1.0).contains(&p.mean) && p.tasks.len() == 2)
    );
    for file in ["config.json", "metrics.jsonl", "loss.png", "success.png"] {
        assert!(whole.join(file).is_file(), "{file}");
    }
    for file in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "optimizer.safetensors",
        "state.json",
    ] {
        assert!(checkpoint_dir(&whole).join(file).is_file(), "{file}");
    }

    // Interrupted after 5 steps (the last checkpoint is at 4), then resumed to 6.
    let part_tmp = tempfile::tempdir().unwrap();
    let part = part_tmp.path().join("part");
    let cut = train(&part, &cfg, false, &device, &mut Quiet { stop_after: 4 }).unwrap();
    assert_eq!(cut.len(), 5);
    // A second fresh start on a used folder is refused.
    assert!(train(&part, &cfg, false, &device, &mut run_on()).is_err());
    // Resuming under another config (here another seed) is refused.
    let mut other = cfg.clone();
    other.seed = 7;
    let err = train(&part, &other, true, &device, &mut run_on()).unwrap_err();
    assert!(err.to_string().contains("--seed = 0, not 7"), "{err}");
    // A finished run is not passed off as a shorter one.
    let mut shorter = cfg.clone();
    shorter.steps = 3;
    let err = train(&whole, &shorter, true, &device, &mut run_on()).unwrap_err();
    assert!(err.to_string().contains("beyond the 3 steps"), "{err}");
    // Metrics written after the checkpoint are dropped on resume.
    let resumed = train(&part, &cfg, true, &device, &mut run_on()).unwrap();
    assert_eq!(
        resumed.iter().map(|m| m.step).collect::<Vec<_>>(),
        (0..6).collect::<Vec<_>>()
    );
    let on_disk = read_metrics(&part, usize::MAX).unwrap();
    assert_eq!(on_disk.len(), 6);
    for (a, b) in all.iter().zip(&resumed) {
        assert!(
            (a.loss - b.loss).abs() <= 1e-4 * a.loss.abs(),
            "step {}: {} vs {}",
            a.step,
            a.loss,
            b.loss
        );
    }

    // The checkpoint acts in the benchmark.
    let policy = Policy::from_checkpoint(&checkpoint_dir(&part), &device).unwrap();
    let pictures_tmp = tempfile::tempdir().unwrap();
    let pictures = pictures_tmp.path().join("pictures");
    std::fs::create_dir_all(&pictures).unwrap();
    let report = evaluate(
        &Agent::Model(&policy),
        &list[..1],
        &Protocol::new(1, 1, 32),
        Some(&pictures),
        &|| {},
    )
    .unwrap();
    let r = &report.tasks["push_buttons"];
    assert_eq!(r.episodes, 1);
    assert!((0.0..=1.0).contains(&r.success_mean));
    assert!(pictures.join("push_buttons.png").is_file());
    assert_eq!(report.view_fusion, Some("product"));
    // Reference points: the expert succeeds, doing nothing does not.
    let expert = evaluate(
        &Agent::Expert,
        &list,
        &Protocol::new(2, 1, 16),
        None,
        &|| {},
    )
    .unwrap();
    assert_eq!((expert.mean, expert.view_fusion), (1.0, None));
    let noop = evaluate(&Agent::Noop, &list, &Protocol::new(2, 1, 16), None, &|| {}).unwrap();
    assert_eq!(noop.mean, 0.0);
    for dir in [data, whole, part, pictures] {
        std::fs::remove_dir_all(dir).ok();
    }
}

/// The table-1 ablation takes the same two stages (stage 1 regresses the named
/// object's position), saves its head kind and acts through the same policy.
#[test]
fn regression_ablation_trains_and_acts() {
    let mut stage1 = tiny_stage1(2, 2);
    stage1.translation = TranslationHead::Regression;
    let pre_tmp = tempfile::tempdir().unwrap();
    let pre = pre_tmp.path().join("reg-grounding");
    let grounding = train(&pre, &stage1, false, &Device::Cpu, &mut run_on()).unwrap();
    assert!(
        grounding
            .iter()
            .all(|m| m.grounding && m.translation.is_finite() && m.translation < 10.0)
    );
    assert_eq!(read_successes(&pre, usize::MAX).unwrap().len(), 1);

    let data_tmp = tempfile::tempdir().unwrap();
    let data = data_tmp.path().join("reg-data");
    let list = [task_by_name("push_buttons").unwrap()];
    generate(&list, 1, &small_cameras(), &data, &|_, _| {}).unwrap();
    let mut cfg = TrainConfig::new(data.clone(), vec!["push_buttons".into()], "tiny");
    cfg.steps = 3;
    cfg.batch = 2;
    cfg.warmup = 1;
    cfg.translation = TranslationHead::Regression;
    cfg.init = Some(pre.clone());
    cfg.grounding_every = Some(2);
    let run_tmp = tempfile::tempdir().unwrap();
    let run = run_tmp.path().join("reg-run");
    let metrics = train(&run, &cfg, false, &Device::Cpu, &mut run_on()).unwrap();
    assert_eq!(metrics.len(), 3);
    assert_eq!(
        metrics.iter().map(|m| m.grounding).collect::<Vec<_>>(),
        [false, true, false]
    );
    // Cube coordinates lie in [-1, 1]: an MSE per pass far below the heatmaps' entropy.
    assert!(
        metrics
            .iter()
            .all(|m| m.translation.is_finite() && m.translation < 10.0)
    );
    let policy = Policy::from_checkpoint(&checkpoint_dir(&run), &Device::Cpu).unwrap();
    assert_eq!(
        policy.model.config().bridgevla.translation,
        TranslationHead::Regression
    );
    let report = one_episode_each(&policy, &list);
    assert_eq!(report.tasks["push_buttons"].episodes, 1);
    for dir in [pre, data, run] {
        std::fs::remove_dir_all(dir).ok();
    }
}

/// Stage 1 (grounding on labelled scenes) trains, is measured, and stage 2 starts from
/// its weights.
#[test]
fn grounding_pretraining_then_fine_tuning_from_it() {
    let stage1 = tiny_stage1(3, 6);
    let pre_tmp = tempfile::tempdir().unwrap();
    let pre = pre_tmp.path().join("grounding");
    let metrics = train(&pre, &stage1, false, &Device::Cpu, &mut run_on()).unwrap();
    assert_eq!(metrics.len(), 3);
    assert!(metrics.iter().all(|m| m.translation.is_finite()
        && m.translation > 0.0
        && m.rotation == 0.0
        && m.loss == m.translation));
    let curve = read_successes(&pre, usize::MAX).unwrap();
    assert_eq!(curve.len(), 1);
    assert!((0.0..=1.0).contains(&curve[0].tasks["grounding"]));

    let data_tmp = tempfile::tempdir().unwrap();
    let data = data_tmp.path().join("grounded-data");
    let list = [task_by_name("push_buttons").unwrap()];
    generate(&list, 1, &small_cameras(), &data, &|_, _| {}).unwrap();
    let mut stage2 = TrainConfig::new(data.clone(), vec!["push_buttons".into()], "tiny");
    stage2.init = Some(pre.clone());
    let start = Learner::new(&stage2, &Device::Cpu).unwrap();
    let (model, saved) =
        BridgeVla::from_dir(&checkpoint_dir(&pre), &Device::Cpu, false, 0).unwrap();
    let (_, random) = BridgeVla::random(model.config(), 0, &Device::Cpu, false).unwrap();
    let max_diff = |a: &Tensor, b: &Tensor| -> f32 { bridgevla_model::max_abs_diff(a, b).unwrap() };
    let saved: std::collections::HashMap<_, _> = saved.all.into_iter().collect();
    assert_eq!(start.params.all.len(), saved.len());
    for (name, tensor) in &start.params.all {
        assert_eq!(
            max_diff(tensor, &saved[name]),
            0.0,
            "{name} is not the pre-trained weight"
        );
    }
    // And the pre-trained weights are not what a fresh start would have.
    assert!(
        random
            .all
            .iter()
            .any(|(name, t)| max_diff(t, &saved[name]) > 0.0)
    );
    // Fine-tuning with every second step a grounding step.
    stage2.steps = 4;
    stage2.batch = 2;
    stage2.warmup = 1;
    stage2.grounding_every = Some(2);
    // The small presets put the gripper state in the prompt; a run may turn it off.
    assert!(model.config().bridgevla.gripper_state_prompt);
    stage2.gripper_state_prompt = Some(false);
    // And may put the step in it instead.
    stage2.step_prompt = Some(true);
    // A schedule longer than the run: it stops part-way down the cosine.
    stage2.schedule_steps = Some(400);
    let run_tmp = tempfile::tempdir().unwrap();
    let run = run_tmp.path().join("grounded-run");
    let steps = train(&run, &stage2, false, &Device::Cpu, &mut run_on()).unwrap();
    let kinds: Vec<bool> = steps.iter().map(|m| m.grounding).collect();
    assert_eq!(kinds, [false, true, false, true]);
    let last_lr = steps[3].lr;
    assert!((last_lr - learning_rate(3, 400, 1, stage2.lr)).abs() < 1e-12);
    assert!(
        last_lr > 2.0 * learning_rate(3, 4, 1, stage2.lr),
        "{last_lr}"
    );
    assert!(steps.iter().all(|m| m.loss.is_finite()));
    assert!(steps[0].rotation > 0.0 && steps[1].rotation == 0.0);
    let policy = Policy::from_checkpoint(&checkpoint_dir(&run), &Device::Cpu).unwrap();
    assert!(!policy.model.config().bridgevla.gripper_state_prompt);
    assert!(policy.model.config().bridgevla.step_prompt);
    // The benchmark counts its actions for such a policy.
    let tasks = [task_by_name(&stage2.tasks[0]).unwrap()];
    assert_eq!(one_episode_each(&policy, &tasks).episodes.len(), 1);
    stage2.schedule_steps = Some(3);
    let short = train(
        &run_tmp.path().join("short-schedule"),
        &stage2,
        false,
        &Device::Cpu,
        &mut run_on(),
    );
    let message = short.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(message.contains("--schedule-steps (3)"), "{message}");
    stage2.schedule_steps = None;
    stage2.grounding_every = Some(1);
    assert!(
        train(
            &run_tmp.path().join("grounding-every-1"),
            &stage2,
            false,
            &Device::Cpu,
            &mut run_on()
        )
        .is_err()
    );
    for dir in [pre, data, run] {
        std::fs::remove_dir_all(dir).ok();
    }
}

/// Stage 1 on 2D grounding records (the JSONL fixture of
/// `scripts/make_grounding_fixture.py`): the loss goes down, the run logs what it
/// skipped, and the checkpoint's heatmaps are scored on held-out records.
#[test]
fn pretraining_on_2d_records_lowers_the_loss() {
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../bridgevla-data/tests/fixtures/grounding");
    let mut cfg = tiny_stage1(30, 4);
    cfg.eval_every = None;
    cfg.lr = 3e-3;
    cfg.warmup = 5;
    cfg.grounding_data = Some(fixture.join("records.jsonl"));
    let run_tmp = tempfile::tempdir().unwrap();
    let run = run_tmp.path().join("records");
    let metrics = train(&run, &cfg, false, &Device::Cpu, &mut run_on()).unwrap();
    let mean = |m: &[StepMetrics]| m.iter().map(|m| m.loss).sum::<f32>() / m.len() as f32;
    let (first, last) = (mean(&metrics[..5]), mean(&metrics[25..]));
    assert!(last < first - 0.2, "loss {first} -> {last}");
    let log: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("grounding_data.json")).unwrap())
            .unwrap();
    assert_eq!(log["records"], 20);
    assert_eq!(log["skipped"]["malformed JSON line"], 1);
    let policy = Policy::from_checkpoint(&run.join("checkpoint"), &Device::Cpu).unwrap();
    let held_out =
        bridgevla_data::grounding::read_grounding(&fixture.join("coco/instances_val.json"))
            .unwrap();
    let report = bridgevla_train::validate::record_accuracy(&policy, &held_out).unwrap();
    assert_eq!(report.records, 20);
    assert!((0.0..=1.0).contains(&report.inside));
}
