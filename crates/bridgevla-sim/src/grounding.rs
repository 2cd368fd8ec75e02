//! Labelled tabletop scenes for stage 1, the 2D grounding pre-training of BridgeVLA's
//! paper: random primitives in random colours, each named by a short phrase ("the red
//! block"), seen by the benchmark's cameras. The labels play the part of the paper's
//! detection data: object names and where the objects are, nothing about any task,
//! its expert or its success.

use crate::Result;
use crate::camera::CameraRig;
use crate::gripper::{FINGER_Z, Gripper, top_down};
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP, colours};
use crate::tasks::spread_positions;
use bridgevla_data::CameraFrame;
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The shapes of grounding scenes and the nouns that name them; "plate" and "target"
/// are the benchmark's own placing surfaces (a wide flat disc, a square marker), so that
/// stage 1 already binds "the red plate" to a plate rather than to any red thing.
const NOUNS: [&str; 6] = ["block", "cylinder", "ball", "square", "plate", "target"];

/// The shape a noun names: "target" is another word for a square marker (as in
/// slide_block_to_color_target's instructions), so one scene never holds a red square
/// and a red target that look the same.
fn shape_of(noun: &str) -> &str {
    match noun {
        "target" => "square",
        n => n,
    }
}
/// How a phrase is worded (`{c}` colour, `{n}` noun).
const TEMPLATES: [&str; 3] = ["the {c} {n}", "{c} {n}", "the {n} that is {c}"];

/// One named object and its centre (world frame, metres).
#[derive(Debug, Clone, PartialEq)]
pub struct GroundedObject {
    pub phrase: String,
    /// The noun the phrase uses (one of [`NOUNS`], or "gripper").
    pub noun: &'static str,
    /// The colour's name in [`colours`] (`None` for the gripper).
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
    match shape_of(noun) {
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
/// Share of scenes where the gripper holds an object.
const HELD_SHARE: f64 = 0.35;
/// Share of scenes whose table objects are all of one kind (three red, blue and green
/// cylinders): there only the colour word tells them apart, as among the buttons of
/// push_buttons or the blocks and plates of the pick-and-place tasks.
const SAME_KIND_SHARE: f64 = 0.5;

/// A (colour index, noun) pair whose colour and shape are not in `used` (there are far
/// more pairs than objects).
fn new_label(
    rng: &mut ChaCha8Rng,
    nouns: &[&'static str],
    used: &[(usize, &str)],
) -> (usize, &'static str) {
    loop {
        let c = rng.random_range(0..colours().len());
        let noun = nouns.choose(rng).copied().unwrap_or("block");
        if !used
            .iter()
            .any(|&(uc, un)| uc == c && shape_of(un) == shape_of(noun))
        {
            return (c, noun);
        }
    }
}

/// A phrase naming colour `colour` and `noun` in a random template.
fn phrase(rng: &mut ChaCha8Rng, colour: usize, noun: &str) -> String {
    TEMPLATES
        .choose(rng)
        .unwrap_or(&TEMPLATES[0])
        .replace("{c}", colours()[colour].name.as_str())
        .replace("{n}", noun)
}

/// The scene of `seed`: 3 to 6 objects with distinct phrases (colours may repeat
/// across nouns, so that both words matter; in half the scenes all are of one kind,
/// so that the colour alone must), the gripper at a random pose above the
/// table, in about a third of the scenes holding one more object (so that a named
/// object is sometimes found in the gripper rather than on the table: what tells a
/// pick-and-place policy which step it is at), rendered by the benchmark's four
/// cameras at `camera_size` pixels.
pub fn grounding_scene(seed: u64, camera_size: usize) -> Result<GroundingScene> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let rig = CameraRig::rlbench(camera_size)?;
    let mut scene = Scene::new();
    let n = rng.random_range(3..=6);
    let spots = spread_positions(&mut rng, n, [-0.02, 0.52], [-0.33, 0.33], 0.12)?;
    let mut objects = Vec::with_capacity(n + 1);
    let mut used: Vec<(usize, &str)> = Vec::with_capacity(n);
    let one_kind = [*NOUNS.choose(&mut rng).unwrap_or(&NOUNS[0])];
    let nouns: &[&'static str] = if rng.random_bool(SAME_KIND_SHARE) {
        &one_kind
    } else {
        &NOUNS
    };
    for at in spots {
        let (colour, noun) = new_label(&mut rng, nouns, &used);
        used.push((colour, noun));
        let (parts, height) = shape(noun, colours()[colour].rgb, &mut rng);
        let centre = at.with_z(TABLE_TOP + height);
        let yaw = rng.random_range(0.0..std::f32::consts::TAU);
        let name = format!("{}_{noun}", colours()[colour].name.as_str());
        scene.add_object(
            &name,
            BodyKind::Fixed,
            Pose::new(Quat::from_rotation_z(yaw), centre),
            &parts,
        );
        objects.push(GroundedObject {
            phrase: phrase(&mut rng, colour, noun),
            noun,
            colour: Some(colours()[colour].name.as_str()),
            centre,
        });
    }
    let gripper_at = Vec3::new(
        rng.random_range(0.0..0.5),
        rng.random_range(-0.3..0.3),
        TABLE_TOP + rng.random_range(0.12..0.45),
    );
    let pose = top_down(gripper_at, rng.random_range(-1.5..1.5));
    let mut gripper = Gripper::spawn(&mut scene, pose);
    if rng.random_bool(HELD_SHARE) {
        let (colour, noun) = new_label(&mut rng, &HELD_NOUNS, &used);
        let (parts, _) = shape(noun, colours()[colour].rgb, &mut rng);
        let centre = pose.transform_point(Vec3::new(0.0, 0.0, FINGER_Z));
        scene.add_object(
            &format!("held_{}_{noun}", colours()[colour].name.as_str()),
            BodyKind::Dynamic,
            Pose::new(pose.rotation, centre),
            &parts,
        );
        // One physics step brings the new body into the scene queries, so that
        // closing finds it between the fingers and stops the fingers on it.
        scene.step(1);
        gripper.close(&mut scene);
        objects.push(GroundedObject {
            phrase: phrase(&mut rng, colour, noun),
            noun,
            colour: Some(colours()[colour].name.as_str()),
            centre,
        });
    }
    objects.push(GroundedObject {
        phrase: "the gripper".to_string(),
        noun: "gripper",
        colour: None,
        centre: pose.translation,
    });
    Ok(GroundingScene {
        cameras: rig.render(&scene, &pose),
        objects,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_data::fused_cloud;

    #[test]
    fn scenes_are_deterministic_and_their_objects_are_seen_where_labelled() {
        let a = grounding_scene(7, 64).unwrap();
        let b = grounding_scene(7, 64).unwrap();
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
        assert_ne!(grounding_scene(8, 64).unwrap().objects, a.objects);
        // Some scenes have an object in the gripper, named like any other and seen there.
        let held = (0..40)
            .filter_map(|seed| {
                let s = grounding_scene(seed, 64).unwrap();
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
            let s = grounding_scene(seed, 32).unwrap();
            for (i, a) in s.objects.iter().enumerate() {
                assert!(a.phrase.split(' ').any(|w| w == a.noun), "{}", a.phrase);
                seen.push(a.noun);
                for b in &s.objects[i + 1..] {
                    let alike = a.colour == b.colour && shape_of(a.noun) == shape_of(b.noun);
                    assert!(!alike, "seed {seed}: {} and {}", a.phrase, b.phrase);
                }
            }
        }
        for noun in NOUNS {
            assert!(seen.contains(&noun), "no {noun} in 200 scenes");
        }
    }

    /// About half the scenes hold one kind of object on the table, told apart by colour.
    #[test]
    fn half_the_scenes_hold_one_kind_of_object() {
        let one_kind = (0..100)
            .filter(|&seed| {
                let s = grounding_scene(seed, 16).unwrap();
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
}
