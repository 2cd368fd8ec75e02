//! Coarse-to-fine inference: cameras or a cloud -> three views -> pass 1 -> translation
//! -> zoom -> pass 2 -> the full action. The one function the evaluator, the server and
//! users call.

use crate::preparer::{Preparer, SIGMA};
use crate::{Action, PolicyError, Result, RobotState};
use bridgevla_data::{CameraFrame, fused_cloud};
use bridgevla_geom::heatmap::target_heatmaps;
use bridgevla_geom::{
    Cube, CubePoint, Heatmap, PointCloud, Pose, Quat, Vec3, ViewFusion, ViewImage, World,
    WorldPoint, Zoom,
};
use bridgevla_model::{BridgeVla, PromptTokenizer, Translation};
use candle_core::{D, Device, Tensor};
use rayon::prelude::*;
use std::path::Path;

/// A trained BridgeVLA ready to act.
pub struct Policy {
    pub model: BridgeVla,
    pub preparer: Preparer,
    /// How each pass's three heatmaps decode to one point (default: [`ViewFusion::Product`]).
    pub view_fusion: ViewFusion,
}

/// One observation to act on, as [`Policy::act_batch`] takes it.
pub struct Request {
    /// The fused cloud, base frame (cropped to the workspace by the policy).
    pub cloud: PointCloud<World>,
    pub instruction: String,
    pub state: RobotState,
}

/// A pass's probability maps and the point they decode to, in the pass's cube frame.
type PassMaps = ([Heatmap; 3], CubePoint);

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
        Ok(Self {
            model,
            preparer,
            view_fusion: ViewFusion::default(),
        })
    }

    /// The same policy decoding its heatmaps by `fusion`.
    pub fn with_view_fusion(mut self, fusion: ViewFusion) -> Self {
        self.view_fusion = fusion;
        self
    }

    /// Loads a checkpoint folder (`config.json`, `model.safetensors`, `tokenizer.json`).
    pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Self> {
        Self::from_checkpoint_as(dir, device, candle_core::DType::F32)
    }

    /// [`Policy::from_checkpoint`] with the backbone in `dtype` (f32 or bf16).
    pub fn from_checkpoint_as(
        dir: &Path,
        device: &Device,
        dtype: candle_core::DType,
    ) -> Result<Self> {
        let (model, _) = BridgeVla::from_dir_as(dir, device, false, 0, dtype)?;
        let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
        Self::new(model, tokenizer, device)
    }

    /// One pass over a batch: the image tokens, each sample's three probability maps and
    /// decoded target in the pass's cube frame. A regression model's "maps" are Gaussians
    /// around its regressed point, so that pictures show where it points either way.
    fn pass(&self, pixels: &[Tensor], prompts: &[Vec<u32>]) -> Result<(Tensor, Vec<PassMaps>)> {
        let out = self.model.pass(&Tensor::stack(pixels, 0)?, prompts)?;
        let renderer = &self.preparer.renderer;
        let mut found = Vec::with_capacity(pixels.len());
        for b in 0..pixels.len() {
            found.push(match &out.translation {
                Translation::Heatmaps(heatmaps) => {
                    let mut logits = Vec::with_capacity(3);
                    for v in 0..3 {
                        let values: Vec<f32> = heatmaps.get(b)?.get(v)?.flatten_all()?.to_vec1()?;
                        logits.push(Heatmap::new(renderer.size(), values)?);
                    }
                    let logits: [Heatmap; 3] = logits
                        .try_into()
                        .map_err(|_| PolicyError::Observation("expected three heatmaps".into()))?;
                    let point = self.view_fusion.decode_logits(&logits)?.point;
                    (logits.each_ref().map(Heatmap::softmax), point)
                }
                Translation::Position(position) => {
                    let p: Vec<f32> = position.get(b)?.to_vec1()?;
                    if p.len() != 3 || p.iter().any(|x| !x.is_finite()) {
                        return Err(PolicyError::Observation(format!(
                            "the regressed position is {p:?}, not three finite coordinates"
                        )));
                    }
                    // The zoom and the feature lookup need a point inside the cube.
                    let point =
                        CubePoint(Vec3::new(p[0], p[1], p[2]).clamp(Vec3::splat(-1.0), Vec3::ONE));
                    (target_heatmaps(renderer, point, SIGMA)?, point)
                }
            });
        }
        Ok((out.tokens, found))
    }

    /// `cloud` cropped to the workspace, in cube coordinates; an error when nothing is left.
    fn workspace_cloud(&self, mut cloud: PointCloud<World>) -> Result<PointCloud<Cube>> {
        let bounds = &self.preparer.bounds;
        cloud.crop(bounds);
        if cloud.is_empty() {
            return Err(PolicyError::EmptyWorkspace);
        }
        Ok(cloud.to_cube(bounds))
    }

    /// Pass 1 alone: where in the workspace the model puts `phrase` (world frame), as
    /// grounding pre-training teaches it ("the red block").
    pub fn locate(&self, cloud: PointCloud<World>, phrase: &str) -> Result<WorldPoint> {
        let p = &self.preparer;
        let (pixels, _) = p.views(&self.workspace_cloud(cloud)?)?;
        let (_, found) = self.pass(&[pixels], &[p.tokenizer.encode(phrase)?])?;
        let point = found
            .first()
            .map(|(_, point)| *point)
            .ok_or_else(|| PolicyError::Observation("no prediction".into()))?;
        Ok(p.bounds.to_world(point))
    }

    /// Stage 1's 2D grounding: the peak `(col, row)` of the heatmap of one `size` x
    /// `size` image (the preset's view size) under `phrase`.
    pub fn locate_in_image(&self, rgb: &[[u8; 3]], phrase: &str) -> Result<(usize, usize)> {
        let p = &self.preparer;
        let size = p.renderer.size();
        let pixels = bridgevla_model::PaliGemma::pixels_from_rgb(rgb, size, &p.device)?;
        let out = self.model.pass(
            &pixels.unsqueeze(0)?.unsqueeze(0)?,
            &[p.tokenizer.encode(phrase)?],
        )?;
        let Translation::Heatmaps(heatmaps) = &out.translation else {
            return Err(PolicyError::Observation(
                "2D grounding needs a heatmap translation head, not regression".into(),
            ));
        };
        let logits: Vec<f32> = heatmaps.flatten_all()?.to_vec1()?;
        Ok(Heatmap::new(size, logits)?.argmax())
    }

    /// The action for RGB-D `cameras` (fused into one base-frame cloud) under
    /// `instruction`, seen in robot state `state`.
    pub fn act(
        &self,
        cameras: &[CameraFrame],
        instruction: &str,
        state: RobotState,
    ) -> Result<Prediction> {
        if cameras.is_empty() {
            return Err(PolicyError::Observation(
                "the observation has no camera".into(),
            ));
        }
        self.act_on_cloud(fused_cloud(cameras)?, instruction, state)
    }

    /// The action for a fused world-frame cloud (cropped to the workspace here) seen in
    /// robot state `state`.
    pub fn act_on_cloud(
        &self,
        cloud: PointCloud<World>,
        instruction: &str,
        state: RobotState,
    ) -> Result<Prediction> {
        let mut out = self.act_batch(vec![Request {
            cloud,
            instruction: instruction.to_string(),
            state,
        }]);
        out.pop()
            .unwrap_or_else(|| Err(PolicyError::Observation("no prediction".into())))
    }

    /// The actions for several requests at once: each pass runs as one batch. A request
    /// the policy cannot act on (no point in the workspace, say) gets its error without
    /// failing the others.
    pub fn act_batch(&self, requests: Vec<Request>) -> Vec<Result<Prediction>> {
        let mut results: Vec<Option<Result<Prediction>>> = Vec::new();
        let mut ready = Vec::new();
        for (i, r) in requests.into_iter().enumerate() {
            results.push(None);
            let prepared = self.workspace_cloud(r.cloud).and_then(|cube| {
                let prompt = self.preparer.prompt(&r.instruction, r.state)?;
                Ok((cube, prompt))
            });
            match prepared {
                Ok(p) => ready.push((i, p)),
                Err(e) => results[i] = Some(Err(e)),
            }
        }
        if !ready.is_empty() {
            let inputs: Vec<_> = ready.iter().map(|(_, p)| p).collect();
            match self.act_prepared(&inputs) {
                Ok(predictions) => {
                    for ((i, _), p) in ready.iter().zip(predictions) {
                        results[*i] = Some(Ok(p));
                    }
                }
                Err(e) => {
                    let message = e.to_string();
                    for (i, _) in &ready {
                        results[*i] = Some(Err(PolicyError::Observation(message.clone())));
                    }
                }
            }
        }
        results
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Err(PolicyError::Observation("no prediction".into()))))
            .collect()
    }

    /// Both passes and the heads over prepared (cube cloud, prompt) inputs.
    fn act_prepared(&self, inputs: &[&(PointCloud<Cube>, Vec<u32>)]) -> Result<Vec<Prediction>> {
        let p = &self.preparer;
        let prompts: Vec<Vec<u32>> = inputs.iter().map(|(_, prompt)| prompt.clone()).collect();
        let (pixels1, views1) = render_each(inputs.len(), |b| p.views(&inputs[b].0))?;
        let (_, found1) = self.pass(&pixels1, &prompts)?;
        let zooms: Vec<Zoom> = found1
            .iter()
            .map(|(_, coarse)| Zoom::around(*coarse))
            .collect();
        let (pixels2, views2) =
            render_each(inputs.len(), |b| p.views(&inputs[b].0.zoomed(&zooms[b])))?;
        let (tokens, found2) = self.pass(&pixels2, &prompts)?;
        let points: Vec<_> = found2
            .iter()
            .map(|(_, fine)| p.renderer.project(*fine).to_vec())
            .collect();
        let heads = self.model.actions(&tokens, &points, None, false)?;
        let argmax = |t: &Tensor, b: usize| -> Result<u32> {
            Ok(t.get(b)?.argmax(D::Minus1)?.to_scalar::<u32>()?)
        };
        let mut out = Vec::with_capacity(inputs.len());
        let parts = views1
            .into_iter()
            .zip(views2)
            .zip(found1.into_iter().zip(found2));
        for (b, ((v1, v2), ((maps1, coarse), (maps2, fine)))) in parts.enumerate() {
            let mut bins = [0usize; 3];
            for (axis, logits) in heads.rotation.iter().enumerate() {
                bins[axis] = argmax(logits, b)? as usize;
            }
            let q = p.bins.bins_to_quat(bins)?;
            let rotation = Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32);
            let world = p.bounds.to_world(CubePoint(zooms[b].invert(fine).0));
            out.push(Prediction {
                action: Action::new(
                    Pose::new(rotation, world.0),
                    argmax(&heads.gripper, b)? == 1,
                    argmax(&heads.collision, b)? == 1,
                ),
                views: [v1, v2],
                heatmaps: [maps1, maps2],
                coarse: p.bounds.to_world(coarse),
            });
        }
        Ok(out)
    }
}

/// The views of `n` samples, `views(b)` rendering sample `b`'s; rendering is per
/// sample, so the batch's samples render in parallel.
fn render_each<F>(n: usize, views: F) -> Result<(Vec<Tensor>, Vec<[ViewImage; 3]>)>
where
    F: Fn(usize) -> Result<(Tensor, [ViewImage; 3])> + Sync + Send,
{
    let rendered = (0..n)
        .into_par_iter()
        .map(views)
        .collect::<Result<Vec<_>>>()?;
    Ok(rendered.into_iter().unzip())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_geom::example;
    use bridgevla_model::{preset::preset, tokenizer::instruction_tokenizer};

    fn policy() -> Policy {
        let config = preset("tiny").unwrap();
        let (model, _) = BridgeVla::random(&config, 0, &Device::Cpu, false).unwrap();
        let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
        Policy::new(model, tokenizer, &Device::Cpu).unwrap()
    }

    #[test]
    fn a_batch_acts_as_its_requests_one_by_one_and_keeps_errors_apart() {
        let policy = policy();
        let table = example::tabletop(0.02);
        let mut outside = PointCloud::default();
        outside.push(Vec3::new(9.0, 9.0, 9.0), [0; 3]);
        let request = |cloud: &PointCloud<World>, instruction: &str, open| Request {
            cloud: cloud.clone(),
            instruction: instruction.into(),
            state: RobotState::at(open, 0),
        };
        let batch = policy.act_batch(vec![
            request(&table, "push the red button", true),
            request(&outside, "push the red button", true),
            request(&table, "open the top drawer", false),
        ]);
        assert_eq!(batch.len(), 3);
        let e = batch[1].as_ref().err().unwrap().to_string();
        assert!(e.contains("no point inside the workspace"), "{e}");
        for (b, (instruction, open)) in [
            (0, ("push the red button", true)),
            (2, ("open the top drawer", false)),
        ] {
            let alone = policy
                .act_on_cloud(table.clone(), instruction, RobotState::at(open, 0))
                .unwrap();
            let together = batch[b].as_ref().unwrap();
            let (a, t) = (alone.action.to_vector(), together.action.to_vector());
            for i in 0..9 {
                assert!((a[i] - t[i]).abs() < 1e-3, "{b}: {a:?} vs {t:?}");
            }
            assert!(alone.coarse.0.abs_diff_eq(together.coarse.0, 1e-3));
        }
    }
}
