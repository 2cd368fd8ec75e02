//! One sample -> what the network sees and must predict in both passes.
//!
//! Pass 1 renders the whole workspace cube; pass 2 renders the cloud zoomed by 4
//! around the ground truth plus uniform noise (+-0.1 cube units, the reference's
//! training recipe). The cloud and target are first moved together by one random
//! rigid transform (translation +-12.5 % of the workspace, yaw +-45 degrees).

use crate::Result;
use crate::samples::Sample;
use bridgevla_geom::heatmap::target_heatmaps;
use bridgevla_geom::{
    Bounds, Cube, CubePoint, DQuat, PixelCoord, PointCloud, Pose, Renderer, RigidAugmentation,
    RotationBins, Vec3, ViewImage, World, WorldPoint, Zoom,
};
use bridgevla_model::{BridgeVlaConfig, PaliGemma, PaliGemmaConfig, PromptTokenizer, prompt_text};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Standard deviation of the ground-truth Gaussians (pixels), as the reference.
pub const SIGMA: f32 = 1.5;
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

/// Turns samples into [`Inputs`].
#[derive(Debug, Clone)]
pub struct Preparer {
    pub renderer: Renderer,
    pub bounds: Bounds,
    pub augmentation: RigidAugmentation,
    pub bins: RotationBins,
    pub tokenizer: PromptTokenizer,
    /// How prompts are written (the gripper state or not).
    pub prompt_config: BridgeVlaConfig,
    pub device: Device,
}

impl Preparer {
    pub fn new(
        config: &PaliGemmaConfig,
        tokenizer: PromptTokenizer,
        device: &Device,
    ) -> Result<Self> {
        // A trained policy's workspace is the one it was trained with.
        let bounds = match &config.bridgevla.trained_on {
            Some(t) => {
                let [x0, y0, z0, x1, y1, z1] = t.bounds;
                Bounds::new(Vec3::new(x0, y0, z0), Vec3::new(x1, y1, z1))?
            }
            None => Bounds::RLBENCH,
        };
        Ok(Self {
            renderer: Renderer::new(config.vision.image_size),
            bounds,
            augmentation: RigidAugmentation::default(),
            bins: RotationBins::new(config.bridgevla.rotation_bins)?,
            tokenizer,
            prompt_config: config.bridgevla.clone(),
            device: device.clone(),
        })
    }

    /// The tokens of `instruction` for an observation whose gripper is open or closed.
    pub fn prompt(&self, instruction: &str, gripper_open: bool) -> Result<Vec<u32>> {
        Ok(self
            .tokenizer
            .encode(&prompt_text(&self.prompt_config, instruction, gripper_open))?)
    }

    /// The views of a cube-space cloud as pixel values `[V, 3, S, S]`, and the images.
    pub fn views(&self, cloud: &PointCloud<Cube>) -> Result<(Tensor, [ViewImage; 3])> {
        let images = self.renderer.render(cloud);
        let size = self.renderer.size();
        let planes = images
            .iter()
            .map(|v| PaliGemma::pixels_from_rgb(&v.rgb, size, &self.device))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok((Tensor::stack(&planes, 0)?, images))
    }

    fn targets(&self, point: CubePoint) -> Result<Tensor> {
        let size = self.renderer.size();
        let maps = target_heatmaps(&self.renderer, point, SIGMA)?;
        let values: Vec<f32> = maps.into_iter().flat_map(|m| m.into_values()).collect();
        Ok(Tensor::from_vec(values, (3, size, size), &self.device)?)
    }

    /// `cloud` and `pose` moved by the random rigid transform of `seed`, the cloud
    /// cropped to the workspace and in cube coordinates.
    fn augmented(
        &self,
        cloud: &PointCloud<World>,
        pose: &Pose,
        seed: u64,
    ) -> (PointCloud<Cube>, Pose) {
        let (mut cloud, pose) = self.augmentation.apply(cloud, pose, &self.bounds, seed);
        cloud.crop(&self.bounds);
        (cloud.to_cube(&self.bounds), pose)
    }

    /// A training example from `sample`, augmentation and zoom noise drawn from `seed`.
    pub fn training(&self, sample: &Sample, seed: u64) -> Result<Inputs> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (cube, pose) = self.augmented(&sample.cloud, &sample.target.pose, rng.random());
        let target = self.bounds.to_cube(WorldPoint(pose.translation));
        let (pixels1, _) = self.views(&cube)?;
        let targets1 = self.targets(target)?;
        let mut noise = || rng.random_range(-ZOOM_NOISE..=ZOOM_NOISE);
        let centre = CubePoint(target.0 + glam::Vec3::new(noise(), noise(), noise()));
        let zoom = Zoom::around(centre);
        let zoomed_target = zoom.apply(target);
        let (pixels2, _) = self.views(&cube.zoomed(&zoom))?;
        let targets2 = self.targets(zoomed_target)?;
        let q = pose.rotation;
        let rotation = self.bins.quat_to_bins(DQuat::from_xyzw(
            q.x as f64, q.y as f64, q.z as f64, q.w as f64,
        ))?;
        Ok(Inputs {
            pixels: [pixels1, pixels2],
            targets: [targets1, targets2],
            positions: [target, zoomed_target],
            points: self.renderer.project(zoomed_target).to_vec(),
            rotation,
            gripper: u32::from(sample.target.gripper_open),
            collision: u32::from(sample.target.ignore_collisions),
            prompt: self.prompt(&sample.instruction, sample.gripper_open)?,
        })
    }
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

impl Preparer {
    /// A grounding example: `cloud` and the named object's `centre` moved by one random
    /// rigid transform (as in fine-tuning), the workspace rendered, `phrase` as prompt.
    pub fn grounding(
        &self,
        cloud: &PointCloud<World>,
        centre: WorldPoint,
        phrase: &str,
        seed: u64,
    ) -> Result<GroundingInputs> {
        let (cube, pose) = self.augmented(cloud, &Pose::from_translation(centre.0), seed);
        let (pixels, _) = self.views(&cube)?;
        let target = self.bounds.to_cube(WorldPoint(pose.translation));
        Ok(GroundingInputs {
            pixels,
            targets: self.targets(target)?,
            position: target,
            prompt: self.tokenizer.encode(phrase)?,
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
    use bridgevla_model::preset::preset;
    use bridgevla_model::tokenizer::instruction_tokenizer;

    fn preparer(gripper_state_prompt: bool) -> Preparer {
        let mut config = preset("tiny").unwrap();
        config.bridgevla.gripper_state_prompt = gripper_state_prompt;
        let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
        Preparer::new(&config, tokenizer, &Device::Cpu).unwrap()
    }

    #[test]
    fn prompts_carry_the_gripper_state_when_configured() {
        let plain = preparer(false);
        let words = plain.tokenizer.encode("close the jar").unwrap();
        assert_eq!(plain.prompt("close the jar", true).unwrap(), words);
        assert_eq!(plain.prompt("close the jar", false).unwrap(), words);
        let with_state = preparer(true);
        let open = with_state.prompt("close the jar", true).unwrap();
        let closed = with_state.prompt("close the jar", false).unwrap();
        assert_ne!(open, closed);
        // The instruction comes first, unchanged (the state is appended).
        assert!(open.len() > words.len() && closed.len() > words.len());
        assert_eq!(open[..words.len() - 1], words[..words.len() - 1]);
    }
}
