//! Prompts for the backbone: the checkpoint's `tokenizer.json` through the
//! `tokenizers` crate, and the byte-level tokenizer that small presets ship.

use crate::{ModelError, PaliGemmaConfig, Result};
use std::collections::HashMap;
use std::path::Path;
use tokenizers::Tokenizer;
use tokenizers::models::bpe::BPE;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{AddedToken, decoders};

/// Turns an instruction into the text part of the backbone's input: `bos`, the
/// instruction's tokens, then the tokens of `"\n"` (no other special tokens).
#[derive(Debug, Clone)]
pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    bos: u32,
}

impl PromptTokenizer {
    pub fn from_file(path: &Path, config: &PaliGemmaConfig) -> Result<Self> {
        let tokenizer = Tokenizer::from_file(path)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))?;
        Ok(Self {
            tokenizer,
            bos: config.bos_token_id,
        })
    }

    pub fn new(tokenizer: Tokenizer, config: &PaliGemmaConfig) -> Self {
        Self {
            tokenizer,
            bos: config.bos_token_id,
        }
    }

    /// `[bos] + tokens(instruction + "\n")`.
    pub fn encode(&self, instruction: &str) -> Result<Vec<u32>> {
        let enc = self
            .tokenizer
            .encode(format!("{instruction}\n"), false)
            .map_err(|e| ModelError::Tokenizer(format!("cannot encode {instruction:?}: {e}")))?;
        let mut ids = vec![self.bos];
        ids.extend_from_slice(enc.get_ids());
        Ok(ids)
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }
}

/// Ids of the byte-level tokenizer's special tokens (PaliGemma's pad/eos/bos order).
pub const BYTE_PAD: u32 = 0;
pub const BYTE_EOS: u32 = 1;
pub const BYTE_BOS: u32 = 2;
pub const BYTE_UNK: u32 = 3;
/// First byte token; byte `b` is id `BYTE_OFFSET + b`.
pub const BYTE_OFFSET: u32 = 4;
/// The `<image>` placeholder.
pub const BYTE_IMAGE: u32 = BYTE_OFFSET + 256;
/// Vocabulary size of the byte-level tokenizer.
pub const BYTE_VOCAB: usize = BYTE_IMAGE as usize + 1;

/// GPT-2's reversible byte -> printable character map (what `ByteLevel` uses).
fn byte_chars() -> Vec<char> {
    let printable: Vec<u32> = (b'!' as u32..=b'~' as u32)
        .chain(0xA1..=0xAC)
        .chain(0xAE..=0xFF)
        .collect();
    let mut extra = 0;
    let mut chars = vec!['\0'; 256];
    for b in 0..256u32 {
        let c = if printable.contains(&b) {
            b
        } else {
            extra += 1;
            255 + extra
        };
        chars[b as usize] = char::from_u32(c).unwrap_or('?');
    }
    chars
}

/// A tokenizer with one token per byte (no merges): handles any text, needs no
/// training, and writes a standard `tokenizer.json`.
pub fn byte_level_tokenizer() -> Result<Tokenizer> {
    let mut vocab: HashMap<String, u32> = HashMap::new();

    for (name, id) in [
        ("<pad>", BYTE_PAD),
        ("<eos>", BYTE_EOS),
        ("<bos>", BYTE_BOS),
        ("<unk>", BYTE_UNK),
    ] {
        vocab.insert(name.to_string(), id);
    }
    for (b, c) in byte_chars().into_iter().enumerate() {
        vocab.insert(c.to_string(), BYTE_OFFSET + b as u32);
    }
    vocab.insert("<image>".to_string(), BYTE_IMAGE);
    let bpe = BPE::builder()
        .vocab_and_merges(
            vocab
                .into_iter()
                .collect::<tokenizers::models::bpe::Vocab>(),
            vec![],
        )
        .unk_token("<unk>".to_string())
        .build()
        .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
    let mut tok = Tokenizer::new(bpe);
    tok.with_pre_tokenizer(Some(ByteLevel::new(false, false, false)));
    tok.with_decoder(Some(decoders::byte_level::ByteLevel::default()));
    let specials =
        ["<pad>", "<eos>", "<bos>", "<unk>", "<image>"].map(|t| AddedToken::from(t, true));
    tok.add_special_tokens(specials)
        .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
    Ok(tok)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_tokenizer_maps_bytes_and_round_trips_through_json() {
        let tok = byte_level_tokenizer().unwrap();
        let ids = tok.encode("Hi é\n", false).unwrap().get_ids().to_vec();
        let expect: Vec<u32> = "Hi é\n".bytes().map(|b| BYTE_OFFSET + b as u32).collect();
        assert_eq!(ids, expect);
        assert_eq!(tok.token_to_id("<image>"), Some(BYTE_IMAGE));
        let dir = std::env::temp_dir().join(format!("bridgevla-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokenizer.json");
        tok.save(&path, false).unwrap();
        let cfg = crate::preset::preset("tiny").unwrap();
        let p = PromptTokenizer::from_file(&path, &cfg).unwrap();
        let ids = p.encode("open the drawer").unwrap();
        assert_eq!(ids[0], cfg.bos_token_id);
        assert_eq!(*ids.last().unwrap(), BYTE_OFFSET + b'\n' as u32);
        assert_eq!(ids.len(), 1 + "open the drawer\n".len());
        std::fs::remove_dir_all(&dir).ok();
        let e =
            PromptTokenizer::from_file(Path::new("/nonexistent/tokenizer.json"), &cfg).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/tokenizer.json"));
    }
}
