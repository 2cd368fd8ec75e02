//! One sample -> what the network sees and must predict in both passes.
//!
//! Pass 1 renders the whole workspace cube; pass 2 renders the cloud zoomed by 4
//! around the ground truth plus uniform noise (+-0.1 cube units, the reference's
//! training recipe). The cloud and target are first moved together by one random
//! rigid transform (translation +-12.5 % of the workspace, yaw +-45 degrees unless the
//! run's config says otherwise).

pub use bridgevla_policy::{Preparer, SIGMA};

use crate::Result;
use crate::samples::Sample;
use bridgevla_data::grounding::{GroundingRecord, letterbox};
use bridgevla_geom::heatmap::{Heatmap, PRETRAIN_SIGMA, target_heatmaps};
use bridgevla_geom::{
    Cube, CubePoint, DQuat, PixelCoord, PointCloud, Pose, RigidAugmentation, World, WorldPoint,
    Zoom,
};
use bridgevla_model::PaliGemma;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Noise on the pass-2 zoom centre during training (cube units).
pub const ZOOM_NOISE: f32 = 0.1;

/// The network inputs and labels of one sample.
#[derive(Debug, Clone)]
pub struct Inputs {
    /// `[V, 3, S, S]` per pass.
    pub pixels: [Tensor; 2],
    /// Target probability maps `[V, S, S]` per pass.
    pub targets: [Tensor; 2],
    /// The target in each pass's cube frame (the regression ablation's label).
    pub positions: [CubePoint; 2],
    /// The pass-2 target's pixel in each view (where the action heads read features).
    pub points: Vec<PixelCoord>,
    pub rotation: [usize; 3],
    pub gripper: u32,
    pub collision: u32,
    pub prompt: Vec<u32>,
}

/// Stage-1 (grounding) inputs: the pass-1 views of a labelled scene and the named
/// object's target maps (the heatmap head) and position (the regression ablation).
#[derive(Debug, Clone)]
pub struct GroundingInputs {
    /// `[V, 3, S, S]`.
    pub pixels: Tensor,
    /// `[V, S, S]`.
    pub targets: Tensor,
    pub position: CubePoint,
    pub prompt: Vec<u32>,
}

/// The target probability maps `[V, S, S]` of a cube point.
fn targets(prep: &Preparer, point: CubePoint) -> Result<Tensor> {
    let size = prep.renderer.size();
    let maps = target_heatmaps(&prep.renderer, point, SIGMA)?;
    let values: Vec<f32> = maps.into_iter().flat_map(|m| m.into_values()).collect();
    Ok(Tensor::from_vec(values, (3, size, size), &prep.device)?)
}

/// `cloud` and `pose` moved by the random rigid transform of `seed`, the cloud cropped
/// to the workspace and in cube coordinates.
fn augmented(
    prep: &Preparer,
    augmentation: &RigidAugmentation,
    cloud: &PointCloud<World>,
    pose: &Pose,
    seed: u64,
) -> (PointCloud<Cube>, Pose) {
    let (mut cloud, pose) = augmentation.apply(cloud, pose, &prep.bounds, seed);
    cloud.crop(&prep.bounds);
    (cloud.to_cube(&prep.bounds), pose)
}

impl Inputs {
    /// A training example from `sample`, moved by `augmentation`, its transform and the
    /// zoom noise drawn from `seed`.
    pub fn training(
        prep: &Preparer,
        sample: &Sample,
        augmentation: &RigidAugmentation,
        seed: u64,
    ) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (cube, pose) = augmented(
            prep,
            augmentation,
            &sample.cloud,
            &sample.target.pose,
            rng.random(),
        );
        let target = prep.bounds.to_cube(WorldPoint(pose.translation));
        let (pixels1, _) = prep.views(&cube)?;
        let targets1 = targets(prep, target)?;
        let mut noise = || rng.random_range(-ZOOM_NOISE..=ZOOM_NOISE);
        let centre = CubePoint(target.0 + glam::Vec3::new(noise(), noise(), noise()));
        let zoom = Zoom::around(centre);
        let zoomed_target = zoom.apply(target);
        let (pixels2, _) = prep.views(&cube.zoomed(&zoom))?;
        let targets2 = targets(prep, zoomed_target)?;
        let q = pose.rotation;
        let rotation = prep.bins.quat_to_bins(DQuat::from_xyzw(
            q.x as f64, q.y as f64, q.z as f64, q.w as f64,
        ))?;
        Ok(Inputs {
            pixels: [pixels1, pixels2],
            targets: [targets1, targets2],
            positions: [target, zoomed_target],
            points: prep.renderer.project(zoomed_target).to_vec(),
            rotation,
            gripper: u32::from(sample.target.gripper_open),
            collision: u32::from(sample.target.ignore_collisions),
            prompt: prep.prompt(&sample.instruction, sample.state)?,
        })
    }
}

impl GroundingInputs {
    /// A grounding example: `cloud` and the named object's `centre` moved by one random
    /// rigid transform (the reference's ranges), the workspace rendered, `phrase` as prompt.
    pub fn of_scene(
        prep: &Preparer,
        cloud: &PointCloud<World>,
        centre: WorldPoint,
        phrase: &str,
        seed: u64,
    ) -> Result<Self> {
        let (cube, pose) = augmented(
            prep,
            &RigidAugmentation::default(),
            cloud,
            &Pose::from_translation(centre.0),
            seed,
        );
        let (pixels, _) = prep.views(&cube)?;
        let target = prep.bounds.to_cube(WorldPoint(pose.translation));
        Ok(GroundingInputs {
            pixels,
            targets: targets(prep, target)?,
            position: target,
            prompt: prep.tokenizer.encode(phrase)?,
        })
    }

    /// A 2D grounding record as one view: the image letterboxed to the view size, the
    /// target the average of Gaussians at its boxes' centres (the reference's stage 1).
    pub fn of_record(prep: &Preparer, record: &GroundingRecord) -> Result<Self> {
        let size = prep.renderer.size();
        let view = letterbox(record, size)?;
        let centres: Vec<PixelCoord> = view
            .centres()
            .into_iter()
            .map(|(u, v)| PixelCoord { u, v })
            .collect();
        let map = Heatmap::multi_target(size, &centres, PRETRAIN_SIGMA)?;
        Ok(GroundingInputs {
            pixels: PaliGemma::pixels_from_rgb(&view.rgb, size, &prep.device)?.unsqueeze(0)?,
            targets: Tensor::from_vec(map.into_values(), (1, size, size), &prep.device)?,
            // Unused: records train heatmaps only (the config refuses regression with them).
            position: CubePoint(glam::Vec3::splat(0.5)),
            prompt: prep.tokenizer.encode(&record.prompt)?,
        })
    }
}

/// A batch of [`GroundingInputs`].
pub struct GroundingBatch {
    /// `[B, V, 3, S, S]`.
    pub pixels: Tensor,
    /// `[B, V, S, S]`.
    pub targets: Tensor,
    /// `[B, 3]`, cube coordinates.
    pub positions: Tensor,
    pub prompts: Vec<Vec<u32>>,
}

impl GroundingBatch {
    pub fn stack(items: &[GroundingInputs]) -> Result<Self> {
        let pixels: Vec<&Tensor> = items.iter().map(|i| &i.pixels).collect();
        let targets: Vec<&Tensor> = items.iter().map(|i| &i.targets).collect();
        // Stacking fails on an empty batch, so the pixels also give the device.
        let pixels = Tensor::stack(&pixels, 0)?;
        Ok(Self {
            positions: positions_tensor(items.iter().map(|i| i.position), pixels.device())?,
            pixels,
            targets: Tensor::stack(&targets, 0)?,
            prompts: items.iter().map(|i| i.prompt.clone()).collect(),
        })
    }
}

/// Cube-frame points as a `[N, 3]` tensor (the regression head's targets).
fn positions_tensor(
    points: impl ExactSizeIterator<Item = CubePoint>,
    device: &Device,
) -> Result<Tensor> {
    let n = points.len();
    let values: Vec<f32> = points.flat_map(|p| p.0.to_array()).collect();
    Ok(Tensor::from_vec(values, (n, 3), device)?)
}

/// A batch of [`Inputs`] stacked along a new first axis.
pub struct Batch {
    pub pixels: [Tensor; 2],
    pub targets: [Tensor; 2],
    /// `[B, 3]` per pass.
    pub positions: [Tensor; 2],
    pub points: Vec<Vec<PixelCoord>>,
    pub rotation: Vec<[usize; 3]>,
    pub gripper: Vec<u32>,
    pub collision: Vec<u32>,
    pub prompts: Vec<Vec<u32>>,
}

impl Batch {
    pub fn stack(items: &[Inputs]) -> Result<Self> {
        let stack = |f: &dyn Fn(&Inputs) -> &Tensor| -> Result<Tensor> {
            let parts: Vec<&Tensor> = items.iter().map(f).collect();
            Ok(Tensor::stack(&parts, 0)?)
        };
        // Stacking fails on an empty batch, so the pixels also give the device.
        let pixels = [stack(&|i| &i.pixels[0])?, stack(&|i| &i.pixels[1])?];
        let positions = |pass: usize| {
            positions_tensor(items.iter().map(|i| i.positions[pass]), pixels[0].device())
        };
        Ok(Self {
            positions: [positions(0)?, positions(1)?],
            pixels,
            targets: [stack(&|i| &i.targets[0])?, stack(&|i| &i.targets[1])?],
            points: items.iter().map(|i| i.points.clone()).collect(),
            rotation: items.iter().map(|i| i.rotation).collect(),
            gripper: items.iter().map(|i| i.gripper).collect(),
            collision: items.iter().map(|i| i.collision).collect(),
            prompts: items.iter().map(|i| i.prompt.clone()).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::samples::Target;
    use bridgevla_geom::rotation::angle_between;
    use bridgevla_model::preset::preset;
    use bridgevla_model::tokenizer::instruction_tokenizer;
    use bridgevla_model::{PromptTokenizer, RobotState};
    use glam::{Quat, Vec3};

    /// The rotation label of `seed`'s example, degrees from the demo's orientation.
    fn label_turn(prep: &Preparer, sample: &Sample, aug: &RigidAugmentation, seed: u64) -> f64 {
        let inputs = Inputs::training(prep, sample, aug, seed).unwrap();
        let label = prep.bins.bins_to_quat(inputs.rotation).unwrap();
        angle_between(label, sample.target.pose.rotation.as_dquat()).to_degrees()
    }

    #[test]
    fn the_rotation_label_turns_within_the_augmentation_yaw() {
        let config = preset("tiny").unwrap();
        let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
        let prep = Preparer::new(&config, tokenizer, &Device::Cpu).unwrap();
        let centre = prep.bounds.center();
        let points: Vec<Vec3> = (0..64)
            .map(|i| centre + Vec3::new((i % 8) as f32, (i / 8) as f32, 0.0) * 0.02)
            .collect();
        let sample = Sample {
            cloud: PointCloud::new(points, vec![[200, 40, 40]; 64]).unwrap(),
            instruction: "pick up the ring".into(),
            state: RobotState::at(true, 0),
            target: Target {
                pose: Pose::new(
                    Quat::from_rotation_z(1.2) * Quat::from_rotation_x(std::f32::consts::PI),
                    centre,
                ),
                gripper_open: false,
                ignore_collisions: false,
            },
        };
        // Bins of 5 degrees on three axes: a label is within 5 degrees of its pose.
        let turns = |augment_yaw_deg: f32| {
            let aug = TrainConfig {
                augment_yaw_deg,
                ..TrainConfig::default()
            }
            .augmentation();
            (0..24)
                .map(|seed| label_turn(&prep, &sample, &aug, seed))
                .fold(0.0, f64::max)
        };
        let none = turns(0.0);
        assert!(none < 5.0, "{none}");
        let small = turns(15.0);
        assert!((8.0..20.0).contains(&small), "{small}");
        let reference = turns(45.0);
        assert!(reference > 30.0, "{reference}");
    }
}
