//! Colour-swap augmentation of demo samples: the benchmark's named colours
//! ([`bridgevla_sim::scene::colours`]) permuted at random, in the cloud and in the
//! instruction alike. A demo of "push the red button" beside a blue and a green one
//! then also shows what "push the blue button" asks for, so that a few demos of a task
//! teach the variations they never show.
//!
//! A point is of named colour `k` when its RGB is that colour's albedo times one gain
//! of the benchmark's white lighting (the ambient term to full light), rounded: what its
//! cameras render of an object of that colour. Repainted,
//! the point takes the new colour's albedo times the same gain, which is what the
//! cameras would have rendered had the object been of the new colour. The greys
//! (white, black) are left out: a grey of any brightness is a shade of each of them, so
//! a pale grey block would pass for white.

use crate::samples::Sample;
use bridgevla_geom::{Frame, PointCloud};
use rand::Rng;
use rand::seq::SliceRandom;
use std::ops::RangeInclusive;
use std::sync::OnceLock;

/// The gains a shade of a named colour may have: the lighting's ambient term (0.45)
/// to full light, with a little room for rounding.
const GAINS: RangeInclusive<f32> = 0.44..=1.01;
/// How far (per channel, of 255) a shade may be from its colour's albedo times its
/// gain: the cameras round, and a little more for the float arithmetic.
const ROUNDING: f32 = 0.5 + 1e-3;
/// Points of each colour the instruction names that a cloud must show for a swap.
/// With fewer, that colour is not on camera as the palette has it (recordings of
/// another simulator, a light of another colour), and renaming it would mislabel the
/// sample, so the sample is left as it is.
const MIN_POINTS: usize = 8;

/// The named colours, and how to tell and repaint their shades.
#[derive(Debug, Clone)]
pub struct ColourSwap {
    names: Vec<String>,
    /// Each colour's albedo as the cameras store it (0-255 per channel).
    albedos: Vec<[f32; 3]>,
}

/// `text` cut into words and what follows each (one non-alphanumeric character or
/// nothing), in order: joined again, the pieces give `text` back.
fn words(text: &str) -> impl Iterator<Item = (&str, &str)> {
    text.split_inclusive(|c: char| !c.is_alphanumeric())
        .map(|piece| match piece.char_indices().next_back() {
            Some((i, c)) if !c.is_alphanumeric() => (&piece[..i], &piece[i..]),
            _ => (piece, ""),
        })
}

impl ColourSwap {
    /// The benchmark's named colours (`colours.toml` of the simulator) but the greys.
    pub fn benchmark() -> &'static Self {
        static SWAP: OnceLock<ColourSwap> = OnceLock::new();
        SWAP.get_or_init(|| {
            let mut swap = Self {
                names: Vec::new(),
                albedos: Vec::new(),
            };
            for colour in bridgevla_sim::scene::colours() {
                let albedo = bridgevla_sim::scene::colour_bytes(colour.rgb).map(f32::from);
                if !(albedo[0] == albedo[1] && albedo[1] == albedo[2]) {
                    swap.names.push(colour.name.clone());
                    swap.albedos.push(albedo);
                }
            }
            swap
        })
    }

    /// The named colour that `rgb` is a shade of, and the shade's gain: the colour
    /// whose albedo times one gain in [`GAINS`] rounds to `rgb` in every channel.
    pub fn shade_of(&self, rgb: [u8; 3]) -> Option<(usize, f32)> {
        self.albedos.iter().enumerate().find_map(|(k, &a)| {
            let (mut low, mut high) = (*GAINS.start(), *GAINS.end());
            for (&p, &a) in rgb.iter().zip(&a) {
                let p = f32::from(p);
                if a == 0.0 {
                    if p != 0.0 {
                        return None;
                    }
                } else {
                    low = low.max((p - ROUNDING) / a);
                    high = high.min((p + ROUNDING) / a);
                }
            }
            (low <= high).then_some((k, 0.5 * (low + high)))
        })
    }

    /// Colour `k`'s shade of gain `gain`, as the cameras would render it.
    pub fn paint(&self, k: usize, gain: f32) -> [u8; 3] {
        self.albedos[k].map(|v| (v * gain).round().min(255.0) as u8)
    }

    /// The index of the colour named `word`, if it names one.
    fn colour_named(&self, word: &str) -> Option<usize> {
        self.names.iter().position(|n| n == word)
    }

    /// The named colours `text` names, each once, in the order it names them.
    pub fn named_in(&self, text: &str) -> Vec<usize> {
        let mut named = Vec::new();
        for (word, _) in words(text) {
            if let Some(k) = self.colour_named(word)
                && !named.contains(&k)
            {
                named.push(k);
            }
        }
        named
    }

    /// `text` with each colour name `k` replaced by the name of `permutation[k]`.
    pub fn rename(&self, text: &str, permutation: &[usize]) -> String {
        let mut out = String::with_capacity(text.len());
        for (word, after) in words(text) {
            match self.colour_named(word) {
                Some(k) => out.push_str(&self.names[permutation[k]]),
                None => out.push_str(word),
            }
            out.push_str(after);
        }
        out
    }

    /// Repaints `sample` under a random permutation of the named colours, cloud and
    /// instruction alike, when its instruction names a colour and its cloud shows
    /// every colour the instruction names; returns whether it did.
    pub fn apply(&self, sample: &mut Sample, rng: &mut impl Rng) -> bool {
        self.repaint(&mut sample.cloud, &mut sample.instruction, rng)
    }

    /// [`ColourSwap::apply`] on a cloud and its instruction.
    pub fn repaint<F: Frame>(
        &self,
        cloud: &mut PointCloud<F>,
        instruction: &mut String,
        rng: &mut impl Rng,
    ) -> bool {
        let named = self.named_in(instruction);
        if named.is_empty() {
            return false;
        }
        let shades: Vec<_> = cloud.colors().iter().map(|&c| self.shade_of(c)).collect();
        let mut counts = vec![0usize; self.names.len()];
        for &(k, _) in shades.iter().flatten() {
            counts[k] += 1;
        }
        if named.iter().any(|&k| counts[k] < MIN_POINTS) {
            return false;
        }
        let mut permutation: Vec<usize> = (0..self.names.len()).collect();
        permutation.shuffle(rng);
        for (colour, shade) in cloud.colors_mut().iter_mut().zip(&shades) {
            if let Some((k, gain)) = *shade {
                *colour = self.paint(permutation[k], gain);
            }
        }
        *instruction = self.rename(instruction, &permutation);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::samples::Target;
    use bridgevla_geom::Pose;
    use bridgevla_policy::RobotState;
    use bridgevla_sim::Env;
    use bridgevla_sim::scene::{collider_colour, collider_object_id};
    use glam::Vec3;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn swap() -> &'static ColourSwap {
        ColourSwap::benchmark()
    }

    fn index(name: &str) -> usize {
        swap().names.iter().position(|n| n == name).unwrap()
    }

    /// What the cameras render of albedo `a` (0-255) at gain `gain`.
    fn render(a: [f32; 3], gain: f32) -> [u8; 3] {
        a.map(|v| (v * gain).round().min(255.0) as u8)
    }

    #[test]
    fn every_shade_of_a_named_colour_is_told_as_that_colour() {
        for (k, &a) in swap().albedos.iter().enumerate() {
            for step in 0..=110 {
                let gain = 0.45 + 0.005 * step as f32;
                let (found, g) = swap()
                    .shade_of(render(a, gain))
                    .unwrap_or_else(|| panic!("{} at gain {gain}: no colour", swap().names[k]));
                assert_eq!(found, k, "{} at gain {gain}", swap().names[k]);
                assert!((g - gain).abs() < 0.02, "gain {g} for {gain}");
                let (painted, rendered) = (swap().paint(k, g), render(a, gain));
                for c in 0..3 {
                    assert!(
                        painted[c].abs_diff(rendered[c]) <= 1,
                        "{painted:?} {rendered:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_greys_are_left_out() {
        assert!(swap().names.contains(&"red".to_string()));
        for grey in ["white", "black"] {
            assert!(!swap().names.contains(&grey.to_string()));
        }
        assert_eq!(
            swap().named_in("the white and the red cube"),
            [index("red")]
        );
        assert_eq!(swap().shade_of([230, 230, 230]), None);
    }

    /// In rendered scenes of the benchmark tasks that name colours (the samples a swap
    /// repaints), a pixel told as a named colour lies on an object with a part of that
    /// colour (table, gripper, housings, jar lids and blocks of grey have none), and
    /// each colour the variation names is on camera. (A dim pixel of a colour within a
    /// few per cent of a named one, such as put_groceries' soup tin beside red, may pass
    /// for it; those tasks name no colour, so their samples are never repainted.)
    #[test]
    fn in_rendered_scenes_only_parts_of_a_named_colour_are_told_as_one() {
        let mut tasks = 0;
        for (i, task) in bridgevla_sim::all_tasks().into_iter().enumerate() {
            let (task, variation) = (task.name(), i % task.variations());
            let env = Env::new(task, variation, 7, 64).unwrap();
            if swap().named_in(&env.instructions()[0]).is_empty() {
                continue;
            }
            tasks += 1;
            let mut colours_of: std::collections::HashMap<u32, Vec<[u8; 3]>> = Default::default();
            for (_, collider) in env.scene.world.colliders.iter() {
                let data = collider.user_data;
                colours_of
                    .entry(collider_object_id(data))
                    .or_default()
                    .push(collider_colour(data));
            }
            let mut counts = vec![0; swap().names.len()];
            for camera in env.observe().cameras {
                for (rgb, id) in camera.rgb.data.iter().zip(&camera.mask) {
                    let Some((k, _)) = swap().shade_of(*rgb) else {
                        continue;
                    };
                    counts[k] += 1;
                    let albedo = swap().albedos[k].map(|v| v as u8);
                    assert!(
                        colours_of.get(id).is_some_and(|c| c.contains(&albedo)),
                        "{task}: a pixel {rgb:?} of object {id} told as {}",
                        swap().names[k]
                    );
                }
            }
            for k in swap().named_in(&env.instructions()[0]) {
                assert!(
                    counts[k] >= MIN_POINTS,
                    "{task}: {} unseen",
                    swap().names[k]
                );
            }
        }
        assert!(tasks >= 6, "{tasks} tasks name a colour");
    }

    fn sample(instruction: &str, colours: &[[u8; 3]]) -> Sample {
        let points = (0..colours.len()).map(|i| Vec3::splat(i as f32)).collect();
        Sample {
            cloud: PointCloud::new(points, colours.to_vec()).unwrap(),
            instruction: instruction.into(),
            state: RobotState::at(true, 0),
            target: Target {
                pose: Pose::from_translation(Vec3::ZERO),
                gripper_open: false,
                ignore_collisions: false,
            },
        }
    }

    #[test]
    fn a_swap_repaints_cloud_and_instruction_alike() {
        let (red, blue) = (index("red"), index("blue"));
        let table = [158, 122, 84];
        let mut colours = vec![render(swap().albedos[red], 0.7); 10];
        colours.extend(vec![render(swap().albedos[blue], 0.9); 10]);
        colours.push(table);
        let before = sample("push the red button, not the blue one", &colours);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut after = before.clone();
        assert!(swap().apply(&mut after, &mut rng));
        let new_red = swap().shade_of(after.cloud.colors()[0]).unwrap().0;
        let new_blue = swap().shade_of(after.cloud.colors()[10]).unwrap().0;
        assert_ne!(new_red, new_blue);
        assert_eq!(
            after.instruction,
            format!(
                "push the {} button, not the {} one",
                swap().names[new_red],
                swap().names[new_blue]
            )
        );
        assert_eq!(
            after.cloud.colors()[0],
            render(swap().albedos[new_red], 0.7)
        );
        assert_eq!(after.cloud.colors()[20], table, "not a named colour: kept");
        assert_eq!(after.cloud.points(), before.cloud.points());
        assert_eq!(after.target, before.target);
    }

    #[test]
    fn samples_a_swap_would_mislabel_are_left_alone() {
        let red = render(swap().albedos[index("red")], 0.8);
        // No colour named: nothing to learn from a repaint.
        let mut plain = sample("open the top drawer", &[red; 10]);
        assert!(!swap().apply(&mut plain, &mut ChaCha8Rng::seed_from_u64(0)));
        assert_eq!(plain.cloud.colors(), &[red; 10]);
        // "blue" named but not on camera as the palette has it (another simulator's blue).
        let mut other = sample("push the blue button", &[red, [0, 0, 255], [0, 0, 250]]);
        let before = other.clone();
        assert!(!swap().apply(&mut other, &mut ChaCha8Rng::seed_from_u64(0)));
        assert_eq!(other.instruction, before.instruction);
        assert_eq!(other.cloud, before.cloud);
    }

    #[test]
    fn renaming_keeps_every_other_character() {
        let identity: Vec<usize> = (0..swap().names.len()).collect();
        let mut swapped = identity.clone();
        swapped.swap(index("red"), index("green"));
        for text in [
            "",
            "red",
            "reddish red!",
            "  red,green  ",
            "the red-green cup.",
        ] {
            assert_eq!(swap().rename(text, &identity), text);
        }
        assert_eq!(
            swap().rename("the red-green cup, reddish.", &swapped),
            "the green-red cup, reddish."
        );
        assert_eq!(
            swap().named_in("green, red and green"),
            [index("green"), index("red")]
        );
    }
}
