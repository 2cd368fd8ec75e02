//! The benchmark's tasks. Each builds a randomised scene for a variation, names the
//! instructions of that variation, scripts an expert (keyframe actions) and checks
//! success on the physical state.

mod cabinet;
mod close_drawer;
pub(crate) mod close_jar;
pub(crate) mod insert_onto_square_peg;
mod meat_off_grill;
mod open_drawer;
mod place_block_in_plate;
pub(crate) mod push_buttons;
pub(crate) mod put_groceries_in_cupboard;
mod put_item_in_drawer;
mod reach_and_drag;
mod slide_block_to_color_target;
mod stack_blocks;
mod turn_tap;

use crate::gripper::{Gripper, top_down};
use crate::motion::Action;
use crate::scene::{Scene, colours};
use crate::{Result, SimError};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand::seq::{IndexedRandom, SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::sync::OnceLock;

/// Success on the physical state (scene and gripper).
pub type SuccessCheck = Box<dyn Fn(&Scene, &Gripper) -> bool + Send + Sync>;

/// One built episode: the expert's keyframes and the success condition.
pub struct TaskInstance {
    pub expert: Vec<Action>,
    pub success: SuccessCheck,
}

/// What a task is called and how it is asked for: its entry in `tasks/catalog.toml`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskInfo {
    /// The task's name (RLBench's where it mirrors one).
    pub name: String,
    /// The GemBench level (2-4) of a held-out task; none for the benchmark's own tasks
    /// (level 1 at placements never used for demos).
    #[serde(default)]
    pub level: Option<u8>,
    /// The benchmark task a held-out task generalises from.
    #[serde(default)]
    pub base: Option<String>,
    /// The instruction templates: each `{key}` takes the variation's word for `key`.
    pub phrasings: Vec<String>,
    /// Each language/goal variation's words, by key.
    pub variations: Vec<BTreeMap<String, String>>,
    /// The objects the task moves, and those it moves them onto or into, by name
    /// (templates with the phrasings' `{key}`s): what the perturbations of objects
    /// apply to ([`Task::roles`]).
    pub manipulated: Vec<String>,
    pub receiving: Vec<String>,
    /// Those of them that the instruction names by colour ("the red button", the pegs
    /// of "the red spoke"): recolouring them would change the task.
    pub named_by_colour: Vec<String>,
    /// Receiving objects whose size the expert's plan is built around: resizing them
    /// would leave the plan behind.
    #[serde(default)]
    pub fixed_size: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Catalog {
    task: Vec<TaskInfo>,
}

/// Every task's [`TaskInfo`], read once from the catalog compiled into the crate.
pub fn catalog() -> &'static [TaskInfo] {
    static CATALOG: OnceLock<Vec<TaskInfo>> = OnceLock::new();
    CATALOG.get_or_init(|| {
        let catalog: Catalog = toml::from_str(include_str!("catalog.toml"))
            .expect("tasks/catalog.toml parses (tested by catalog_describes_every_task)");
        catalog.task
    })
}

/// A built episode's objects by role ([`TaskInfo::manipulated`], [`TaskInfo::receiving`]),
/// as indices into [`Scene::objects`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Roles {
    pub manipulated: Vec<usize>,
    pub receiving: Vec<usize>,
    pub named_by_colour: Vec<usize>,
    pub fixed_size: Vec<usize>,
}

/// Builds one episode of a variation: adds the task's objects to the scene (which holds
/// the floor and table; the gripper is added afterwards at [`crate::env::home_pose`]) and
/// scripts the expert.
type Build = fn(&mut Scene, &Variation, &mut ChaCha8Rng) -> Result<TaskInstance>;

/// A benchmark task: how it is asked for, in its [`TaskInfo`]; the scene, the expert and
/// the success check, in its `build` function.
pub struct Task {
    name: &'static str,
    build: Build,
}

/// One variation of a task, as its build function sees it.
pub struct Variation {
    pub index: usize,
    info: &'static TaskInfo,
}

impl Variation {
    /// The variation's word for `{key}`.
    pub fn word(&self, key: &str) -> Result<&'static str> {
        let words = self.info.variations.get(self.index);
        words
            .and_then(|w| w.get(key))
            .map(String::as_str)
            .ok_or_else(|| {
                SimError::Task(format!(
                    "{}: variation {} has no word for {{{key}}}",
                    self.info.name, self.index
                ))
            })
    }

    /// The index into [`colours`] of the variation's colour word for `{key}`.
    pub fn colour(&self, key: &str) -> Result<usize> {
        let word = self.word(key)?;
        colours()
            .iter()
            .position(|c| c.name == word)
            .ok_or_else(|| SimError::Task(format!("{}: {word:?} is not a colour", self.info.name)))
    }
}

impl Task {
    /// The task's name, its key in the catalog.
    pub fn name(&self) -> &'static str {
        self.name
    }

    pub fn info(&self) -> &'static TaskInfo {
        catalog()
            .iter()
            .find(|info| info.name == self.name)
            .expect("every task has a catalog entry (tested by catalog_describes_every_task)")
    }

    pub fn variations(&self) -> usize {
        self.info().variations.len()
    }

    /// Variation `index`, an error naming the task if there is none.
    pub fn variation(&self, index: usize) -> Result<Variation> {
        if index >= self.variations() {
            return Err(SimError::Config(format!(
                "task {} has variations 0..{}, not {index}",
                self.name,
                self.variations()
            )));
        }
        Ok(Variation {
            index,
            info: self.info(),
        })
    }

    /// Adds the objects of `variation` to `scene` and scripts the expert.
    pub fn build(
        &self,
        scene: &mut Scene,
        variation: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<TaskInstance> {
        (self.build)(scene, &self.variation(variation)?, rng)
    }

    /// `template` with `variation`'s words in its `{key}`s.
    pub fn fill(&self, template: &str, variation: usize) -> String {
        let words = self.info().variations.get(variation).into_iter().flatten();
        words.fold(template.to_string(), |s, (key, word)| {
            s.replace(&format!("{{{key}}}"), word)
        })
    }

    /// The instruction phrasings of `variation`.
    pub fn instructions(&self, variation: usize) -> Vec<String> {
        let phrasings = self.info().phrasings.iter();
        phrasings.map(|t| self.fill(t, variation)).collect()
    }

    /// The objects of a scene built for `variation`, by role.
    pub fn roles(&self, scene: &Scene, variation: usize) -> Result<Roles> {
        let find = |names: &[String]| -> Result<Vec<usize>> {
            names
                .iter()
                .map(|n| scene.find(&self.fill(n, variation)))
                .collect()
        };
        Ok(Roles {
            manipulated: find(&self.info().manipulated)?,
            receiving: find(&self.info().receiving)?,
            named_by_colour: find(&self.info().named_by_colour)?,
            fixed_size: find(&self.info().fixed_size)?,
        })
    }
}

/// Every task, in the catalog's order: the benchmark's, then the held-out ones.
static TASKS: [Task; 21] = [
    Task {
        name: "open_drawer",
        build: open_drawer::build,
    },
    Task {
        name: "put_item_in_drawer",
        build: put_item_in_drawer::build,
    },
    Task {
        name: "push_buttons",
        build: push_buttons::build,
    },
    Task {
        name: "stack_blocks",
        build: stack_blocks::build,
    },
    Task {
        name: "slide_block_to_color_target",
        build: slide_block_to_color_target::build,
    },
    Task {
        name: "close_jar",
        build: close_jar::build,
    },
    Task {
        name: "meat_off_grill",
        build: meat_off_grill::build,
    },
    Task {
        name: "turn_tap",
        build: turn_tap::build,
    },
    Task {
        name: "insert_onto_square_peg",
        build: insert_onto_square_peg::build,
    },
    Task {
        name: "put_groceries_in_cupboard",
        build: put_groceries_in_cupboard::build,
    },
    Task {
        name: "reach_and_drag",
        build: reach_and_drag::build,
    },
    Task {
        name: "place_block_in_plate",
        build: place_block_in_plate::build,
    },
    Task {
        name: "push_buttons_new_colour",
        build: push_buttons::build,
    },
    Task {
        name: "stack_blocks_new_colour",
        build: stack_blocks::build,
    },
    Task {
        name: "close_jar_new_colour",
        build: close_jar::build,
    },
    Task {
        name: "insert_onto_square_peg_new_colour",
        build: insert_onto_square_peg::build,
    },
    Task {
        name: "place_block_in_plate_new_pair",
        build: place_block_in_plate::build,
    },
    Task {
        name: "close_drawer",
        build: close_drawer::build,
    },
    Task {
        name: "turn_tap_clockwise",
        build: turn_tap::build_clockwise,
    },
    Task {
        name: "push_buttons_in_order",
        build: push_buttons::build_in_order,
    },
    Task {
        name: "stack_three_blocks",
        build: stack_blocks::build_three,
    },
];

/// The benchmark's tasks, in a fixed order (what `all` means to `gen`, `train` and `eval`).
pub fn all() -> Vec<&'static Task> {
    TASKS.iter().filter(|t| t.info().level.is_none()).collect()
}

/// GemBench's levels 1 to 4 for a policy trained on `trained`: level 1 is those tasks
/// (at new placements); levels 2-4 the held-out tasks whose base is one of them.
pub fn gembench(trained: &[&'static Task]) -> [Vec<&'static Task>; 4] {
    let mut levels: [Vec<&'static Task>; 4] = [trained.to_vec(), vec![], vec![], vec![]];
    for task in &TASKS {
        let info = task.info();
        let base = info.base.as_deref();
        if let Some(level @ 2..=4) = info.level
            && trained.iter().any(|t| Some(t.name()) == base)
        {
            levels[usize::from(level) - 1].push(task);
        }
    }
    levels
}

/// The task called `name`: a benchmark task or a held-out one.
pub fn by_name(name: &str) -> Result<&'static Task> {
    TASKS.iter().find(|t| t.name() == name).ok_or_else(|| {
        let names: Vec<_> = TASKS.iter().map(|t| t.name()).collect();
        SimError::UnknownTask {
            name: name.to_string(),
            known: names.join(", "),
        }
    })
}

/// `n` distinct colour indices into [`colours`], the first being `first`.
pub(crate) fn colours_with(first: usize, n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut rest: Vec<usize> = (0..colours().len()).filter(|&c| c != first).collect();
    rest.shuffle(rng);
    std::iter::once(first)
        .chain(rest.into_iter().take(n - 1))
        .collect()
}

/// A random entry of `options` other than `not`.
pub(crate) fn other_than(rng: &mut ChaCha8Rng, options: &[usize], not: usize) -> usize {
    let rest: Vec<usize> = options.iter().copied().filter(|&o| o != not).collect();
    rest.choose(rng).copied().unwrap_or(not)
}

/// Positions on the table at least `gap` apart (rejection sampling, deterministic).
pub(crate) fn spread_positions(
    rng: &mut ChaCha8Rng,
    n: usize,
    x: [f32; 2],
    y: [f32; 2],
    gap: f32,
) -> Result<Vec<Vec3>> {
    use rand::Rng;
    let mut out: Vec<Vec3> = Vec::with_capacity(n);
    for _ in 0..10_000 {
        if out.len() == n {
            break;
        }
        let p = Vec3::new(
            rng.random_range(x[0]..=x[1]),
            rng.random_range(y[0]..=y[1]),
            0.0,
        );
        if out.iter().all(|q| q.distance(p) >= gap) {
            out.push(p);
        }
    }
    if out.len() < n {
        return Err(SimError::Task(format!(
            "could not place {n} objects {gap} m apart in x {x:?}, y {y:?}"
        )));
    }
    Ok(out)
}

/// A random yaw in `[-limit, limit]`.
pub(crate) fn yaw(rng: &mut ChaCha8Rng, limit: f32) -> f32 {
    use rand::Rng;
    rng.random_range(-limit..=limit)
}

/// Top-down pick of an object whose grasp point is `at`: above, grasp (close), lift.
pub(crate) fn pick(at: Vec3, yaw: f32, lift: f32) -> Vec<Action> {
    vec![
        Action::new(top_down(at + Vec3::Z * 0.1, yaw), true, false),
        Action::new(top_down(at, yaw), false, false),
        Action::new(top_down(at + Vec3::Z * lift, yaw), false, false),
    ]
}

/// Top-down place with the tool centre point at `at`: above, down (open), retreat.
pub(crate) fn place(at: Vec3, yaw: f32) -> Vec<Action> {
    vec![
        Action::new(top_down(at + Vec3::Z * 0.1, yaw), false, false),
        Action::new(top_down(at, yaw), true, false),
        Action::new(top_down(at + Vec3::Z * 0.1, yaw), true, false),
    ]
}

/// The yaw of a block's pose folded into `[-pi/4, pi/4]` (a cube looks the same every
/// quarter turn), so that grasps never turn the wrist far.
pub(crate) fn block_yaw(pose: &Pose) -> f32 {
    let a = pose.rotation.to_euler(glam::EulerRot::ZYX).0;
    let q = std::f32::consts::FRAC_PI_2;
    a - (a / q).round() * q
}

/// Whether the gripper holds object `index`.
pub(crate) fn held(gripper: &Gripper, index: usize) -> bool {
    gripper.grasp.is_some_and(|g| g.object == index)
}

/// Success when object `index` rests on the fixed spot `centre` ([`rests_at`]).
pub(crate) fn rests_on_spot(index: usize, centre: Vec3, radius: f32, z: [f32; 2]) -> SuccessCheck {
    Box::new(move |scene, gripper| rests_at(scene, gripper, index, centre, radius, z))
}

/// Object `index` rests (not held, nearly still) with its origin within `radius` of
/// `centre` in the plane and its height in `z`.
pub(crate) fn rests_at(
    scene: &Scene,
    gripper: &Gripper,
    index: usize,
    centre: Vec3,
    radius: f32,
    z: [f32; 2],
) -> bool {
    let p = scene.pose(index).translation;
    !held(gripper, index)
        && scene.speed(index) < 0.05
        && (p.truncate() - centre.truncate()).length() <= radius
        && (z[0]..=z[1]).contains(&p.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Env, record_expert};
    use bridgevla_data::keyframes;

    const CAMERA: usize = 32;

    #[test]
    fn names_are_unique_and_found() {
        let names: Vec<_> = all().iter().map(|t| t.name()).collect();
        let mut sorted = names.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), names.len());
        assert!(names.len() >= 12);
        for name in names {
            assert_eq!(by_name(name).unwrap().name(), name);
        }
        let err = by_name("fold_laundry").err().unwrap().to_string();
        assert!(
            err.contains("fold_laundry") && err.contains("open_drawer"),
            "{err}"
        );
    }

    #[test]
    fn catalog_describes_every_task() {
        let names: Vec<_> = TASKS.iter().map(|t| t.name()).collect();
        let listed: Vec<_> = catalog().iter().map(|i| i.name.as_str()).collect();
        assert_eq!(
            listed, names,
            "catalog.toml lists the tasks of TASKS, in order"
        );
        for task in &TASKS {
            let info = task.info();
            assert!(
                !info.phrasings.is_empty() && task.variations() > 0,
                "{}",
                info.name
            );
            let templates = info.phrasings.iter().chain(&info.manipulated);
            let templates = templates
                .chain(&info.receiving)
                .chain(&info.named_by_colour);
            for template in templates {
                for v in 0..task.variations() {
                    let filled = task.fill(template, v);
                    assert!(!filled.contains('{'), "{}: {template} at {v}", info.name);
                }
            }
        }
        let open_drawer = all()[0];
        let err = open_drawer.variation(3).err().unwrap().to_string();
        assert!(
            err.contains("task open_drawer has variations 0..3, not 3"),
            "{err}"
        );
        let err = open_drawer.variation(0).unwrap().word("colour");
        let err = err.unwrap_err().to_string();
        assert!(
            err.contains("variation 0 has no word for {colour}"),
            "{err}"
        );
        let err = open_drawer.variation(0).unwrap().colour("drawer");
        let err = err.unwrap_err().to_string();
        assert!(err.contains("\"bottom\" is not a colour"), "{err}");
    }

    #[test]
    fn every_variation_names_the_objects_of_its_roles() {
        for task in &TASKS {
            for v in 0..task.variations() {
                let mut scene = Scene::new();
                let mut rng = rand::SeedableRng::seed_from_u64(v as u64);
                task.build(&mut scene, v, &mut rng).unwrap();
                let roles = task.roles(&scene, v).unwrap();
                assert!(!roles.manipulated.is_empty(), "{} v{v}", task.name());
            }
        }
    }

    #[test]
    fn every_variation_has_instructions() {
        for task in &TASKS {
            assert!(task.variations() > 0, "{}", task.name());
            for v in 0..task.variations() {
                let ins = task.instructions(v);
                assert!(ins.len() >= 2, "{} v{v}: {ins:?}", task.name());
                assert!(ins.iter().all(|s| !s.contains(['{', '}'])), "{ins:?}");
            }
        }
    }

    /// The expert succeeds, the recorded stream's heuristic keyframes are the expert's,
    /// and doing nothing does not succeed.
    fn check_task(name: &str) {
        let task = by_name(name).unwrap();
        for seed in 0..3u64 {
            let variation = (seed as usize * 7) % task.variations();
            let demo = record_expert(name, variation, seed, CAMERA, &Default::default()).unwrap();
            assert!(
                demo.success,
                "{name} v{variation} seed {seed}: expert failed ({:?})",
                demo.failure
            );
            let found = keyframes(&demo.episode.motion());
            assert_eq!(
                found, demo.expert_keyframes,
                "{name} v{variation} seed {seed}: heuristic keyframes differ from the expert's"
            );
            let env = Env::new(name, variation, seed, CAMERA).unwrap();
            assert!(!env.success(), "{name} seed {seed}: succeeds before acting");
        }
    }

    macro_rules! task_tests {
        ($($name:ident),* $(,)?) => {$(
            #[test]
            fn $name() {
                check_task(stringify!($name));
            }
        )*};
    }

    task_tests!(
        open_drawer,
        put_item_in_drawer,
        push_buttons,
        stack_blocks,
        slide_block_to_color_target,
        close_jar,
        meat_off_grill,
        turn_tap,
        insert_onto_square_peg,
        put_groceries_in_cupboard,
        reach_and_drag,
        place_block_in_plate,
        push_buttons_new_colour,
        stack_blocks_new_colour,
        close_jar_new_colour,
        insert_onto_square_peg_new_colour,
        place_block_in_plate_new_pair,
        close_drawer,
        turn_tap_clockwise,
        push_buttons_in_order,
        stack_three_blocks,
    );

    /// The held-out motion is the opposite one: the trained turn, done on the same
    /// scene, fails the clockwise task.
    #[test]
    fn turning_the_tap_the_trained_way_fails_the_clockwise_task() {
        for seed in 0..3 {
            let trained = Env::new("turn_tap", 1, seed, CAMERA).unwrap();
            let mut held_out = Env::new("turn_tap_clockwise", 1, seed, CAMERA).unwrap();
            for action in trained.expert_actions() {
                if held_out.step(action).done {
                    break;
                }
            }
            assert!(!held_out.success(), "seed {seed}");
        }
    }

    #[test]
    fn gembench_levels_hold_the_held_out_tasks_of_the_trained_ones() {
        assert_eq!(all().len(), 12, "held-out tasks stay out of `all`");
        let trained = [
            by_name("push_buttons").unwrap(),
            by_name("open_drawer").unwrap(),
            by_name("turn_tap").unwrap(),
        ];
        let names = |level: &[&Task]| level.iter().map(|t| t.name()).collect::<Vec<_>>();
        let levels = gembench(&trained);
        assert_eq!(
            names(&levels[0]),
            ["push_buttons", "open_drawer", "turn_tap"]
        );
        assert_eq!(names(&levels[1]), ["push_buttons_new_colour"]);
        assert_eq!(names(&levels[2]), ["close_drawer", "turn_tap_clockwise"]);
        assert_eq!(names(&levels[3]), ["push_buttons_in_order"]);
        let every = gembench(&all());
        assert_eq!(every.iter().map(Vec::len).sum::<usize>(), TASKS.len());
        // A held-out colour is one no variation of its base task names.
        for task in every[1].iter() {
            let base = by_name(task.info().base.as_deref().unwrap()).unwrap();
            let seen: Vec<_> = (0..base.variations())
                .map(|v| base.info().variations[v].clone())
                .collect();
            for words in &task.info().variations {
                assert!(
                    !seen.contains(words),
                    "{}: {words:?} is a trained variation",
                    task.name()
                );
            }
        }
    }
}
