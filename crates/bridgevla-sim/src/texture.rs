//! Procedural textures in an object's own coordinates, so that they move with the
//! object: a brightness pattern in `[1 - contrast, 1]` that multiplies the colour of
//! every part of the object (its hue is kept, so a named colour stays that colour).

use glam::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The kinds of pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Squares of side `period` (m).
    Checker { period: f32 },
    /// Bands of width `period` (m) across the object's local `axis` (0, 1 or 2).
    Stripes { period: f32, axis: usize },
    /// Smooth value noise with features about `period` (m) across.
    Noise { period: f32 },
    /// Rings about the local z axis, `period` (m) apart, bent by noise: wood-like grain.
    Wood { period: f32 },
}

/// A pattern and how strongly it darkens.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texture {
    pub pattern: Pattern,
    /// 0 (no pattern) to 1 (the dark parts black).
    pub contrast: f32,
}

impl Texture {
    /// A pattern of a random kind, scale (1 to 4 cm features) and contrast (0.3 to 0.6).
    pub fn random(rng: &mut ChaCha8Rng) -> Self {
        let period = rng.random_range(0.01..0.04);
        let pattern = match rng.random_range(0..4) {
            0 => Pattern::Checker { period },
            1 => Pattern::Stripes {
                period,
                axis: rng.random_range(0..3),
            },
            2 => Pattern::Noise { period },
            _ => Pattern::Wood { period },
        };
        Self {
            pattern,
            contrast: rng.random_range(0.3..0.6),
        }
    }

    /// The brightness factor at `local`, a point in the object's frame (m).
    pub fn brightness(&self, local: Vec3) -> f32 {
        let value = match self.pattern {
            Pattern::Checker { period } => {
                let cell = (local / period).floor();
                ((cell.x + cell.y + cell.z).rem_euclid(2.0) == 0.0) as u8 as f32
            }
            Pattern::Stripes { period, axis } => {
                ((local[axis] / period).floor().rem_euclid(2.0) == 0.0) as u8 as f32
            }
            Pattern::Noise { period } => value_noise(local / period),
            Pattern::Wood { period } => {
                let r = (local.x * local.x + local.y * local.y).sqrt();
                let bent = r / period + 0.6 * value_noise(local / (4.0 * period));
                (0.5 + 0.5 * (std::f32::consts::TAU * bent).cos()).powi(3)
            }
        };
        1.0 - self.contrast * (1.0 - value)
    }
}

/// A hash of a lattice point to [0, 1).
fn lattice(x: i32, y: i32, z: i32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    (h & 0xffff) as f32 / 65536.0
}

/// Trilinear interpolation of [`lattice`] values, smoothed: continuous noise in [0, 1).
fn value_noise(p: Vec3) -> f32 {
    let base = p.floor();
    let f = p - base;
    let s = f * f * (Vec3::splat(3.0) - 2.0 * f);
    let (x, y, z) = (base.x as i32, base.y as i32, base.z as i32);
    let mut total = 0.0;
    for corner in 0..8 {
        let (dx, dy, dz) = (corner & 1, corner >> 1 & 1, corner >> 2 & 1);
        let weight = |d: i32, t: f32| if d == 1 { t } else { 1.0 - t };
        total +=
            weight(dx, s.x) * weight(dy, s.y) * weight(dz, s.z) * lattice(x + dx, y + dy, z + dz);
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_pattern_varies_within_its_contrast() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for pattern in [
            Pattern::Checker { period: 0.02 },
            Pattern::Stripes {
                period: 0.02,
                axis: 1,
            },
            Pattern::Noise { period: 0.02 },
            Pattern::Wood { period: 0.02 },
        ] {
            let texture = Texture {
                pattern,
                contrast: 0.5,
            };
            let values: Vec<f32> = (0..400)
                .map(|_| {
                    let p = Vec3::new(
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                    );
                    texture.brightness(p)
                })
                .collect();
            let (lo, hi) = values
                .iter()
                .fold((1f32, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
            assert!(
                lo >= 0.5 - 1e-6 && hi <= 1.0 + 1e-6,
                "{pattern:?}: {lo}..{hi}"
            );
            assert!(hi - lo > 0.25, "{pattern:?} barely varies: {lo}..{hi}");
        }
    }

    #[test]
    fn the_noise_is_continuous() {
        let p = Vec3::new(0.3, 1.7, -2.2);
        let step = Vec3::splat(1e-3);
        assert!((value_noise(p) - value_noise(p + step)).abs() < 0.01);
    }
}
