//! Labelled tabletop scenes for stage 1, the 2D grounding pre-training of BridgeVLA's
//! paper: random primitives in random colours, each named by a short phrase ("the red
//! block"), seen by the benchmark's cameras. The labels play the part of the paper's
//! detection data: object names and where the objects are, nothing about any task,
//! its expert or its success.

use crate::camera::CameraRig;
use crate::gripper::{FINGER_Z, Gripper, top_down};
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP, colours};
use crate::tasks::close_jar::{JAR_HALF, jar_part};
use crate::tasks::insert_onto_square_peg::PEG_HALF;
use crate::tasks::push_buttons::{CAP_REST, button_parts};
use crate::tasks::put_groceries_in_cupboard::{GROCERIES, grocery_part, is_can};
use crate::tasks::spread_positions;
use crate::{Result, SimError};
use bridgevla_data::CameraFrame;
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which objects the scenes hold and name.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundingObjects {
    /// Primitives in the benchmark's colours: blocks, cylinders, balls, squares, and the
    /// benchmark's placing surfaces (plates, targets).
    #[default]
    Primitives,
    /// Those, and the benchmark's own objects under the nouns its instructions use:
    /// cubes, jars, buttons, pegs (spokes) in any colour, and the grocery items by name
    /// ("the soup"), so that stage 1 binds every noun a task names to what it looks like.
    Benchmark,
}

impl GroundingObjects {
    pub const ALL: [Self; 2] = [Self::Primitives, Self::Benchmark];

    /// The name `--grounding-objects` and config files use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Primitives => "primitives",
            Self::Benchmark => "benchmark",
        }
    }

    /// The one named `name`; the error lists the names.
    pub fn from_name(name: &str) -> Result<Self> {
        bridgevla_geom::choice_by_name(&Self::ALL, Self::name, name).map_err(|names| {
            SimError::Config(format!(
                "unknown grounding objects {name:?}; the choices are {names}"
            ))
        })
    }

    /// The nouns a scene's table objects are drawn from.
    fn nouns(self) -> &'static [&'static str] {
        match self {
            Self::Primitives => &PRIMITIVES,
            Self::Benchmark => &BENCHMARK_NOUNS,
        }
    }

    /// The kinds a one-kind scene is drawn from: each noun alone, and for the
    /// benchmark's objects the groceries together (as put_groceries_in_cupboard has them).
    fn kinds(self) -> Vec<&'static [&'static str]> {
        let mut kinds: Vec<&'static [&'static str]> =
            self.nouns().iter().map(std::slice::from_ref).collect();
        if self == Self::Benchmark {
            kinds.push(&GROCERY_NOUNS);
        }
        kinds
    }

    /// The nouns of the objects the gripper may hold (they fit between its fingers).
    fn held_nouns(self) -> &'static [&'static str] {
        match self {
            Self::Primitives => &HELD_NOUNS,
            Self::Benchmark => &HELD_BENCHMARK_NOUNS,
        }
    }
}

/// The primitive shapes and the nouns that name them; "plate" and "target" are the
/// benchmark's own placing surfaces (a wide flat disc, a square marker), so that stage 1
/// already binds "the red plate" to a plate rather than to any red thing.
const PRIMITIVES: [&str; 6] = ["block", "cylinder", "ball", "square", "plate", "target"];
/// The primitives and the benchmark's coloured objects, then its groceries.
const BENCHMARK_NOUNS: [&str; 16] = [
    "block", "cylinder", "ball", "square", "plate", "target", "cube", "jar", "button", "peg",
    "spoke", "soup", "spam", "sugar", "coffee", "mustard",
];
/// The grocery items of put_groceries_in_cupboard (the names of its [`GROCERIES`]),
/// named without a colour (each has its own).
const GROCERY_NOUNS: [&str; GROCERIES.len()] = {
    let mut names = [""; GROCERIES.len()];
    let mut g = 0;
    while g < names.len() {
        names[g] = GROCERIES[g].0;
        g += 1;
    }
    names
};

/// The grocery a noun names (its index in the task's table), if it names one.
fn grocery(noun: &str) -> Option<usize> {
    GROCERIES.iter().position(|g| g.0 == noun)
}

/// The shape a noun names: "target" is another word for a square marker (as in
/// slide_block_to_color_target's instructions), "cube" for a block, "spoke" for a peg,
/// and a jar is a cylinder, so that one scene never holds two objects that look the
/// same under two names.
fn shape_of(noun: &str) -> &str {
    match noun {
        "target" => "square",
        "cube" => "block",
        "spoke" => "peg",
        "jar" => "cylinder",
        n => match grocery(n) {
            Some(g) if is_can(g) => "cylinder",
            Some(_) => "block",
            None => n,
        },
    }
}

/// How a phrase is worded (`{c}` colour, `{n}` noun).
const TEMPLATES: [&str; 3] = ["the {c} {n}", "{c} {n}", "the {n} that is {c}"];
/// How an object with a colour of its own (a grocery item) is named.
const OWN_COLOUR_TEMPLATES: [&str; 2] = ["the {n}", "{n}"];

/// One named object and its centre (world frame, metres).
#[derive(Debug, Clone, PartialEq)]
pub struct GroundedObject {
    pub phrase: String,
    /// The noun the phrase uses (one of the nouns of [`GroundingObjects`], or "gripper").
    pub noun: &'static str,
    /// The colour's name in [`colours`] (`None` for the gripper and the grocery items,
    /// which are named without one).
    pub colour: Option<&'static str>,
    pub centre: Vec3,
}

/// A rendered scene and its named objects (the gripper among them, as "the gripper").
#[derive(Debug, Clone)]
pub struct GroundingScene {
    pub cameras: Vec<CameraFrame>,
    pub objects: Vec<GroundedObject>,
}

/// The parts of a `noun` in object frame, and its centre's height above the table.
fn shape(noun: &str, colour: [f32; 3], rng: &mut ChaCha8Rng) -> (Vec<Part>, f32) {
    if let Some(g) = grocery(noun) {
        return (vec![grocery_part(g)], GROCERIES[g].2.z);
    }
    match noun {
        "jar" => return (vec![jar_part(colour)], JAR_HALF),
        "button" => return (button_parts(colour).to_vec(), CAP_REST),
        _ => {}
    }
    match shape_of(noun) {
        "peg" => (vec![Part::cuboid(PEG_HALF, Vec3::ZERO, colour)], PEG_HALF.z),
        "block" => {
            let h = rng.random_range(0.018..0.03);
            (vec![Part::cuboid(Vec3::splat(h), Vec3::ZERO, colour)], h)
        }
        "cylinder" => {
            let (hh, r) = (rng.random_range(0.025..0.06), rng.random_range(0.02..0.035));
            (vec![Part::cylinder(hh, r, Vec3::ZERO, colour)], hh)
        }
        "ball" => {
            let r = rng.random_range(0.02..0.032);
            (vec![Part::ball(r, Vec3::ZERO, colour)], r)
        }
        "square" => (
            vec![Part::marker(
                rng.random_range(0.035..0.06),
                Vec3::ZERO,
                colour,
            )],
            0.0005,
        ),
        _ => (
            vec![Part::cylinder(
                0.006,
                rng.random_range(0.045..0.08),
                Vec3::ZERO,
                colour,
            )],
            0.006,
        ),
    }
}

/// Nouns of the objects the gripper may hold (they fit between its fingers).
const HELD_NOUNS: [&str; 3] = ["block", "cylinder", "ball"];
/// The same among the benchmark's objects.
const HELD_BENCHMARK_NOUNS: [&str; 4] = ["block", "cylinder", "ball", "cube"];
/// Share of scenes where the gripper holds an object.
const HELD_SHARE: f64 = 0.35;
/// Share of scenes whose table objects are all of one kind (three red, blue and green
/// cylinders): there only the colour word tells them apart, as among the buttons of
/// push_buttons or the blocks and plates of the pick-and-place tasks.
const SAME_KIND_SHARE: f64 = 0.5;
/// Draws of a label before a scene of one kind gives up on the kind (five groceries
/// cannot name six objects) and draws from every noun.
const LABEL_TRIES: usize = 64;

/// What an object looks like: the palette colour nearest its own (within 0.2 in RGB;
/// the grocery items' own colours) and its shape. Two labels that look alike are never
/// in one scene.
fn look(colour: usize, noun: &str) -> (Option<usize>, &str) {
    let Some(g) = grocery(noun) else {
        return (Some(colour), shape_of(noun));
    };
    let own = Vec3::from(GROCERIES[g].1);
    let distance = |c: &usize| Vec3::from(colours()[*c].rgb).distance(own);
    let nearest = (0..colours().len())
        .min_by(|a, b| distance(a).total_cmp(&distance(b)))
        .filter(|c| distance(c) < 0.2);
    (nearest, shape_of(noun))
}

/// Whether labels `a` and `b` could not be told apart by their phrases.
fn alike(a: (usize, &str), b: (usize, &str)) -> bool {
    let named_alike = grocery(a.1).is_some() && a.1 == b.1;
    named_alike || look(a.0, a.1) == look(b.0, b.1)
}

/// A (colour index, noun) pair that looks like none in `used` (there are far more
/// pairs than objects); from `fallback` once `nouns` run out.
fn new_label(
    rng: &mut ChaCha8Rng,
    nouns: &[&'static str],
    fallback: &[&'static str],
    used: &[(usize, &str)],
) -> (usize, &'static str) {
    let mut tries = 0;
    loop {
        let from = if tries < LABEL_TRIES { nouns } else { fallback };
        tries += 1;
        let c = rng.random_range(0..colours().len());
        let noun = from.choose(rng).copied().unwrap_or("block");
        if !used.iter().any(|&u| alike(u, (c, noun))) {
            return (c, noun);
        }
    }
}

/// A phrase naming colour `colour` (unless the noun's object has its own) and `noun`
/// in a random template.
fn phrase(rng: &mut ChaCha8Rng, colour: usize, noun: &str) -> String {
    let templates: &[&str] = if grocery(noun).is_some() {
        &OWN_COLOUR_TEMPLATES
    } else {
        &TEMPLATES
    };
    templates
        .choose(rng)
        .unwrap_or(&TEMPLATES[0])
        .replace("{c}", colours()[colour].name.as_str())
        .replace("{n}", noun)
}

/// The colour name a label's phrase uses (none for a grocery item).
fn colour_word(colour: usize, noun: &str) -> Option<&'static str> {
    grocery(noun)
        .is_none()
        .then(|| colours()[colour].name.as_str())
}

/// The scene of `seed` with objects of `objects`: 3 to 6 objects with distinct
/// phrases (colours may repeat across nouns, so that both words matter; in half the
/// scenes all are of one kind, so that the colour alone must), the gripper at a random
/// pose above the table, in about a third of the scenes holding one more object (so
/// that a named object is sometimes found in the gripper rather than on the table: what
/// tells a pick-and-place policy which step it is at), rendered by the benchmark's four
/// cameras at `camera_size` pixels.
pub fn grounding_scene(
    seed: u64,
    camera_size: usize,
    objects: GroundingObjects,
) -> Result<GroundingScene> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let rig = CameraRig::rlbench(camera_size)?;
    let mut scene = Scene::new();
    let (mut named, mut used) = table_objects(&mut scene, &mut rng, objects)?;
    let gripper_at = Vec3::new(
        rng.random_range(0.0..0.5),
        rng.random_range(-0.3..0.3),
        TABLE_TOP + rng.random_range(0.12..0.45),
    );
    let pose = top_down(gripper_at, rng.random_range(-1.5..1.5));
    let mut gripper = Gripper::spawn(&mut scene, pose);
    if rng.random_bool(HELD_SHARE) {
        let held = objects.held_nouns();
        let label = new_label(&mut rng, held, held, &used);
        used.push(label);
        let (parts, _) = shape(label.1, colours()[label.0].rgb, &mut rng);
        let at = Pose::new(
            pose.rotation,
            pose.transform_point(Vec3::new(0.0, 0.0, FINGER_Z)),
        );
        let object = add_named(&mut scene, &mut rng, label, &parts, at, BodyKind::Dynamic);
        // One physics step brings the new body into the scene queries, so that
        // closing finds it between the fingers and stops the fingers on it.
        scene.step(1);
        gripper.close(&mut scene);
        named.push(object);
    }
    named.push(GroundedObject {
        phrase: "the gripper".to_string(),
        noun: "gripper",
        colour: None,
        centre: pose.translation,
    });
    Ok(GroundingScene {
        cameras: rig.render(&scene, &pose),
        objects: named,
    })
}

/// The labels drawn so far: (colour index, noun).
type Labels = Vec<(usize, &'static str)>;

/// The scene's 3 to 6 table objects and their labels.
fn table_objects(
    scene: &mut Scene,
    rng: &mut ChaCha8Rng,
    objects: GroundingObjects,
) -> Result<(Vec<GroundedObject>, Labels)> {
    let n = rng.random_range(3..=6);
    let spots = spread_positions(rng, n, [-0.02, 0.52], [-0.33, 0.33], 0.12)?;
    let mut named = Vec::with_capacity(n + 2);
    let mut used: Labels = Vec::with_capacity(n + 1);
    let kinds = objects.kinds();
    let one_kind = *kinds.choose(rng).unwrap_or(&kinds[0]);
    let nouns = if rng.random_bool(SAME_KIND_SHARE) {
        one_kind
    } else {
        objects.nouns()
    };
    for at in spots {
        let label = new_label(rng, nouns, objects.nouns(), &used);
        used.push(label);
        let (parts, height) = shape(label.1, colours()[label.0].rgb, rng);
        let yaw = rng.random_range(0.0..std::f32::consts::TAU);
        let pose = Pose::new(Quat::from_rotation_z(yaw), at.with_z(TABLE_TOP + height));
        named.push(add_named(scene, rng, label, &parts, pose, BodyKind::Fixed));
    }
    Ok((named, used))
}

/// Adds the object of `label` made of `parts` at `pose`, fixed on the table or
/// dynamic in the gripper, and names it.
fn add_named(
    scene: &mut Scene,
    rng: &mut ChaCha8Rng,
    (colour, noun): (usize, &'static str),
    parts: &[Part],
    pose: Pose,
    body: BodyKind,
) -> GroundedObject {
    let prefix = if body == BodyKind::Fixed { "" } else { "held_" };
    let name = format!("{prefix}{}_{noun}", colours()[colour].name.as_str());
    scene.add_object(&name, body, pose, parts);
    GroundedObject {
        phrase: phrase(rng, colour, noun),
        noun,
        colour: colour_word(colour, noun),
        centre: pose.translation,
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_data::fused_cloud;

    #[test]
    fn scenes_are_deterministic_and_their_objects_are_seen_where_labelled() {
        let a = grounding_scene(7, 64, GroundingObjects::Primitives).unwrap();
        let b = grounding_scene(7, 64, GroundingObjects::Primitives).unwrap();
        assert_eq!(a.objects, b.objects);
        assert!((4..=7).contains(&a.objects.len()));
        let mut phrases: Vec<&str> = a.objects.iter().map(|o| o.phrase.as_str()).collect();
        phrases.sort_unstable();
        phrases.dedup();
        assert_eq!(phrases.len(), a.objects.len(), "phrases must be distinct");
        // Every labelled centre has rendered points nearby (the object is in view).
        let cloud = fused_cloud(&a.cameras).unwrap();
        for o in &a.objects {
            let near = cloud.points().iter().any(|p| p.distance(o.centre) < 0.07);
            assert!(near, "nothing rendered near {} at {:?}", o.phrase, o.centre);
        }
        assert_ne!(
            grounding_scene(8, 64, GroundingObjects::Primitives)
                .unwrap()
                .objects,
            a.objects
        );
        // Some scenes have an object in the gripper, named like any other and seen there.
        let held = (0..40)
            .filter_map(|seed| {
                let s = grounding_scene(seed, 64, GroundingObjects::Primitives).unwrap();
                let gripper = s.objects.last().unwrap().centre;
                let o = s.objects.iter().rev().nth(1).unwrap().clone();
                (o.centre.distance(gripper) < 0.05).then_some((s, o))
            })
            .collect::<Vec<_>>();
        assert!(
            (5..=25).contains(&held.len()),
            "{} of 40 scenes hold an object",
            held.len()
        );
        for (s, o) in &held {
            let cloud = fused_cloud(&s.cameras).unwrap();
            assert!(
                cloud.points().iter().any(|p| p.distance(o.centre) < 0.04),
                "{}",
                o.phrase
            );
        }
    }

    #[test]
    fn no_two_objects_of_a_scene_look_alike_and_the_benchmarks_surfaces_are_named() {
        let mut seen = Vec::new();
        for seed in 0..200 {
            let s = grounding_scene(seed, 32, GroundingObjects::Primitives).unwrap();
            for (i, a) in s.objects.iter().enumerate() {
                assert!(a.phrase.split(' ').any(|w| w == a.noun), "{}", a.phrase);
                seen.push(a.noun);
                for b in &s.objects[i + 1..] {
                    let alike = a.colour == b.colour && shape_of(a.noun) == shape_of(b.noun);
                    assert!(!alike, "seed {seed}: {} and {}", a.phrase, b.phrase);
                }
            }
        }
        for noun in PRIMITIVES {
            assert!(seen.contains(&noun), "no {noun} in 200 scenes");
        }
    }

    /// About half the scenes hold one kind of object on the table, told apart by colour.
    #[test]
    fn half_the_scenes_hold_one_kind_of_object() {
        let one_kind = (0..100)
            .filter(|&seed| {
                let s = grounding_scene(seed, 16, GroundingObjects::Primitives).unwrap();
                let on_table: Vec<_> = s
                    .objects
                    .iter()
                    .filter(|o| o.noun != "gripper")
                    .take(3)
                    .collect();
                on_table.iter().all(|o| o.noun == on_table[0].noun)
            })
            .count();
        assert!((35..=70).contains(&one_kind), "{one_kind} of 100 scenes");
    }

    /// The benchmark's objects: every noun is used, the groceries are named without a
    /// colour and never two of one in a scene, no two objects look alike, and every
    /// labelled centre has rendered points near it.
    #[test]
    fn benchmark_scenes_name_the_benchmarks_objects_and_none_look_alike() {
        let mut seen = Vec::new();
        for seed in 0..300 {
            let s = grounding_scene(seed, 32, GroundingObjects::Benchmark).unwrap();
            let labels: Vec<_> = s.objects.iter().filter(|o| o.noun != "gripper").collect();
            for (i, a) in labels.iter().enumerate() {
                seen.push(a.noun);
                let own_colour = GROCERY_NOUNS.contains(&a.noun);
                assert_eq!(a.colour.is_none(), own_colour, "{}", a.phrase);
                for b in &labels[i + 1..] {
                    assert_ne!(a.phrase, b.phrase, "seed {seed}");
                    if own_colour {
                        assert_ne!(a.noun, b.noun, "seed {seed}: two {}", a.noun);
                    }
                }
            }
        }
        for noun in BENCHMARK_NOUNS {
            assert!(seen.contains(&noun), "no {noun} in 300 scenes");
        }
        assert!(BENCHMARK_NOUNS.starts_with(&PRIMITIVES));
        assert!(BENCHMARK_NOUNS.ends_with(&GROCERY_NOUNS));
        let s = grounding_scene(3, 64, GroundingObjects::Benchmark).unwrap();
        let cloud = fused_cloud(&s.cameras).unwrap();
        for o in &s.objects {
            let near = cloud.points().iter().any(|p| p.distance(o.centre) < 0.07);
            assert!(near, "nothing rendered near {} at {:?}", o.phrase, o.centre);
        }
    }

    #[test]
    fn a_soup_can_and_a_red_cylinder_look_alike_and_are_never_in_one_scene() {
        let red = colours().iter().position(|c| c.name == "red").unwrap();
        let blue = colours().iter().position(|c| c.name == "blue").unwrap();
        assert!(alike((blue, "soup"), (red, "cylinder")));
        assert!(alike((red, "jar"), (red, "cylinder")));
        assert!(alike((red, "spam"), (blue, "spam")));
        assert!(!alike((red, "spam"), (red, "block")));
        assert!(!alike((red, "soup"), (red, "block")));
        assert!(GroundingObjects::from_name("primitives").is_ok());
        let e = GroundingObjects::from_name("ycb").unwrap_err().to_string();
        assert!(e.contains("\"ycb\"") && e.contains("benchmark"), "{e}");
    }
}
