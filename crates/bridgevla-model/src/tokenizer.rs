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
        let bad =
            |e: &dyn std::fmt::Display| ModelError::Tokenizer(format!("{}: {e}", path.display()));
        let text = std::fs::read_to_string(path).map_err(|e| bad(&e))?;
        // The JSON is checked whole first: tokenizers 0.23.2 panics (`expect("Helper")`
        // in decoders/mod.rs) on a syntax error inside the `decoder` section.
        serde_json::from_str::<serde::de::IgnoredAny>(&text)
            .map_err(|e| bad(&format!("not valid JSON: {e}")))?;
        let tokenizer: Tokenizer = text.parse().map_err(|e| bad(&e))?;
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

/// Words the small presets' tokenizer keeps whole: the benchmark's instructions and
/// grounding phrases, and common words of tabletop instructions.
pub const INSTRUCTION_WORDS: &[&str] = &[
    "a", "after", "an", "and", "back", "ball", "basket", "behind", "below", "bin", "black",
    "block", "blue", "bottle", "bottom", "bowl", "box", "brown", "button", "cabinet", "can",
    "chicken", "close", "coffee", "colored", "coloured", "cover", "cube", "cup", "cupboard",
    "cyan", "cylinder", "disc", "door", "down", "drag", "drawer", "first", "from", "front", "gray",
    "green", "grey", "grill", "grip", "gripper", "grasp", "handle", "in", "inside", "into", "is",
    "it", "jar", "left", "lid", "lift", "lower", "magenta", "middle", "move", "mug", "mustard",
    "navy", "near", "next", "object", "of", "off", "olive", "on", "one", "onto", "open", "orange",
    "over", "peg", "pick", "pink", "place", "plate", "press", "pull", "purple", "push", "put",
    "red", "remove", "right", "ring", "rotate", "second", "shelf", "slide", "soup", "spam",
    "spoke", "square", "stack", "steak", "stick", "sugar", "table", "take", "tap", "target",
    "that", "the", "then", "to", "top", "towards", "turn", "under", "until", "up", "upper", "use",
    "white", "with", "yellow",
];

/// The small presets' tokenizer: byte-level (any text encodes, one token per byte at
/// worst) with merges that spell each of [`INSTRUCTION_WORDS`] as one token, so that
/// "push the red button" is 4 tokens, not 19 bytes. A model trained from scratch then
/// binds a colour word to the image in its first layer instead of first assembling the
/// word from bytes. Every word gets a leading space (`Ġ`), the only place a merge can
/// start, so merges never compete. Writes a standard `tokenizer.json`.
pub fn instruction_tokenizer() -> Result<Tokenizer> {
    let mut vocab: HashMap<String, u32> = HashMap::new();
    for (name, id) in [
        ("<pad>", BYTE_PAD),
        ("<eos>", BYTE_EOS),
        ("<bos>", BYTE_BOS),
        ("<unk>", BYTE_UNK),
    ] {
        vocab.insert(name.to_string(), id);
    }
    let chars = byte_chars();
    for (b, c) in chars.iter().enumerate() {
        vocab.insert(c.to_string(), BYTE_OFFSET + b as u32);
    }
    vocab.insert("<image>".to_string(), BYTE_IMAGE);
    let merges = word_merges(&chars);
    for (left, right) in &merges {
        let id = vocab.len() as u32;
        vocab.insert(format!("{left}{right}"), id);
    }
    let bpe = BPE::builder()
        .vocab_and_merges(
            vocab
                .into_iter()
                .collect::<tokenizers::models::bpe::Vocab>(),
            merges,
        )
        .unk_token("<unk>".to_string())
        .build()
        .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
    let mut tok = Tokenizer::new(bpe);
    tok.with_pre_tokenizer(Some(ByteLevel::new(true, false, false)));
    tok.with_decoder(Some(decoders::byte_level::ByteLevel::default()));
    let specials =
        ["<pad>", "<eos>", "<bos>", "<unk>", "<image>"].map(|t| AddedToken::from(t, true));
    tok.add_special_tokens(specials)
        .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
    Ok(tok)
}

/// The merges that grow `Ġ` + word one byte at a time, each new prefix once, in the
/// order of [`INSTRUCTION_WORDS`].
fn word_merges(chars: &[char]) -> Vec<(String, String)> {
    let space = chars[b' ' as usize];
    let mut known = std::collections::HashSet::new();
    let mut merges = Vec::new();
    for word in INSTRUCTION_WORDS {
        let mut prefix = space.to_string();
        for b in word.bytes() {
            let c = chars[b as usize].to_string();
            let next = format!("{prefix}{c}");
            if known.insert(next.clone()) {
                merges.push((prefix, c));
            }
            prefix = next;
        }
    }
    merges
}

/// Vocabulary size of [`instruction_tokenizer`].
pub fn instruction_vocab_size() -> usize {
    BYTE_IMAGE as usize + 1 + word_merges(&byte_chars()).len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instruction_words_are_one_token_and_other_text_falls_back_to_bytes() {
        let tok = instruction_tokenizer().unwrap();
        assert_eq!(tok.get_vocab_size(true), instruction_vocab_size());
        let ids = |text: &str| tok.encode(text, false).unwrap().get_ids().to_vec();
        // Each listed word is one token, at the start of the text or after a space.
        for word in INSTRUCTION_WORDS {
            assert_eq!(ids(word).len(), 1, "{word}");
            assert_eq!(ids(&format!("the {word}")).len(), 2, "{word}");
        }
        assert_eq!(ids("push the red button\n").len(), 5);
        // Unlisted text: bytes (with the leading space every text gets), a listed
        // word's prefix where one matches.
        let bytes: Vec<u32> = " zebra é".bytes().map(|b| BYTE_OFFSET + b as u32).collect();
        assert_eq!(ids("zebra é"), bytes);
        assert_eq!(ids("blocks").len(), 2);
        assert_eq!(
            tok.decode(&ids("push the zebra"), true).unwrap().trim(),
            "push the zebra"
        );
        assert_eq!(tok.token_to_id("<image>"), Some(BYTE_IMAGE));
        assert_eq!(tok.token_to_id("<bos>"), Some(BYTE_BOS));

        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let path = dir.join("tokenizer.json");
        tok.save(&path, false).unwrap();
        let cfg = crate::preset::preset("tiny").unwrap();
        let p = PromptTokenizer::from_file(&path, &cfg).unwrap();
        let ids = p.encode("open the drawer").unwrap();
        assert_eq!(ids[0], cfg.bos_token_id);
        assert_eq!(
            ids[1..],
            tok.encode("open the drawer\n", false).unwrap().get_ids()[..]
        );
        assert_eq!(ids.len(), 5);
        let e =
            PromptTokenizer::from_file(Path::new("/nonexistent/tokenizer.json"), &cfg).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/tokenizer.json"));
    }

    #[test]
    fn a_malformed_decoder_section_is_an_error_not_a_panic() {
        let tok = instruction_tokenizer().unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let path = dir.join("tokenizer.json");
        tok.save(&path, false).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let at = text.find("\"decoder\"").expect("a decoder section") + 12;
        // Found by bridgevla-fuzz: a file cut off inside its decoder section.
        std::fs::write(&path, &text[..at]).unwrap();
        let cfg = crate::preset::preset("tiny").unwrap();
        let e = PromptTokenizer::from_file(&path, &cfg)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tokenizer.json") && e.contains("not valid JSON"),
            "{e}"
        );
    }
}
