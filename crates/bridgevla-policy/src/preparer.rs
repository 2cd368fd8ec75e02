//! A cloud and an instruction -> what the network sees: the three orthographic views of
//! the workspace cube and the prompt tokens. Acting and training prepare inputs the same
//! way (the trainer adds its augmentation and targets on top).

use crate::Result;
use bridgevla_geom::{Bounds, Cube, PointCloud, Renderer, RotationBins, Vec3, ViewImage};
use bridgevla_model::{
    BridgeVlaConfig, PaliGemma, PaliGemmaConfig, PromptTokenizer, RobotState, prompt_text,
};
use candle_core::{Device, Tensor};

/// Standard deviation of the ground-truth Gaussians (pixels), as the reference.
pub const SIGMA: f32 = 1.5;

/// Turns a cloud and an instruction into what the network sees.
#[derive(Debug, Clone)]
pub struct Preparer {
    pub renderer: Renderer,
    pub bounds: Bounds,
    pub bins: RotationBins,
    pub tokenizer: PromptTokenizer,
    /// How prompts are written (the gripper state and the step, or not).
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
            bins: RotationBins::new(config.bridgevla.rotation_bins)?,
            tokenizer,
            prompt_config: config.bridgevla.clone(),
            device: device.clone(),
        })
    }

    /// The tokens of `instruction` for an observation in robot state `state`.
    pub fn prompt(&self, instruction: &str, state: RobotState) -> Result<Vec<u32>> {
        let text = prompt_text(&self.prompt_config, instruction, state)
            .map_err(crate::PolicyError::NeedsActionsTaken)?;
        Ok(self.tokenizer.encode(&text)?)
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_model::preset::preset;
    use bridgevla_model::tokenizer::instruction_tokenizer;

    fn preparer(gripper_state_prompt: bool, step_prompt: bool) -> Preparer {
        let mut config = preset("tiny").unwrap();
        config.bridgevla.gripper_state_prompt = gripper_state_prompt;
        config.bridgevla.step_prompt = step_prompt;
        let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
        Preparer::new(&config, tokenizer, &Device::Cpu).unwrap()
    }

    #[test]
    fn prompts_carry_the_gripper_state_and_step_when_configured() {
        let at = RobotState::at;
        let plain = preparer(false, false);
        let words = plain.tokenizer.encode("close the jar").unwrap();
        assert_eq!(plain.prompt("close the jar", at(true, 0)).unwrap(), words);
        assert_eq!(plain.prompt("close the jar", at(false, 2)).unwrap(), words);
        let with_state = preparer(true, false);
        let open = with_state.prompt("close the jar", at(true, 0)).unwrap();
        let closed = with_state.prompt("close the jar", at(false, 0)).unwrap();
        assert_ne!(open, closed);
        // The instruction comes first, unchanged (the state is appended).
        assert!(open.len() > words.len() && closed.len() > words.len());
        assert_eq!(open[..words.len() - 1], words[..words.len() - 1]);
        let with_step = preparer(true, true);
        let first = with_step.prompt("close the jar", at(true, 0)).unwrap();
        let second = with_step.prompt("close the jar", at(true, 1)).unwrap();
        assert_ne!(first, second);
        assert_eq!(first[..open.len() - 1], open[..open.len() - 1]);
        let unknown = RobotState {
            gripper_open: true,
            actions_taken: None,
        };
        let err = with_step.prompt("close the jar", unknown).unwrap_err();
        assert!(err.to_string().contains("step_prompt"), "{err}");
        assert!(matches!(err, crate::PolicyError::NeedsActionsTaken(_)));
    }
}
