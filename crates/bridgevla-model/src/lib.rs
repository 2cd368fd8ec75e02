//! BridgeVLA's network on candle: a PaliGemma backbone (SigLIP vision tower, linear
//! projector, Gemma decoder) read from Hugging Face transformers checkpoints, and
//! BridgeVLA's heads (convex-upsampled heatmaps, rotation, gripper, collision).
//!
//! Every layer is written here from differentiable candle ops, so that every
//! trainable parameter receives a gradient (candle-transformers' fused softmax and
//! norms pass none back).

pub mod bridgevla;
pub mod config;
mod error;
pub mod gemma;
pub mod heads;
pub mod host;
mod kernels;
pub mod loss;
pub mod nn;
pub mod paligemma;
mod parallel;
pub mod parity;
pub mod preset;
pub mod siglip;
mod simd;
pub mod tokenizer;
pub mod weights;

pub use bridgevla::{ActionOutputs, BridgeVla, PassOutputs, Translation};
pub use config::{
    BridgeVlaConfig, PaliGemmaConfig, RobotState, TextConfig, TrainedOn, TranslationHead,
    VisionConfig, prompt_text,
};
pub use error::{ModelError, TokenizerError};
pub use nn::{max_abs_diff, relative_l2};
pub use paligemma::PaliGemma;
pub use tokenizer::PromptTokenizer;
pub use weights::{Precision, Weights};

/// Result type of this crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
