//! Named model sizes. `paligemma-3b-pt-224` is the paper's backbone (for GPUs); `small`
//! trains on two CPU cores; `tiny` exists for tests. Same code path, different config.

use crate::TokenizerError;
use crate::tokenizer::{BYTE_BOS, BYTE_EOS, BYTE_IMAGE, BYTE_PAD, instruction_vocab_size};
use crate::{BridgeVlaConfig, ModelError, PaliGemmaConfig, Result, TextConfig, VisionConfig};
use bridgevla_geom::WithPath;

/// The names `preset` accepts.
pub const PRESETS: &[&str] = &["paligemma-3b-pt-224", "small", "tiny"];

/// The small presets' attention bias towards the prompt (see
/// [`crate::BridgeVlaConfig::text_attention_bias`]); docs/results.md has its effect on
/// stage-1 grounding.
const TEXT_ATTENTION_BIAS: f32 = 3.0;

/// The small presets append the gripper state to prompts (see
/// [`crate::BridgeVlaConfig::gripper_state_prompt`]); docs/results.md has its effect on
/// the pick-and-place tasks.
const GRIPPER_STATE_PROMPT: bool = true;

/// A small model with the instruction tokenizer, trained from scratch (nothing frozen).
fn from_scratch(
    vision: VisionConfig,
    text: TextConfig,
    head_hidden: [usize; 2],
) -> PaliGemmaConfig {
    PaliGemmaConfig {
        projection_dim: text.hidden_size,
        vision,
        text,
        image_token_index: BYTE_IMAGE,
        bos_token_id: BYTE_BOS,
        eos_token_id: BYTE_EOS,
        pad_token_id: BYTE_PAD,
        bridgevla: BridgeVlaConfig {
            head_hidden,
            rotation_bins: 72,
            freeze_vision: false,
            freeze_embeddings: false,
            translation: crate::TranslationHead::Heatmap,
            text_attention_bias: TEXT_ATTENTION_BIAS,
            gripper_state_prompt: GRIPPER_STATE_PROMPT,
            step_prompt: false,
            trained_on: None,
        },
    }
}

/// The configuration of a named preset.
pub fn preset(name: &str) -> Result<PaliGemmaConfig> {
    Ok(match name {
        "paligemma-3b-pt-224" => PaliGemmaConfig::paligemma_3b_pt_224(),
        // 112 px views, 8x8 tokens each.
        "small" => from_scratch(
            VisionConfig {
                hidden_size: 128,
                intermediate_size: 256,
                num_hidden_layers: 2,
                num_attention_heads: 4,
                num_channels: 3,
                image_size: 112,
                patch_size: 14,
                layer_norm_eps: 1e-6,
            },
            TextConfig {
                hidden_size: 128,
                intermediate_size: 512,
                num_hidden_layers: 4,
                num_attention_heads: 4,
                num_key_value_heads: 1,
                head_dim: 32,
                vocab_size: instruction_vocab_size(),
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            [256, 128],
        ),
        // 28 px views, 2x2 tokens each.
        "tiny" => from_scratch(
            VisionConfig {
                hidden_size: 32,
                intermediate_size: 64,
                num_hidden_layers: 1,
                num_attention_heads: 2,
                num_channels: 3,
                image_size: 28,
                patch_size: 14,
                layer_norm_eps: 1e-6,
            },
            TextConfig {
                hidden_size: 32,
                intermediate_size: 64,
                num_hidden_layers: 2,
                num_attention_heads: 2,
                num_key_value_heads: 1,
                head_dim: 16,
                vocab_size: instruction_vocab_size(),
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            [64, 32],
        ),
        other => {
            return Err(ModelError::Config(format!(
                "unknown preset '{other}' (known: {})",
                PRESETS.join(", ")
            )));
        }
    })
}

/// Writes a preset's `config.json` and, for the presets trained from scratch, its
/// `tokenizer.json` into `dir`. Returns the files written.
pub fn write_preset(name: &str, dir: &std::path::Path) -> Result<Vec<std::path::PathBuf>> {
    let config = preset(name)?;
    std::fs::create_dir_all(dir).with_path(dir)?;
    let config_path = dir.join("config.json");
    bridgevla_geom::atomic::write(&config_path, config.to_json().as_bytes())
        .with_path(&config_path)?;
    let mut written = vec![config_path];
    if config.image_token_index == BYTE_IMAGE {
        written.push(write_instruction_tokenizer(dir)?);
    }
    Ok(written)
}

/// Writes the small presets' word tokenizer as `dir/tokenizer.json`.
fn write_instruction_tokenizer(dir: &std::path::Path) -> Result<std::path::PathBuf> {
    let path = dir.join("tokenizer.json");
    crate::tokenizer::instruction_tokenizer()?
        .save(&path, true)
        .map_err(TokenizerError)
        .with_path(&path)?;
    Ok(path)
}

/// Writes a checkpoint of preset `name` with random weights (from `seed`) into `dir`:
/// `config.json`, the backbone's tensors in `dtype` as Google's original checkpoint
/// lays them out (sharded safetensors with an index, shards of at most
/// `max_shard_bytes`), and the small presets' `tokenizer.json` as a stand-in tokenizer
/// (the real checkpoint brings Gemma's). What it costs to load and run is what the real
/// weights cost; what it predicts is noise. Returns the files written.
pub fn write_random_checkpoint(
    name: &str,
    dir: &std::path::Path,
    dtype: candle_core::DType,
    seed: u64,
    max_shard_bytes: usize,
) -> Result<Vec<std::path::PathBuf>> {
    let config = preset(name)?;
    std::fs::create_dir_all(dir).with_path(dir)?;
    let (_, params) = crate::BridgeVla::random(&config, seed, &candle_core::Device::Cpu, false)?;
    let mut written = params.save_sharded(dir, dtype, max_shard_bytes)?;
    drop(params);
    let config_path = dir.join("config.json");
    bridgevla_geom::atomic::write(&config_path, config.to_json().as_bytes())
        .with_path(&config_path)?;
    written.extend([config_path, write_instruction_tokenizer(dir)?]);
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_random_checkpoint_in_google_layout_loads_back() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("checkpoint");
        // Shards of 64 KiB: the tiny preset splits into several.
        let files =
            write_random_checkpoint("tiny", &dir, candle_core::DType::BF16, 3, 1 << 16).unwrap();
        let shards = files
            .iter()
            .filter(|f| f.extension().is_some_and(|x| x == "safetensors"))
            .count();
        assert!(shards > 1, "{files:?}");
        let index: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("model.safetensors.index.json")).unwrap(),
        )
        .unwrap();
        let map = index["weight_map"].as_object().unwrap();
        assert!(
            map.keys()
                .any(|k| k.starts_with("vision_tower.vision_model.")),
            "{map:?}"
        );
        assert!(map.keys().all(|k| crate::weights::is_backbone(&k.replacen(
            "vision_model.",
            "",
            1
        ))));
        let (written, _) = crate::BridgeVla::random(
            &preset("tiny").unwrap(),
            3,
            &candle_core::Device::Cpu,
            false,
        )
        .unwrap();
        let (loaded, params) =
            crate::BridgeVla::from_dir(&dir, &candle_core::Device::Cpu, false, 3).unwrap();
        assert_eq!(loaded.config(), written.config());
        // The backbone's tensors are the random ones, rounded to bf16.
        let (_, original) = crate::BridgeVla::random(
            &preset("tiny").unwrap(),
            3,
            &candle_core::Device::Cpu,
            false,
        )
        .unwrap();
        for ((name, a), (_, b)) in original
            .all
            .iter()
            .zip(&params.all)
            .filter(|((n, _), _)| crate::weights::is_backbone(n))
        {
            let diff = crate::nn::max_abs_diff(a, b).unwrap();
            let scale = crate::nn::max_abs_diff(a, &a.zeros_like().unwrap()).unwrap();
            assert!(diff <= scale / 128.0 + 1e-6, "{name}: {diff} of {scale}");
        }
    }

    #[test]
    fn presets_are_valid_and_unknown_names_are_errors() {
        for name in PRESETS {
            let c = preset(name).unwrap();
            c.validate().unwrap();
            assert_eq!(PaliGemmaConfig::from_json(&c.to_json()).unwrap(), c);
        }
        let e = preset("huge").unwrap_err().to_string();
        assert!(e.contains("'huge'") && e.contains("tiny"), "{e}");
    }
}
