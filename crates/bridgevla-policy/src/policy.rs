//! Coarse-to-fine inference: cameras or a cloud -> three views -> pass 1 -> translation
//! -> zoom -> pass 2 -> the full action. The one function the evaluator, the server and
//! users call.

use crate::preparer::{Preparer, SIGMA};
use crate::{Action, PolicyError, Result};
use bridgevla_data::{CameraFrame, fused_cloud};
use bridgevla_geom::heatmap::{decode, target_heatmaps};
use bridgevla_geom::{
    Cube, CubePoint, Heatmap, PointCloud, Pose, Quat, Vec3, ViewImage, World, WorldPoint, Zoom,
};
use bridgevla_model::{BridgeVla, PromptTokenizer, Translation};
use candle_core::{D, Device, Tensor};
use std::path::Path;

/// A trained BridgeVLA ready to act.
pub struct Policy {
    pub model: BridgeVla,
    pub preparer: Preparer,
}

/// An action and what led to it, for pictures.
pub struct Prediction {
    pub action: Action,
    /// The rendered views of pass 1 and pass 2.
    pub views: [[ViewImage; 3]; 2],
    /// The predicted probability maps of both passes.
    pub heatmaps: [[Heatmap; 3]; 2],
    /// Pass 1's position (the zoom centre), world frame.
    pub coarse: WorldPoint,
}

impl Policy {
    pub fn new(model: BridgeVla, tokenizer: PromptTokenizer, device: &Device) -> Result<Self> {
        let preparer = Preparer::new(model.config(), tokenizer, device)?;
        Ok(Self { model, preparer })
    }

    /// Loads a checkpoint folder (`config.json`, `model.safetensors`, `tokenizer.json`).
    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        let (model, _) = BridgeVla::from_dir(dir, device, false, 0)?;
        let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
        Self::new(model, tokenizer, device)
    }

    /// One pass: the image tokens, the three probability maps and the decoded target
    /// in the pass's cube frame. A regression model's "maps" are Gaussians around its
    /// regressed point, so that pictures show where it points either way.
    fn pass(&self, pixels: &Tensor, prompt: &[u32]) -> Result<(Tensor, [Heatmap; 3], CubePoint)> {
        let out = self.model.pass(&pixels.unsqueeze(0)?, &[prompt.to_vec()])?;
        let renderer = &self.preparer.renderer;
        match &out.translation {
            Translation::Heatmaps(heatmaps) => {
                let mut maps = Vec::with_capacity(3);
                for v in 0..3 {
                    let logits: Vec<f32> = heatmaps.get(0)?.get(v)?.flatten_all()?.to_vec1()?;
                    maps.push(Heatmap::new(renderer.size(), logits)?.softmax());
                }
                let maps: [Heatmap; 3] = maps
                    .try_into()
                    .map_err(|_| PolicyError::Observation("expected three heatmaps".into()))?;
                let point = decode(&maps)?.point;
                Ok((out.tokens, maps, point))
            }
            Translation::Position(position) => {
                let p: Vec<f32> = position.get(0)?.to_vec1()?;
                if p.len() != 3 || p.iter().any(|x| !x.is_finite()) {
                    return Err(PolicyError::Observation(format!(
                        "the regressed position is {p:?}, not three finite coordinates"
                    )));
                }
                // The zoom and the feature lookup need a point inside the cube.
                let point =
                    CubePoint(Vec3::new(p[0], p[1], p[2]).clamp(Vec3::splat(-1.0), Vec3::ONE));
                let maps = target_heatmaps(renderer, point, SIGMA)?;
                Ok((out.tokens, maps, point))
            }
        }
    }

    /// `cloud` cropped to the workspace, in cube coordinates; an error when nothing is left.
    fn workspace_cloud(&self, mut cloud: PointCloud<World>) -> Result<PointCloud<Cube>> {
        let bounds = &self.preparer.bounds;
        cloud.crop(bounds);
        if cloud.is_empty() {
            return Err(PolicyError::Observation(
                "the observation has no point inside the workspace".into(),
            ));
        }
        Ok(cloud.to_cube(bounds))
    }

    /// Pass 1 alone: where in the workspace the model puts `phrase` (world frame), as
    /// grounding pre-training teaches it ("the red block").
    pub fn locate(&self, cloud: PointCloud<World>, phrase: &str) -> Result<WorldPoint> {
        let p = &self.preparer;
        let (pixels, _) = p.views(&self.workspace_cloud(cloud)?)?;
        let (_, _, point) = self.pass(&pixels, &p.tokenizer.encode(phrase)?)?;
        Ok(p.bounds.to_world(point))
    }

    /// The action for RGB-D `cameras` (fused into one base-frame cloud) under
    /// `instruction`, seen with the gripper open (`gripper_open`) or closed.
    pub fn act(
        &self,
        cameras: &[CameraFrame],
        instruction: &str,
        gripper_open: bool,
    ) -> Result<Prediction> {
        if cameras.is_empty() {
            return Err(PolicyError::Observation(
                "the observation has no camera".into(),
            ));
        }
        self.act_on_cloud(fused_cloud(cameras)?, instruction, gripper_open)
    }

    /// The action for a fused world-frame cloud (cropped to the workspace here) seen
    /// with the gripper open (`gripper_open`) or closed.
    pub fn act_on_cloud(
        &self,
        cloud: PointCloud<World>,
        instruction: &str,
        gripper_open: bool,
    ) -> Result<Prediction> {
        let p = &self.preparer;
        let cube = self.workspace_cloud(cloud)?;
        let prompt = p.prompt(instruction, gripper_open)?;
        let (pixels1, views1) = p.views(&cube)?;
        let (_, maps1, coarse) = self.pass(&pixels1, &prompt)?;
        let zoom = Zoom::around(coarse);
        let (pixels2, views2) = p.views(&cube.zoomed(&zoom))?;
        let (tokens, maps2, fine) = self.pass(&pixels2, &prompt)?;
        let points = vec![p.renderer.project(fine).to_vec()];
        let heads = self.model.actions(&tokens, &points, None, false)?;
        let mut bins = [0usize; 3];
        for (axis, logits) in heads.rotation.iter().enumerate() {
            bins[axis] = logits.argmax(D::Minus1)?.get(0)?.to_scalar::<u32>()? as usize;
        }
        let q = p.bins.bins_to_quat(bins)?;
        let rotation = Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32);
        let flag = |t: &Tensor| -> Result<bool> {
            Ok(t.argmax(D::Minus1)?.get(0)?.to_scalar::<u32>()? == 1)
        };
        let world = p.bounds.to_world(CubePoint(zoom.invert(fine).0));
        Ok(Prediction {
            action: Action {
                pose: Pose::new(rotation, world.0),
                gripper_open: flag(&heads.gripper)?,
                ignore_collisions: flag(&heads.collision)?,
            },
            views: [views1, views2],
            heatmaps: [maps1, maps2],
            coarse: p.bounds.to_world(coarse),
        })
    }
}
