//! Tokenizers for the mask language model.
//!
//! - [`Tokenizer`]: what the decoder and the grammar ([`super::grammar`]) need of one,
//!   above all [`Tokenizer::token_bytes`], the exact output bytes of every token;
//! - [`ByteTokenizer`]: the embedded model's vocabulary ([`VOCAB_SIZE`] = 280): the 256
//!   bytes, BOS/EOS/PAD, and one token per non-empty level set (`[0, 2]` is one token), so
//!   that constrained decoding spends one step per FCU;
//! - `HfTokenizer` (cargo feature `hf-tokenizer`): a Hugging Face `tokenizer.json`, with
//!   the byte table worked out for byte-level BPE (GPT-2, Llama 3) and SentencePiece-style
//!   (Llama 2, TinyLlama) vocabularies.

/// What the decoder needs of a tokenizer.
pub trait Tokenizer: Send + Sync {
    /// Number of token ids (`0..vocab_size()`).
    fn vocab_size(&self) -> usize;
    /// Text to ids, no BOS/EOS added.
    fn encode(&self, text: &str) -> Vec<u32>;
    /// Ids to text; special tokens produce nothing. Lossy only where bytes are not UTF-8.
    fn decode(&self, ids: &[u32]) -> String;
    /// The exact bytes a token stands for in the output (None for special/control tokens).
    fn token_bytes(&self, id: u32) -> Option<&[u8]>;
    /// Beginning-of-sequence token, if the vocabulary has one.
    fn bos(&self) -> Option<u32>;
    /// End-of-sequence token, if the vocabulary has one.
    fn eos(&self) -> Option<u32>;
    /// Padding token (never produced by decoding).
    fn pad(&self) -> u32;
    /// The single token that stands for a whole non-empty level set (bit l set = level l
    /// allowed, bits 1..=15), if this vocabulary has such tokens.
    fn set_token(&self, bits: u8) -> Option<u32>;
    /// True when ids 0..=255 are exactly the single bytes and every other id is a special
    /// token or a set token ([`ByteTokenizer`]); the grammar then offers tokens without
    /// scanning the vocabulary. The default is false (always correct, only slower).
    fn is_byte_tokenizer(&self) -> bool {
        false
    }
    /// The id of the token whose text is exactly `content` (special tokens such as
    /// `<|eot_id|>` included), if the vocabulary has one.
    fn token_id(&self, content: &str) -> Option<u32>;
    /// An answer's text to ids: like [`Tokenizer::encode`], but every level set's canonical
    /// text becomes its set token where the vocabulary has set tokens (what constrained
    /// decoding produces, so training sees the same ids).
    fn encode_answer(&self, text: &str) -> Vec<u32> {
        self.encode(text)
    }
    /// A digest of what the decoder sees of this tokenizer (every token's bytes, the
    /// special ids, the set tokens): two tokenizers with the same fingerprint decode alike.
    fn fingerprint(&self) -> u64 {
        let mut buf = Vec::with_capacity(self.vocab_size() * 4 + 256);
        let mut put = |v: u64| buf.extend_from_slice(&v.to_le_bytes());
        put(self.vocab_size() as u64);
        for v in [self.bos(), self.eos(), Some(self.pad())] {
            put(v.map_or(u64::MAX, u64::from));
        }
        for bits in 1..=15 {
            put(self.set_token(bits).map_or(u64::MAX, u64::from));
        }
        for id in 0..self.vocab_size() as u32 {
            match self.token_bytes(id) {
                Some(b) => {
                    buf.extend_from_slice(&(b.len() as u32 + 1).to_le_bytes());
                    buf.extend_from_slice(b);
                }
                None => buf.extend_from_slice(&0u32.to_le_bytes()),
            }
        }
        hvacrl_schema::checksum64(&buf)
    }
}

/// Size of the [`ByteTokenizer`] vocabulary (the embedded model's embedding rows).
pub const VOCAB_SIZE: usize = 280;
/// [`ByteTokenizer`]'s beginning-of-sequence id.
pub const BOS_ID: u32 = 256;
/// [`ByteTokenizer`]'s end-of-sequence id.
pub const EOS_ID: u32 = 257;
/// [`ByteTokenizer`]'s padding id.
pub const PAD_ID: u32 = 258;
/// Set tokens: the level set `bits` (1..=15) is id `SET_TOKEN_BASE + bits` (259..=273).
pub const SET_TOKEN_BASE: u32 = 258;

/// The canonical text of each level set, index `bits - 1`, exactly as
/// [`hvacrl_mask::render_mask_output`] writes it (levels ascending, `", "` between).
pub const SET_TEXTS: [&str; 15] = [
    "[0]",
    "[1]",
    "[0, 1]",
    "[2]",
    "[0, 2]",
    "[1, 2]",
    "[0, 1, 2]",
    "[3]",
    "[0, 3]",
    "[1, 3]",
    "[0, 1, 3]",
    "[2, 3]",
    "[0, 2, 3]",
    "[1, 2, 3]",
    "[0, 1, 2, 3]",
];

/// Every byte value, so that a byte token's bytes can be a `'static` one-byte slice.
static ALL_BYTES: [u8; 256] = {
    let mut t = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        t[i] = i as u8;
        i += 1;
    }
    t
};

/// The embedded model's tokenizer: ids 0..=255 are the bytes, 256 = BOS, 257 = EOS,
/// 258 = PAD, 259..=273 the 15 level-set tokens (id = 258 + bits, text [`SET_TEXTS`]),
/// 274..=279 unused (no bytes, decode to nothing).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ByteTokenizer;

impl ByteTokenizer {
    /// The tokenizer (it has no state).
    pub fn new() -> Self {
        ByteTokenizer
    }

    /// Like [`Tokenizer::encode`], but every occurrence of a level set's canonical text
    /// (`[0, 2]`) becomes its set token, longest match first, scanning left to right. The
    /// fine-tuning targets are encoded with this, so that training sees what constrained
    /// decoding produces.
    pub fn encode_with_sets(&self, text: &str) -> Vec<u32> {
        let bytes = text.as_bytes();
        let mut out = Vec::with_capacity(bytes.len());
        let mut i = 0;
        while i < bytes.len() {
            let rest = &bytes[i..];
            let best = (1..=15u8)
                .filter(|&bits| rest.starts_with(SET_TEXTS[bits as usize - 1].as_bytes()))
                .max_by_key(|&bits| SET_TEXTS[bits as usize - 1].len());
            match best {
                Some(bits) => {
                    out.push(SET_TOKEN_BASE + u32::from(bits));
                    i += SET_TEXTS[bits as usize - 1].len();
                }
                None => {
                    out.push(u32::from(bytes[i]));
                    i += 1;
                }
            }
        }
        out
    }
}

/// Names of the [`ByteTokenizer`]'s special tokens in its Hugging Face files.
pub const BOS_TEXT: &str = "<|bos|>";
/// End of sequence.
pub const EOS_TEXT: &str = "<|eos|>";
/// Padding.
pub const PAD_TEXT: &str = "<|pad|>";

impl ByteTokenizer {
    /// The vocabulary as a Hugging Face `tokenizer.json`: a BPE model without merges whose
    /// 256 byte tokens `<0x00>`…`<0xFF>` take every byte (`byte_fallback`, as
    /// SentencePiece-converted Llama tokenizers do), BOS/EOS/PAD and six unused ids as
    /// special added tokens, the 15 level sets as added tokens with their text (matched
    /// longest first, as [`ByteTokenizer::encode_with_sets`] does), BOS prepended to every
    /// encoding (the prompts start with it). `AutoTokenizer` then gives the ids hvacrl's
    /// prompts and targets use.
    pub fn hf_tokenizer_json() -> serde_json::Value {
        use serde_json::json;
        let vocab: serde_json::Map<String, serde_json::Value> = (0..256u32)
            .map(|b| (format!("<0x{b:02X}>"), json!(b)))
            .collect();
        let added = |id: u32, content: &str, special: bool| {
            json!({"id": id, "content": content, "single_word": false, "lstrip": false,
                   "rstrip": false, "normalized": false, "special": special})
        };
        let mut added_tokens = vec![
            added(BOS_ID, BOS_TEXT, true),
            added(EOS_ID, EOS_TEXT, true),
            added(PAD_ID, PAD_TEXT, true),
        ];
        for bits in 1..=15u32 {
            added_tokens.push(added(
                SET_TOKEN_BASE + bits,
                SET_TEXTS[bits as usize - 1],
                false,
            ));
        }
        for (i, id) in (SET_TOKEN_BASE + 16..VOCAB_SIZE as u32).enumerate() {
            added_tokens.push(added(id, &format!("<|unused{i}|>"), true));
        }
        let bos = json!({"SpecialToken": {"id": BOS_TEXT, "type_id": 0}});
        json!({
            "version": "1.0",
            "truncation": null,
            "padding": null,
            "added_tokens": added_tokens,
            "normalizer": null,
            "pre_tokenizer": null,
            "post_processor": {
                "type": "TemplateProcessing",
                "single": [bos, {"Sequence": {"id": "A", "type_id": 0}}],
                "pair": [bos, {"Sequence": {"id": "A", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}}],
                "special_tokens": {BOS_TEXT: {"id": BOS_TEXT, "ids": [BOS_ID], "tokens": [BOS_TEXT]}}
            },
            "decoder": {"type": "Sequence", "decoders": [{"type": "ByteFallback"}, {"type": "Fuse"}]},
            "model": {
                "type": "BPE", "dropout": null, "unk_token": null,
                "continuing_subword_prefix": null, "end_of_word_suffix": null,
                "fuse_unk": false, "byte_fallback": true, "ignore_merges": false,
                "vocab": vocab, "merges": []
            }
        })
    }

    /// `tokenizer_config.json` for [`ByteTokenizer::hf_tokenizer_json`].
    pub fn hf_tokenizer_config(max_positions: usize) -> serde_json::Value {
        serde_json::json!({
            "tokenizer_class": "PreTrainedTokenizerFast",
            "bos_token": BOS_TEXT,
            "eos_token": EOS_TEXT,
            "pad_token": PAD_TEXT,
            "model_max_length": max_positions,
            "clean_up_tokenization_spaces": false,
            "padding_side": "left"
        })
    }

    /// `generation_config.json`: the special ids, so `generate()` stops at EOS.
    pub fn hf_generation_config() -> serde_json::Value {
        serde_json::json!({
            "bos_token_id": BOS_ID,
            "eos_token_id": EOS_ID,
            "pad_token_id": PAD_ID
        })
    }

    /// Write the three files beside a base model's `config.json` in `dir`.
    pub fn write_hf_files(dir: &std::path::Path, max_positions: usize) -> super::model::Result<()> {
        for (name, v) in [
            ("tokenizer.json", Self::hf_tokenizer_json()),
            (
                "tokenizer_config.json",
                Self::hf_tokenizer_config(max_positions),
            ),
            ("generation_config.json", Self::hf_generation_config()),
        ] {
            let text = serde_json::to_string_pretty(&v)
                .map_err(|e| super::model::LlmError::Invalid(e.to_string()))?;
            super::model::write_atomic(&dir.join(name), (text + "\n").as_bytes())?;
        }
        Ok(())
    }
}

impl Tokenizer for ByteTokenizer {
    fn vocab_size(&self) -> usize {
        VOCAB_SIZE
    }

    fn encode(&self, text: &str) -> Vec<u32> {
        text.bytes().map(u32::from).collect()
    }

    fn decode(&self, ids: &[u32]) -> String {
        let mut bytes = Vec::with_capacity(ids.len());
        for &id in ids {
            if let Some(b) = self.token_bytes(id) {
                bytes.extend_from_slice(b);
            }
        }
        String::from_utf8_lossy(&bytes).into_owned()
    }

    fn token_bytes(&self, id: u32) -> Option<&[u8]> {
        match id {
            0..=255 => Some(&ALL_BYTES[id as usize..id as usize + 1]),
            259..=273 => Some(SET_TEXTS[(id - SET_TOKEN_BASE - 1) as usize].as_bytes()),
            _ => None,
        }
    }

    fn bos(&self) -> Option<u32> {
        Some(BOS_ID)
    }

    fn eos(&self) -> Option<u32> {
        Some(EOS_ID)
    }

    fn pad(&self) -> u32 {
        PAD_ID
    }

    fn set_token(&self, bits: u8) -> Option<u32> {
        (1..=15)
            .contains(&bits)
            .then(|| SET_TOKEN_BASE + u32::from(bits))
    }

    fn is_byte_tokenizer(&self) -> bool {
        true
    }

    fn token_id(&self, content: &str) -> Option<u32> {
        match content {
            BOS_TEXT => Some(BOS_ID),
            EOS_TEXT => Some(EOS_ID),
            PAD_TEXT => Some(PAD_ID),
            _ => {
                let bits = SET_TEXTS.iter().position(|&t| t == content)? as u32 + 1;
                Some(SET_TOKEN_BASE + bits)
            }
        }
    }

    fn encode_answer(&self, text: &str) -> Vec<u32> {
        self.encode_with_sets(text)
    }
}

#[cfg(feature = "hf-tokenizer")]
pub use hf::{HfTokenizer, SpecialNames, TokenizerError};

#[cfg(feature = "hf-tokenizer")]
mod hf {
    use super::Tokenizer;
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};

    /// A `tokenizer.json` that could not be loaded.
    #[derive(Debug, thiserror::Error)]
    #[error("cannot load the tokenizer {}: {reason}", path.display())]
    pub struct TokenizerError {
        /// The file.
        pub path: PathBuf,
        /// Why it failed.
        pub reason: String,
    }

    /// A Hugging Face tokenizer (`tokenizer.json`), with each token's output bytes
    /// precomputed at load: byte-level BPE vocabularies (the decoder is `ByteLevel`:
    /// GPT-2, Llama 3) map through the GPT-2 byte-to-unicode table; others
    /// (SentencePiece-style: Llama 2, TinyLlama) map `▁` to a space and `<0xNN>` to that
    /// byte, and other tokens to their UTF-8 text. Special added tokens have no bytes.
    pub struct HfTokenizer {
        inner: tokenizers::Tokenizer,
        bytes: Vec<Option<Vec<u8>>>,
        /// Bytes to the lowest id spelling them (for exact encoding).
        by_bytes: HashMap<Vec<u8>, u32>,
        longest: usize,
        bos: Option<u32>,
        eos: Option<u32>,
        pad: u32,
        /// Set tokens by bits (index 1..=15).
        sets: [Option<u32>; 16],
        /// True when this is the byte vocabulary ([`Tokenizer::is_byte_tokenizer`]).
        byte_vocabulary: bool,
    }

    impl std::fmt::Debug for HfTokenizer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("HfTokenizer")
                .field("vocab_size", &self.bytes.len())
                .field("bos", &self.bos)
                .field("eos", &self.eos)
                .field("pad", &self.pad)
                .finish()
        }
    }

    /// GPT-2's byte-to-unicode table, inverted: the char a byte-level token uses for each
    /// byte, back to the byte.
    fn unicode_to_byte() -> HashMap<char, u8> {
        let mut map = HashMap::with_capacity(256);
        let mut n = 0u32;
        for b in 0..=255u8 {
            let printable = matches!(b, b'!'..=b'~' | 0xA1..=0xAC | 0xAE..=0xFF);
            let c = if printable {
                char::from(b)
            } else {
                n += 1;
                char::from_u32(255 + n).unwrap_or('\u{FFFD}')
            };
            map.insert(c, b);
        }
        map
    }

    /// A SentencePiece token's bytes: `<0xNN>` is the byte, `▁` a space.
    fn sentencepiece_bytes(token: &str) -> Vec<u8> {
        if let Some(hex) = token
            .strip_prefix("<0x")
            .and_then(|t| t.strip_suffix('>'))
            .filter(|h| h.len() == 2)
        {
            if let Ok(b) = u8::from_str_radix(hex, 16) {
                return vec![b];
            }
        }
        token.replace('\u{2581}', " ").into_bytes()
    }

    /// The special tokens a `tokenizer_config.json` names (`bos_token`, `eos_token`,
    /// `pad_token`: a string, or an object with its `content`).
    #[derive(Clone, Debug, Default, PartialEq, Eq)]
    pub struct SpecialNames {
        pub bos: Option<String>,
        pub eos: Option<String>,
        pub pad: Option<String>,
    }

    impl SpecialNames {
        /// Read from a `tokenizer_config.json` value.
        pub fn from_config(cfg: &serde_json::Value) -> SpecialNames {
            let name = |key: &str| match &cfg[key] {
                serde_json::Value::String(s) => Some(s.clone()),
                serde_json::Value::Object(o) => {
                    o.get("content").and_then(|c| c.as_str()).map(String::from)
                }
                _ => None,
            };
            SpecialNames {
                bos: name("bos_token"),
                eos: name("eos_token"),
                pad: name("pad_token"),
            }
        }
    }

    impl HfTokenizer {
        /// Load a `tokenizer.json`; the special tokens are the ones the
        /// `tokenizer_config.json` beside it names (as `AutoTokenizer` reads them), else
        /// found by the usual names (`<s>`, `<|begin_of_text|>`, `</s>`, `<|eot_id|>`, …).
        pub fn from_file(path: impl AsRef<Path>) -> Result<HfTokenizer, TokenizerError> {
            let path = path.as_ref();
            let err = |reason: String| TokenizerError {
                path: path.to_owned(),
                reason,
            };
            let inner = tokenizers::Tokenizer::from_file(path).map_err(|e| err(e.to_string()))?;
            let cfg_path = path.with_file_name("tokenizer_config.json");
            let names = match std::fs::read_to_string(&cfg_path) {
                Ok(text) => {
                    let v: serde_json::Value = serde_json::from_str(&text)
                        .map_err(|e| err(format!("{} is not JSON: {e}", cfg_path.display())))?;
                    SpecialNames::from_config(&v)
                }
                Err(_) => SpecialNames::default(),
            };
            Self::from_tokenizer(inner, &names).map_err(err)
        }

        /// Wrap an already loaded tokenizer, with the special tokens `names` gives (the
        /// ones it leaves out found by the usual names). An error names a special token
        /// the vocabulary does not have.
        pub fn from_tokenizer(
            inner: tokenizers::Tokenizer,
            names: &SpecialNames,
        ) -> Result<HfTokenizer, String> {
            let byte_level = inner
                .get_decoder()
                .and_then(|d| serde_json::to_string(d).ok())
                .is_some_and(|json| json.contains("\"ByteLevel\""));
            let added = inner.get_added_tokens_decoder();
            let vocab = inner.get_vocab(true);
            let size = vocab
                .values()
                .chain(added.keys())
                .map(|&id| id as usize + 1)
                .max()
                .unwrap_or(0)
                .max(inner.get_vocab_size(true));
            let table = unicode_to_byte();
            let mut bytes: Vec<Option<Vec<u8>>> = vec![None; size];
            for (token, &id) in &vocab {
                let b = match added.get(&id) {
                    Some(a) if a.special => None,
                    Some(a) => Some(a.content.clone().into_bytes()),
                    None if byte_level => token.chars().map(|c| table.get(&c).copied()).collect(),
                    None => Some(sentencepiece_bytes(token)),
                };
                bytes[id as usize] = b.filter(|b| !b.is_empty());
            }
            let mut by_bytes = HashMap::with_capacity(size);
            for (id, b) in bytes.iter().enumerate() {
                if let Some(b) = b {
                    by_bytes.entry(b.clone()).or_insert(id as u32);
                }
            }
            let longest = by_bytes.keys().map(Vec::len).max().unwrap_or(0);
            // A level set's canonical text as one non-special added token: a set token.
            let mut sets = [None; 16];
            for (&id, a) in &added {
                if let Some(i) = super::SET_TEXTS.iter().position(|&t| t == a.content) {
                    if !a.special {
                        sets[i + 1] = Some(id);
                    }
                }
            }
            let named = |which: &str, name: &Option<String>, usual: &[&str]| {
                match name {
                Some(n) => inner.token_to_id(n).map(Some).ok_or(format!(
                    "tokenizer_config.json names the {which} token {n:?}, which the vocabulary does not have"
                )),
                None => Ok(usual.iter().find_map(|n| inner.token_to_id(n))),
            }
            };
            let bos = named(
                "bos",
                &names.bos,
                &[
                    "<s>",
                    "<|begin_of_text|>",
                    "<|startoftext|>",
                    "<bos>",
                    super::BOS_TEXT,
                ],
            )?;
            let eos = named(
                "eos",
                &names.eos,
                &[
                    "</s>",
                    "<|end_of_text|>",
                    "<|eot_id|>",
                    "<|endoftext|>",
                    "<eos>",
                    super::EOS_TEXT,
                ],
            )?;
            let pad = named(
                "pad",
                &names.pad,
                &["<pad>", "<|pad|>", "[PAD]", "<unk>", super::PAD_TEXT],
            )?
            .or(eos)
            .unwrap_or(0);
            let mut t = HfTokenizer {
                inner,
                bytes,
                by_bytes,
                longest,
                bos,
                eos,
                pad,
                sets,
                byte_vocabulary: false,
            };
            // The embedded model's vocabulary read from its tokenizer.json: ids 0..=255
            // the bytes, every other token special or a set token.
            t.byte_vocabulary = (0..256u32).all(|b| t.token_bytes(b) == Some(&[b as u8][..]))
                && (256..t.bytes.len() as u32)
                    .all(|id| t.token_bytes(id).is_none() || sets.contains(&Some(id)));
            Ok(t)
        }

        /// The wrapped Hugging Face tokenizer.
        pub fn inner(&self) -> &tokenizers::Tokenizer {
            &self.inner
        }

        /// Greedy longest-match spelling of `text` with tokens whose bytes are exactly its
        /// bytes; None when some byte has no token.
        fn encode_exact(&self, text: &[u8]) -> Option<Vec<u32>> {
            let mut out = Vec::new();
            let mut i = 0;
            while i < text.len() {
                let max = self.longest.min(text.len() - i);
                let (len, id) = (1..=max)
                    .rev()
                    .find_map(|n| self.by_bytes.get(&text[i..i + n]).map(|&id| (n, id)))?;
                out.push(id);
                i += len;
            }
            Some(out)
        }
    }

    impl Tokenizer for HfTokenizer {
        fn vocab_size(&self) -> usize {
            self.bytes.len()
        }

        /// The Hugging Face encoding when its tokens' bytes spell `text` exactly; otherwise
        /// (a normalizer that prepends `▁`, say) a greedy longest match over the token
        /// bytes, so that the result always spells `text` where the vocabulary can.
        fn encode(&self, text: &str) -> Vec<u32> {
            let hf = self
                .inner
                .encode(text, false)
                .map(|e| e.get_ids().to_vec())
                .unwrap_or_default();
            let spelled: Vec<u8> = hf
                .iter()
                .flat_map(|&id| self.token_bytes(id).unwrap_or_default().iter().copied())
                .collect();
            if spelled == text.as_bytes() {
                return hf;
            }
            self.encode_exact(text.as_bytes()).unwrap_or(hf)
        }

        /// The tokens' bytes ([`Tokenizer::token_bytes`]) joined, so the text is exactly
        /// what the grammar accepted.
        fn decode(&self, ids: &[u32]) -> String {
            let bytes: Vec<u8> = ids
                .iter()
                .flat_map(|&id| self.token_bytes(id).unwrap_or_default().iter().copied())
                .collect();
            String::from_utf8_lossy(&bytes).into_owned()
        }

        fn token_bytes(&self, id: u32) -> Option<&[u8]> {
            self.bytes.get(id as usize)?.as_deref()
        }

        fn bos(&self) -> Option<u32> {
            self.bos
        }

        fn eos(&self) -> Option<u32> {
            self.eos
        }

        fn pad(&self) -> u32 {
            self.pad
        }

        fn set_token(&self, bits: u8) -> Option<u32> {
            *self.sets.get(usize::from(bits))?
        }

        fn is_byte_tokenizer(&self) -> bool {
            self.byte_vocabulary
        }

        fn token_id(&self, content: &str) -> Option<u32> {
            self.inner.token_to_id(content)
        }
    }
}

#[cfg(test)]
mod tests {

    /// The tokenizer files shipped beside the embedded base are the ones
    /// [`ByteTokenizer::write_hf_files`] writes (regenerate: `HVACRL_BLESS=1 cargo test -p
    /// hvacrl-mask --lib shipped_tokenizer`), and say what the byte vocabulary is: byte b
    /// is `<0xbb>` = id b, the specials and the set tokens at their ids.
    #[test]
    fn shipped_tokenizer_files_are_the_byte_vocabulary() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/llm/base");
        let cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap())
                .unwrap();
        let max = cfg["max_position_embeddings"].as_u64().unwrap() as usize;
        if std::env::var_os("HVACRL_BLESS").is_some() {
            ByteTokenizer::write_hf_files(&dir, max).unwrap();
        }
        let read = |name: &str| -> serde_json::Value {
            serde_json::from_str(&std::fs::read_to_string(dir.join(name)).unwrap()).unwrap()
        };
        assert_eq!(read("tokenizer.json"), ByteTokenizer::hf_tokenizer_json());
        assert_eq!(
            read("tokenizer_config.json"),
            ByteTokenizer::hf_tokenizer_config(max)
        );
        assert_eq!(
            read("generation_config.json"),
            ByteTokenizer::hf_generation_config()
        );
        for (key, id) in [
            ("bos_token_id", BOS_ID),
            ("eos_token_id", EOS_ID),
            ("pad_token_id", PAD_ID),
        ] {
            assert_eq!(cfg[key], id, "config.json {key}");
        }
        let t = ByteTokenizer::hf_tokenizer_json();
        let vocab = t["model"]["vocab"].as_object().unwrap();
        assert_eq!(vocab.len(), 256);
        assert_eq!(vocab["<0x41>"], 65);
        let added = t["added_tokens"].as_array().unwrap();
        assert_eq!(
            vocab.len() + added.len(),
            VOCAB_SIZE,
            "every embedding row has a token"
        );
        let tok = ByteTokenizer;
        for a in added {
            let id = a["id"].as_u64().unwrap() as u32;
            match tok.token_bytes(id) {
                Some(b) => assert_eq!(a["content"].as_str().unwrap().as_bytes(), b, "id {id}"),
                None => assert_eq!(a["special"], true, "id {id}"),
            }
        }
    }
    use super::*;
    use hvacrl_mask::render_mask_output;
    use hvacrl_schema::{Mask, Rng};

    #[test]
    fn set_tokens_render_like_the_renderer() {
        let t = ByteTokenizer;
        for bits in 1..=15u8 {
            let id = t.set_token(bits).unwrap();
            assert_eq!(id, 258 + u32::from(bits));
            let text = std::str::from_utf8(t.token_bytes(id).unwrap()).unwrap();
            let mut want = String::from("{\"recommendations\": {");
            for fcu in 1..=7 {
                let sep = if fcu > 1 { ", " } else { "" };
                want.push_str(&format!("{sep}\"FCU_{fcu}\": {text}"));
            }
            want.push_str("}}");
            assert_eq!(
                render_mask_output(Mask::from_zone_sets([bits; 7]).unwrap(), None),
                want
            );
        }
        assert_eq!(t.set_token(0), None);
        assert_eq!(t.set_token(16), None);
    }

    #[test]
    fn encode_with_sets_round_trips() {
        let t = ByteTokenizer;
        let mut rng = Rng::seed_from_u64(5);
        for _ in 0..500 {
            let sets = std::array::from_fn(|_| rng.below(15) as u8 + 1);
            let text = render_mask_output(Mask::from_zone_sets(sets).unwrap(), None);
            let ids = t.encode_with_sets(&text);
            assert_eq!(t.decode(&ids), text);
            let set_ids: Vec<u32> = ids.iter().copied().filter(|&i| i > 258).collect();
            let want: Vec<u32> = sets.iter().map(|&s| 258 + u32::from(s)).collect();
            assert_eq!(set_ids, want);
            assert!(ids.iter().all(|&i| i < 256 || (259..=273).contains(&i)));
        }
        // Longest match: `[0, 1, 2]` is one token, not `[0, 1` + ...
        assert_eq!(t.encode_with_sets("x[0, 1, 2]"), vec![u32::from(b'x'), 265]);
        assert_eq!(t.encode_with_sets("[0, 1"), t.encode("[0, 1"));
    }

    #[test]
    fn bytes_and_specials() {
        let t = ByteTokenizer;
        assert_eq!(t.vocab_size(), VOCAB_SIZE);
        assert_eq!(t.encode("a\u{e9}"), vec![97, 0xC3, 0xA9]);
        assert_eq!(t.decode(&t.encode("a\u{e9}")), "a\u{e9}");
        let ids = [BOS_ID, 97, EOS_ID, PAD_ID, 274, 279, 280, 9999, 98];
        assert_eq!(t.decode(&ids), "ab");
        for id in [BOS_ID, EOS_ID, PAD_ID, 274, 279, 280] {
            assert_eq!(t.token_bytes(id), None);
        }
        for b in 0..=255u32 {
            assert_eq!(t.token_bytes(b), Some(&[b as u8][..]));
        }
        assert_eq!((t.bos(), t.eos(), t.pad()), (Some(256), Some(257), 258));
        // Invalid UTF-8 decodes lossily.
        assert_eq!(t.decode(&[0xFF, 97]), "\u{FFFD}a");
    }

    #[cfg(feature = "hf-tokenizer")]
    mod hf {
        use super::super::{HfTokenizer, Tokenizer};

        fn write_temp(name: &str, json: &str) -> std::path::PathBuf {
            let dir = std::env::temp_dir().join(format!(
                "hvacrl-tok-{}-{name}-{:?}",
                std::process::id(),
                std::time::SystemTime::now()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("tokenizer.json");
            std::fs::write(&path, json).unwrap();
            path
        }

        /// A byte-level BPE (GPT-2 style): `Ġ` is a space, `Ã©` the two bytes of `é`.
        const BYTE_LEVEL: &str = r#"{
  "version": "1.0", "truncation": null, "padding": null,
  "added_tokens": [
    {"id": 17, "content": "<|endoftext|>", "single_word": false, "lstrip": false,
     "rstrip": false, "normalized": false, "special": true}
  ],
  "normalizer": null,
  "pre_tokenizer": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": true},
  "post_processor": null,
  "decoder": {"type": "ByteLevel", "add_prefix_space": true, "trim_offsets": true, "use_regex": true},
  "model": {
    "type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null,
    "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false, "ignore_merges": false,
    "vocab": {"h": 0, "e": 1, "l": 2, "o": 3, "Ġ": 4, "w": 5, "r": 6, "d": 7, "Ã": 8, "©": 9,
              "he": 10, "ll": 11, "hell": 12, "hello": 13, "Ġw": 14, "or": 15, "Ã©": 16},
    "merges": ["h e", "l l", "he ll", "hell o", "Ġ w", "o r", "Ã ©"]
  }
}"#;

        /// A SentencePiece-style BPE (Llama 2 style): `▁` is a space, `<0x0A>` a byte.
        const SENTENCEPIECE: &str = r#"{
  "version": "1.0", "truncation": null, "padding": null,
  "added_tokens": [
    {"id": 0, "content": "<unk>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
    {"id": 1, "content": "<s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
    {"id": 2, "content": "</s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}
  ],
  "normalizer": {"type": "Sequence", "normalizers": [
    {"type": "Prepend", "prepend": "▁"},
    {"type": "Replace", "pattern": {"String": " "}, "content": "▁"}
  ]},
  "pre_tokenizer": null,
  "post_processor": null,
  "decoder": {"type": "Sequence", "decoders": [
    {"type": "Replace", "pattern": {"String": "▁"}, "content": " "},
    {"type": "ByteFallback"}, {"type": "Fuse"}, {"type": "Strip", "content": " ", "start": 1, "stop": 0}
  ]},
  "model": {
    "type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
    "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": true, "ignore_merges": false,
    "vocab": {"<unk>": 0, "<s>": 1, "</s>": 2, "<0x0A>": 3, "<0x7B>": 4, "▁": 5, "t": 6, "h": 7,
              "e": 8, "▁t": 9, "▁th": 10, "▁the": 11, "{": 12},
    "merges": ["▁ t", "▁t h", "▁th e"]
  }
}"#;

        #[test]
        fn byte_level_bpe() {
            let path = write_temp("bl", BYTE_LEVEL);
            let t = HfTokenizer::from_file(&path).unwrap();
            assert_eq!(t.vocab_size(), 18);
            let ids = t.encode("hello world");
            assert_eq!(t.decode(&ids), "hello world");
            assert_eq!(ids[0], 13);
            assert_eq!(t.token_bytes(14), Some(&b" w"[..]));
            assert_eq!(t.token_bytes(16), Some("\u{e9}".as_bytes()));
            assert_eq!(t.token_bytes(4), Some(&b" "[..]));
            assert_eq!(t.token_bytes(17), None);
            assert_eq!(t.encode("\u{e9}"), vec![16]);
            assert_eq!(t.decode(&[13, 17, 14, 15, 2, 7]), "hello world");
            assert_eq!(
                (t.bos(), t.eos(), t.pad(), t.set_token(3)),
                (None, Some(17), 17, None)
            );
            // The grammar's vocabulary scan: in the analysis, the ASCII tokens, but not the
            // halves of `é` (8, 9), `é` itself (16) or the special token (17).
            use crate::grammar::{Constraint, GrammarOptions, OutputSchema};
            let mut c = Constraint::new(&GrammarOptions {
                schema: OutputSchema::Mask,
                max_analysis_bytes: Some(64),
            });
            c.push_bytes(b"{\"analysis\": \"").unwrap();
            let mut allowed = Vec::new();
            c.allowed_tokens(&t, true, &mut allowed);
            let want: Vec<u32> = (0..16).filter(|&i| i != 8 && i != 9).collect();
            assert_eq!(allowed, want);
            std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        }

        #[test]
        fn sentencepiece_bpe() {
            let path = write_temp("sp", SENTENCEPIECE);
            let t = HfTokenizer::from_file(&path).unwrap();
            assert_eq!(t.token_bytes(11), Some(&b" the"[..]));
            assert_eq!(t.token_bytes(3), Some(&b"\n"[..]));
            assert_eq!(t.token_bytes(4), Some(&b"{"[..]));
            assert_eq!(t.token_bytes(5), Some(&b" "[..]));
            for special in 0..3 {
                assert_eq!(t.token_bytes(special), None);
            }
            // The normalizer prepends `▁`; encode still spells the text exactly.
            assert_eq!(t.decode(&t.encode(" the")), " the");
            assert_eq!(t.decode(&t.encode("the")), "the");
            assert_eq!(t.decode(&t.encode("{\n")), "{\n");
            assert_eq!((t.bos(), t.eos(), t.pad()), (Some(1), Some(2), 0));
            std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        }

        /// The shipped base's tokenizer.json, read as any Hugging Face tokenizer, is the
        /// byte tokenizer: the special ids `tokenizer_config.json` names, the set tokens,
        /// the byte-vocabulary fast path, the same ids for prompts and answers, the same
        /// fingerprint (so caches filled through either are interchangeable).
        #[test]
        fn the_shipped_tokenizer_json_is_the_byte_tokenizer() {
            use super::super::{ByteTokenizer, BOS_ID, EOS_ID, PAD_ID};
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../data/llm/base/tokenizer.json");
            let t = HfTokenizer::from_file(&path).unwrap();
            let b = ByteTokenizer;
            assert_eq!(
                (t.bos(), t.eos(), t.pad()),
                (Some(BOS_ID), Some(EOS_ID), PAD_ID)
            );
            assert!(t.is_byte_tokenizer());
            for bits in 1..=15 {
                assert_eq!(t.set_token(bits), b.set_token(bits), "set {bits}");
            }
            assert_eq!(t.set_token(0), None);
            assert_eq!(t.fingerprint(), b.fingerprint());
            let prompt = "hvacrl: feasible fan-level sets per FCU for the state below\n\
                          09:25 31.2|26.0,?,26.2|0,1|0123012\n=> caf\u{e9}";
            assert_eq!(t.encode(prompt), b.encode(prompt));
            let answer = "{\"recommendations\": {\"FCU_1\": [0, 1, 2], \"FCU_2\": [3]}}";
            assert_eq!(t.encode_answer(answer), b.encode_answer(answer));
            assert_eq!(t.token_id("<|eos|>"), Some(EOS_ID));
            assert_eq!(t.token_id("[0, 2]"), b.token_id("[0, 2]"));
        }

        #[test]
        fn missing_file_names_the_path() {
            let e = HfTokenizer::from_file("/nonexistent/tok.json").unwrap_err();
            assert!(e.to_string().contains("/nonexistent/tok.json"), "{e}");
        }
    }
}
