//! COLOSSEUM's perturbation factors, named as its configs name them: each is sampled per
//! episode from the episode's seed (a stream of its own, so the task's placement is the
//! same with and without it) and applied at reset, after the task is built and before
//! the gripper is placed. Demos recorded without a factor never contain it.
//!
//! [`Factor::describe`] says what each one changes and within which range
//! (`bridgevla tasks --factors` prints it).
//!
//! A factor that cannot apply to a task (no receiving object, or one whose colour the
//! instruction names) says why ([`not_applicable`]) instead of silently passing.

use crate::camera::CameraRig;
use crate::motion::Action;
use crate::scene::{Rgb, Scene, TABLE_TOP, colours};
use crate::tasks::Roles;
use crate::texture::Texture;
use crate::{Result, SimError};
use bridgevla_geom::Pose;
use glam::{EulerRot, Quat, Vec3};
use rand::Rng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

/// One kind of perturbation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Factor {
    ManipObjColor,
    ManipObjTexture,
    RecvObjColor,
    RecvObjTexture,
    LightColor,
    TableColor,
    TableTexture,
    BackgroundTexture,
    DistractorObject,
    CameraPose,
    ObjectFriction,
    ObjectMass,
    Height,
    ManipObjSize,
    RecvObjSize,
}

impl Factor {
    /// Every factor, in COLOSSEUM's order, then the real-robot paper's height, then
    /// COLOSSEUM's sizes (last, so that adding them left every other factor's samples
    /// as they were).
    pub const ALL: [Factor; 15] = [
        Self::ManipObjColor,
        Self::ManipObjTexture,
        Self::RecvObjColor,
        Self::RecvObjTexture,
        Self::LightColor,
        Self::TableColor,
        Self::TableTexture,
        Self::BackgroundTexture,
        Self::DistractorObject,
        Self::CameraPose,
        Self::ObjectFriction,
        Self::ObjectMass,
        Self::Height,
        Self::ManipObjSize,
        Self::RecvObjSize,
    ];

    /// COLOSSEUM's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::ManipObjColor => "manip_obj_color",
            Self::ManipObjTexture => "manip_obj_texture",
            Self::RecvObjColor => "recv_obj_color",
            Self::RecvObjTexture => "recv_obj_texture",
            Self::LightColor => "light_color",
            Self::TableColor => "table_color",
            Self::TableTexture => "table_texture",
            Self::BackgroundTexture => "background_texture",
            Self::DistractorObject => "distractor_object",
            Self::CameraPose => "camera_pose",
            Self::ObjectFriction => "object_friction",
            Self::ObjectMass => "object_mass",
            Self::Height => "height",
            Self::ManipObjSize => "manip_obj_size",
            Self::RecvObjSize => "recv_obj_size",
        }
    }

    /// What the factor changes, and within which range.
    pub fn describe(self) -> &'static str {
        match self {
            Self::ManipObjColor => {
                "the manipulated objects' colour: a named colour the instruction does not use"
            }
            Self::ManipObjTexture => {
                "a pattern on the manipulated objects: checker, stripes, noise or wood grain, 1-4 cm, contrast 0.3-0.6"
            }
            Self::RecvObjColor => "the receiving objects' colour, as manip_obj_color",
            Self::RecvObjTexture => "a pattern on the receiving objects, as manip_obj_texture",
            Self::LightColor => {
                "RGB 0-0.5 added to the light, or (a quarter of episodes) a dark scene: ambient 0.2, diffuse 0.3"
            }
            Self::TableColor => "the table's colour: a named colour unlike the instruction's",
            Self::TableTexture => "a pattern on the table, as manip_obj_texture",
            Self::BackgroundTexture => "the floor's colour and pattern, and the sky's colour",
            Self::DistractorObject => {
                "1-4 extra objects (copies of a task object in another colour, or blocks of the manipulated object's colour), clear of the task's objects and the expert's path"
            }
            Self::CameraPose => {
                "the three fixed cameras moved by up to 0.1 m and turned by up to 0.05 rad on each axis"
            }
            Self::ObjectFriction => "the friction of every movable object, x0.75-1.0",
            Self::ObjectMass => "the density (so the mass) of every movable object, x0.75-1.25",
            Self::Height => {
                "the table and everything on it 3-10 cm higher relative to the robot and its cameras (the real-robot paper's raised platform)"
            }
            Self::ManipObjSize => {
                "the manipulated objects' size, x0.75-1.25 each, about the middle of their base (not jointed ones)"
            }
            Self::RecvObjSize => "the receiving objects' size, as manip_obj_size",
        }
    }

    /// Whether the factor changes how things move rather than how they look.
    pub fn is_dynamics(self) -> bool {
        matches!(self, Self::ObjectFriction | Self::ObjectMass)
    }
}

impl std::fmt::Display for Factor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Factor {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self> {
        bridgevla_geom::choice_by_name(&Self::ALL, Self::name, s).map_err(|names| {
            SimError::Config(format!(
                "unknown perturbation factor {s:?}; the factors are {names} (or all)"
            ))
        })
    }
}

/// What an episode is perturbed by: some factors, or every factor that applies to its
/// task (COLOSSEUM's `all`). Written as its [`Perturbation::name`].
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum Perturbation {
    #[default]
    None,
    Factors(Vec<Factor>),
    All,
}

impl Perturbation {
    /// The setting's name: `none`, the factors joined by `+`, or `all`.
    pub fn name(&self) -> String {
        match self {
            Self::None => "none".into(),
            Self::Factors(f) => f.iter().map(|f| f.name()).collect::<Vec<_>>().join("+"),
            Self::All => "all".into(),
        }
    }
}

impl From<Perturbation> for String {
    fn from(p: Perturbation) -> Self {
        p.name()
    }
}

impl TryFrom<String> for Perturbation {
    type Error = SimError;
    fn try_from(name: String) -> Result<Self> {
        name.parse()
    }
}

impl std::str::FromStr for Perturbation {
    type Err = SimError;
    /// `none`, `all`, or factors joined by `+` or `,`.
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "none" | "" => Ok(Self::None),
            "all" => Ok(Self::All),
            list => Ok(Self::Factors(
                list.split(['+', ','])
                    .map(|f| f.trim().parse())
                    .collect::<Result<_>>()?,
            )),
        }
    }
}

/// The episode as the factors find it.
pub struct Target<'a> {
    pub scene: &'a mut Scene,
    pub rig: &'a mut CameraRig,
    pub roles: &'a Roles,
    pub expert: &'a [Action],
    /// The instruction's words: colours it names are kept out of what is recoloured.
    pub instruction: &'a str,
}

/// The colours the instruction names.
fn named_colours(instruction: &str) -> Vec<Rgb> {
    let words: Vec<&str> = instruction.split_whitespace().collect();
    colours()
        .iter()
        .filter(|c| words.contains(&c.name.as_str()))
        .map(|c| c.rgb)
        .collect()
}

/// The objects of a role that a colour factor may recolour.
fn recolourable(t: &Target, role: &[usize]) -> Vec<usize> {
    let keep = |i: &&usize| !t.roles.named_by_colour.contains(i);
    role.iter().filter(keep).copied().collect()
}

/// The objects of a role that a size factor may scale: those no joint holds and no
/// expert's plan is built around.
fn resizable(t: &Target, role: &[usize]) -> Vec<usize> {
    let free = |i: &&usize| !t.scene.is_jointed(**i) && !t.roles.fixed_size.contains(i);
    role.iter().filter(free).copied().collect()
}

/// The role an object factor applies to, by name, and its objects in `t`.
fn role<'a>(factor: Factor, t: &Target<'a>) -> Option<(&'static str, &'a [usize])> {
    use Factor::*;
    match factor {
        ManipObjColor | ManipObjTexture | ManipObjSize => {
            Some(("manipulated", &t.roles.manipulated))
        }
        RecvObjColor | RecvObjTexture | RecvObjSize => Some(("receiving", &t.roles.receiving)),
        _ => None,
    }
}

/// Why `factor` cannot apply to the episode `t`, or `None` when it can.
pub fn not_applicable(factor: Factor, t: &Target) -> Option<String> {
    let (name, objects) = role(factor, t)?;
    if objects.is_empty() {
        return Some(format!("the task has no {name} object"));
    }
    match factor {
        Factor::ManipObjColor | Factor::RecvObjColor if recolourable(t, objects).is_empty() => {
            Some(format!("the instruction names the {name} object's colour"))
        }
        Factor::ManipObjSize | Factor::RecvObjSize if resizable(t, objects).is_empty() => {
            let why = match objects.iter().any(|&i| t.scene.is_jointed(i)) {
                true => "moves on a joint",
                false => "is what the expert's plan is built around",
            };
            Some(format!("the {name} object {why}"))
        }
        _ => None,
    }
}

/// A colour far (> 0.3 in RGB) from every colour the instruction names.
fn unnamed_colour(rng: &mut ChaCha8Rng, instruction: &str) -> Rgb {
    let named = named_colours(instruction);
    let far = |c: &Rgb| {
        named.iter().all(|n| {
            let d: f32 = (0..3).map(|k| (c[k] - n[k]).powi(2)).sum();
            d.sqrt() > 0.3
        })
    };
    let palette: Vec<Rgb> = colours().iter().map(|c| c.rgb).filter(far).collect();
    palette.choose(rng).copied().unwrap_or([0.5, 0.5, 0.5])
}

/// Applies `perturbation` to the episode `t`; an explicitly named factor that cannot
/// apply is an error saying why (`All` skips those).
pub fn apply(perturbation: &Perturbation, t: &mut Target, rng: &mut ChaCha8Rng) -> Result<()> {
    let factors = match perturbation {
        Perturbation::None => return Ok(()),
        Perturbation::Factors(f) => f.clone(),
        Perturbation::All => Factor::ALL.to_vec(),
    };
    for factor in factors {
        if let Some(why) = not_applicable(factor, t) {
            if *perturbation == Perturbation::All {
                continue;
            }
            return Err(SimError::Config(format!("{factor} cannot apply: {why}")));
        }
        apply_one(factor, t, rng)?;
    }
    Ok(())
}

fn apply_one(factor: Factor, t: &mut Target, rng: &mut ChaCha8Rng) -> Result<()> {
    // The objects of the role an object factor applies to (none for the others).
    let objects = role(factor, t).map_or(&[][..], |(_, objects)| objects);
    match factor {
        Factor::ManipObjColor | Factor::RecvObjColor => {
            for index in recolourable(t, objects) {
                let colour = unnamed_colour(rng, t.instruction);
                t.scene.recolour(index, |_| colour);
            }
        }
        Factor::ManipObjTexture | Factor::RecvObjTexture => {
            for &index in objects {
                t.scene.objects[index].texture = Some(Texture::random(rng));
            }
        }
        Factor::ManipObjSize | Factor::RecvObjSize => {
            for index in resizable(t, objects) {
                t.scene.scale(index, rng.random_range(0.75..=1.25))?;
            }
        }
        Factor::LightColor => light(t.rig, rng),
        Factor::TableColor => {
            let colour = unnamed_colour(rng, t.instruction);
            t.scene.recolour(TABLE, |_| colour);
        }
        Factor::TableTexture => t.scene.objects[TABLE].texture = Some(Texture::random(rng)),
        Factor::BackgroundTexture => {
            let colour = unnamed_colour(rng, t.instruction);
            t.scene.recolour(FLOOR, |_| colour.map(|c| 0.3 + 0.5 * c));
            t.scene.objects[FLOOR].texture = Some(Texture::random(rng));
            t.rig.lighting.sky = std::array::from_fn(|_| rng.random_range(0..90));
        }
        Factor::DistractorObject => distractors(t, rng)?,
        Factor::CameraPose => {
            t.rig.move_fixed(|_| {
                let mut u = |r: f32| rng.random_range(-r..r);
                let turn = Quat::from_euler(EulerRot::XYZ, u(0.05), u(0.05), u(0.05));
                Pose::new(turn, Vec3::new(u(0.1), u(0.1), u(0.1)))
            });
        }
        Factor::ObjectFriction => {
            let scale = rng.random_range(0.75..=1.0);
            for_each_movable_collider(t.scene, |c| c.set_friction(c.friction() * scale));
        }
        Factor::ObjectMass => {
            let scale = rng.random_range(0.75..=1.25);
            for_each_movable_collider(t.scene, |c| c.set_density(c.density() * scale));
        }
        Factor::Height => t.rig.table_lift = rng.random_range(0.03..=0.10),
    }
    Ok(())
}

/// [`Scene::objects`] indices of the floor and the table.
const FLOOR: usize = 0;
const TABLE: usize = 1;

fn light(rig: &mut CameraRig, rng: &mut ChaCha8Rng) {
    if rng.random_bool(0.25) {
        rig.lighting.ambient = 0.2;
        rig.lighting.diffuse = 0.3;
    } else {
        let added: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..0.5));
        rig.lighting.colour = Vec3::ONE + Vec3::from(added);
    }
}

fn for_each_movable_collider(
    scene: &mut Scene,
    mut f: impl FnMut(&mut rapier3d::prelude::Collider),
) {
    for index in scene.task_objects() {
        let object = &scene.objects[index];
        if !scene.world.bodies[object.body].is_dynamic() {
            continue;
        }
        for &c in &object.colliders {
            f(&mut scene.world.colliders[c]);
        }
    }
}

/// Largest object (per axis, m) that a distractor copies; larger ones (furniture) are
/// replaced by a block.
const COPYABLE: f32 = 0.14;
/// Half side of a distractor block (m).
const BLOCK_HALF: f32 = 0.025;

/// 1-4 distractors on free spots of the table.
fn distractors(t: &mut Target, rng: &mut ChaCha8Rng) -> Result<()> {
    let count = rng.random_range(1..=4);
    let sources: Vec<usize> = (t.roles.manipulated.iter().chain(&t.roles.receiving))
        .copied()
        .filter(|&i| extent(t.scene, i).max_element() <= COPYABLE)
        .collect();
    let manipulated_colour = t.roles.manipulated.first().map(|&i| colour_of(t.scene, i));
    for _ in 0..count {
        let copy = sources
            .choose(rng)
            .copied()
            .filter(|_| rng.random_bool(0.5));
        let index = match (copy, manipulated_colour) {
            (Some(source), _) => {
                let colour = unnamed_colour(rng, t.instruction);
                t.scene.add_copy(
                    source,
                    &format!("distractor_{}", t.scene.objects.len()),
                    colour,
                )
            }
            (None, colour) => t.scene.add_block(
                &format!("distractor_{}", t.scene.objects.len()),
                BLOCK_HALF,
                colour.unwrap_or_else(|| unnamed_colour(rng, t.instruction)),
            ),
        };
        if !place_clear(t, index, rng) {
            // No free spot: the distractor is left out (the table is full).
            t.scene.remove_last();
        }
    }
    Ok(())
}

fn colour_of(scene: &Scene, index: usize) -> Rgb {
    let object = &scene.objects[index];
    let data = object
        .colliders
        .first()
        .map_or(0, |&c| scene.world.colliders[c].user_data);
    crate::scene::collider_colour(data).map(|v| f32::from(v) / 255.0)
}

/// The size (m) of object `index`'s bounding box.
fn extent(scene: &Scene, index: usize) -> Vec3 {
    let (lo, hi) = scene.bounds(index);
    hi - lo
}

/// The horizontal distance from `spot` to the expert's path: the segments between its
/// keyframes (what the gripper, and a tool it holds, sweeps).
fn path_distance(expert: &[Action], spot: Vec3) -> f32 {
    let p = spot.truncate();
    let points: Vec<glam::Vec2> = expert
        .iter()
        .map(|a| a.pose.translation.truncate())
        .collect();
    let segment = |a: glam::Vec2, b: glam::Vec2| {
        let ab = b - a;
        let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
        (a + ab * t - p).length()
    };
    let single = points.iter().map(|&a| segment(a, a));
    let pairs = points.windows(2).map(|w| segment(w[0], w[1]));
    single.chain(pairs).fold(f32::INFINITY, f32::min)
}

/// Moves object `index` (just added) onto a table spot clear of every other task object
/// and of the expert's keyframes; false when none is found.
fn place_clear(t: &mut Target, index: usize, rng: &mut ChaCha8Rng) -> bool {
    let (lo, hi) = t.scene.bounds(index);
    let at = t.scene.pose(index).translation;
    let radius = ((hi - lo).truncate() / 2.0).length();
    // What the gripper carries along its path sweeps that far beside it.
    let held = (t.roles.manipulated.iter())
        .map(|&i| extent(t.scene, i).truncate().length())
        .fold(0f32, f32::max);
    let lift = at.z - lo.z;
    let others: Vec<(Vec3, Vec3)> = t
        .scene
        .task_objects()
        .filter(|&i| i != index)
        .map(|i| t.scene.bounds(i))
        .collect();
    for _ in 0..500 {
        let spot = Vec3::new(
            rng.random_range(-0.05..0.6),
            rng.random_range(-0.45..0.45),
            TABLE_TOP + lift + 0.002,
        );
        let clear_of_objects = others.iter().all(|(a, b)| {
            let margin = radius + 0.04;
            spot.x < a.x - margin
                || spot.x > b.x + margin
                || spot.y < a.y - margin
                || spot.y > b.y + margin
        });
        let clear_of_expert = path_distance(t.expert, spot) > radius + held + 0.12;
        if clear_of_objects && clear_of_expert {
            let rotation = t.scene.pose(index).rotation;
            t.scene.set_pose(index, Pose::new(rotation, spot));
            return true;
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Env;
    use crate::tasks;

    const CAMERA: usize = 32;

    fn perturbed(task: &str, factor: Factor, seed: u64) -> Result<Env> {
        Env::perturbed(task, 0, seed, CAMERA, &Perturbation::Factors(vec![factor]))
    }

    /// Under every factor that applies (and all of them at once) the scripted expert
    /// still succeeds: the factors keep every task solvable.
    #[test]
    fn the_expert_succeeds_under_every_factor() {
        let settings = Factor::ALL.map(|f| Perturbation::Factors(vec![f]));
        for task in crate::tasks::all() {
            for (k, setting) in settings.iter().chain([&Perturbation::All]).enumerate() {
                let seed = k as u64;
                let mut env = match Env::perturbed(task.name(), 0, seed, CAMERA, setting) {
                    Ok(env) => env,
                    Err(e) if e.to_string().contains("cannot apply") => continue,
                    Err(e) => panic!("{} {}: {e}", task.name(), setting.name()),
                };
                for action in env.expert_actions().to_vec() {
                    if env.step(&action).done {
                        break;
                    }
                }
                assert!(
                    env.success(),
                    "{} under {} (seed {seed}): {:?}",
                    task.name(),
                    setting.name(),
                    env.failure()
                );
            }
        }
    }

    /// Each appearance factor changes what the cameras see and not where anything is;
    /// each dynamics factor changes the physics and not the pictures.
    #[test]
    fn each_factor_changes_what_it_names_and_nothing_else() {
        let task = "place_block_in_plate";
        let plain = Env::new(task, 0, 4, CAMERA).unwrap();
        // The task's own objects (the gripper comes after them, and after distractors).
        let objects = 2..plain.scene.objects.len() - 1;
        let rgb = |env: &Env| -> Vec<[u8; 3]> {
            let cams = env.observe().cameras;
            cams.iter().flat_map(|c| c.rgb.data.clone()).collect()
        };
        for factor in Factor::ALL {
            let env = match perturbed(task, factor, 4) {
                Ok(env) => env,
                Err(e) => {
                    assert!(e.to_string().contains("names"), "{factor}: {e}");
                    continue;
                }
            };
            // A size factor keeps each object standing where it stood: the middle of
            // its base stays put.
            let at = |env: &Env, i: usize| match factor {
                Factor::ManipObjSize | Factor::RecvObjSize => {
                    let (lo, hi) = env.scene.bounds(i);
                    ((lo + hi) / 2.0).with_z(lo.z)
                }
                _ => env.scene.pose(i).translation,
            };
            let moved = (objects.clone())
                .map(|i| (at(&env, i) - at(&plain, i)).length())
                .fold(0f32, f32::max);
            // Extra bodies change the solver's order, so distractors may move things by
            // a rounding error, as a resized object's base may; nothing else may move
            // them at all.
            let allowed = match factor {
                Factor::DistractorObject => 1e-4,
                Factor::ManipObjSize | Factor::RecvObjSize => 1e-6,
                _ => 0.0,
            };
            assert!(
                moved <= allowed,
                "{factor} moved the task's objects by {moved} m"
            );
            if factor.is_dynamics() {
                assert_eq!(rgb(&env), rgb(&plain), "{factor} changed the pictures");
                let collider = |e: &Env| {
                    let c = e.scene.objects[objects.start].colliders[0];
                    let c = &e.scene.world.colliders[c];
                    (c.friction(), c.density())
                };
                assert_ne!(collider(&env), collider(&plain), "{factor}");
            } else {
                assert_ne!(rgb(&env), rgb(&plain), "{factor} changed nothing on camera");
            }
        }
    }

    /// `height` raises the task relative to the robot: the robot starts where it always
    /// does in its own frame, and the expert's poses and what the cameras see are higher
    /// by the lift there.
    #[test]
    fn height_raises_the_task_in_the_robots_frame() {
        let task = "push_buttons";
        let plain = Env::new(task, 0, 2, CAMERA).unwrap();
        let high = perturbed(task, Factor::Height, 2).unwrap();
        let lift = high.camera_rig().table_lift;
        assert!((0.03..=0.10).contains(&lift), "{lift}");
        let home = |env: &Env| env.observe().gripper_pose.translation;
        assert!(home(&high).abs_diff_eq(home(&plain), 1e-5));
        for (a, b) in high.expert_actions().iter().zip(plain.expert_actions()) {
            let rise = a.pose.translation - b.pose.translation;
            assert!(rise.abs_diff_eq(Vec3::Z * lift, 1e-5), "{rise}");
        }
        let median_z = |env: &Env| {
            let cloud = bridgevla_data::fused_cloud(&env.observe().cameras).unwrap();
            let mut z: Vec<f32> = (cloud.points().iter())
                .filter(|p| (0.05..0.45).contains(&p.x) && p.y.abs() < 0.2)
                .map(|p| p.z)
                .collect();
            z.sort_by(f32::total_cmp);
            z[z.len() / 2]
        };
        let rise = median_z(&high) - median_z(&plain);
        assert!(
            (rise - lift).abs() < 0.01,
            "the cloud rose {rise} m, the table {lift} m"
        );
    }

    /// The size factors scale the objects of their role (and only those) within
    /// x0.75-1.25, and leave alone what moves on a joint or what the plan is built around.
    #[test]
    fn sizes_scale_the_objects_of_their_role() {
        let task = "place_block_in_plate";
        let plain = Env::new(task, 0, 3, CAMERA).unwrap();
        let extent = |env: &Env, i: usize| {
            let (lo, hi) = env.scene.bounds(i);
            hi - lo
        };
        let roles = tasks::by_name(task)
            .unwrap()
            .roles(&plain.scene, 0)
            .unwrap();
        for (factor, role) in [
            (Factor::ManipObjSize, &roles.manipulated),
            (Factor::RecvObjSize, &roles.receiving),
        ] {
            let env = perturbed(task, factor, 3).unwrap();
            for i in 2..plain.scene.objects.len() - 1 {
                let ratio = extent(&env, i) / extent(&plain, i);
                if role.contains(&i) {
                    let s = ratio.x;
                    assert!((0.75..=1.25).contains(&s), "{factor}: x{s}");
                    assert!(ratio.abs_diff_eq(Vec3::splat(s), 1e-4), "{factor}: {ratio}");
                } else {
                    assert!(ratio.abs_diff_eq(Vec3::ONE, 1e-6), "{factor} resized {i}");
                }
            }
        }
        let err = |task, factor| perturbed(task, factor, 0).err().unwrap().to_string();
        assert!(err("open_drawer", Factor::ManipObjSize).contains("joint"));
        assert!(err("stack_blocks", Factor::RecvObjSize).contains("plan"));
    }

    #[test]
    fn a_factor_that_cannot_apply_says_why() {
        let err = perturbed("push_buttons", Factor::ManipObjColor, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("manip_obj_color") && err.contains("names"),
            "{err}"
        );
        let err = perturbed("turn_tap", Factor::RecvObjTexture, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("no receiving object"), "{err}");
        let err = "colour".parse::<Factor>().unwrap_err().to_string();
        assert!(
            err.contains("\"colour\"") && err.contains("light_color"),
            "{err}"
        );
    }

    #[test]
    fn settings_read_back_from_their_names() {
        for p in [
            Perturbation::None,
            Perturbation::All,
            Perturbation::Factors(vec![Factor::LightColor, Factor::CameraPose]),
        ] {
            assert_eq!(p.name().parse::<Perturbation>().unwrap(), p);
            let json = serde_json::to_string(&p).unwrap();
            assert_eq!(serde_json::from_str::<Perturbation>(&json).unwrap(), p);
        }
        assert!("light_color,bogus".parse::<Perturbation>().is_err());
    }

    #[test]
    fn perturbations_repeat_from_the_seed() {
        let a = Env::perturbed("close_jar", 1, 7, CAMERA, &Perturbation::All).unwrap();
        let b = Env::perturbed("close_jar", 1, 7, CAMERA, &Perturbation::All).unwrap();
        let c = Env::perturbed("close_jar", 1, 8, CAMERA, &Perturbation::All).unwrap();
        let image = |e: &Env| e.observe().cameras[0].rgb.data.clone();
        assert_eq!(image(&a), image(&b));
        assert_ne!(image(&a), image(&c));
    }
}
