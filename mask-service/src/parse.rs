//! Strict parser and canonical renderer for the language model's output (issue #4).
//!
//! Everything that reads model output (the mask service, constrained decoding, label and
//! fine-tuning tools, evaluation) goes through this one parser, and every fine-tuning
//! target is written by [`render_mask_output`] / [`render_action_output`], so that
//! `parse(render(x)) == x` holds by construction and is tested.
//!
//! # The two schemas
//!
//! Mask model (the paper's format), parsed by [`parse_mask_output`]:
//!
//! ```text
//! {"analysis": "Zones 2 and 6 are occupied and warm.", "recommendations": {"FCU_1": [0],
//!  "FCU_2": [2, 3], "FCU_3": [0, 1], "FCU_4": [1, 2, 3], "FCU_5": [0], "FCU_6": [3],
//!  "FCU_7": [0, 1]}}
//! ```
//!
//! Direct LLM control (one level per FCU), parsed by [`parse_action_output`]:
//!
//! ```text
//! {"analysis": "...", "actions": {"FCU_1": 2, "FCU_2": 0, ..., "FCU_7": 0}}
//! ```
//!
//! # Acceptance rules (exactly these, nothing else)
//!
//! ```text
//! output  = ws "{" ws member (ws "," ws member)? ws "}" ws
//! member  = "analysis" ws ":" ws string          -- at most once, optional
//!         | SECTION    ws ":" ws fcus            -- exactly once
//! fcus    = "{" ws fcu (ws "," ws fcu){6} ws "}" -- FCU_1 .. FCU_7, each exactly once
//! fcu     = "FCU_d" ws ":" ws VALUE              -- d = 1 .. 7
//! ws      = (" " | "\t" | "\n" | "\r")*
//! ```
//!
//! * SECTION is `"recommendations"` (mask schema) or `"actions"` (action schema); keys are
//!   JSON strings, compared after unescaping (so `"FCU\u005f1"` is `FCU_1`).
//! * Mask schema: VALUE is a list `[l, ...]` of 1 to 4 **distinct** levels in any order;
//!   a repeated level (`[1, 1]`) is [`ParseError::DuplicateLevel`], an empty list
//!   [`ParseError::EmptySet`]. Action schema: VALUE is one level.
//! * A level is exactly one of the JSON integers `0`, `1`, `2`, `3`. Any other number token
//!   is rejected: `4`, `-1`, `99999999999999999999999` (no overflow: the value saturates)
//!   are [`ParseError::LevelOutOfRange`]; `1.0`, `1e0`, `-0`, `01` and the string `"1"` are
//!   [`ParseError::LevelNotInteger`]; anything else (`true`, `null`, `[`, `{`) is
//!   [`ParseError::UnexpectedChar`].
//! * Key order is free at both levels (models reorder), but every key appears once: a
//!   repeated key is [`ParseError::DuplicateKey`], any other key [`ParseError::UnknownKey`].
//! * `"analysis"` is **optional** (the model may run with an option that skips the analysis
//!   text): a top-level object with the section only, or with both keys, is accepted. When
//!   present it must be a JSON string (`null`, numbers, objects are rejected) with full
//!   escape handling (`\" \\ \/ \b \f \n \r \t \uXXXX`, surrogate pairs combined, a lone
//!   surrogate is [`ParseError::LoneSurrogate`]); raw control characters below U+0020 are
//!   rejected, and invalid UTF-8 is [`ParseError::InvalidUtf8`]. The decoded text is
//!   returned, capped at [`ParseLimits::max_analysis_bytes`] UTF-8 bytes (default 4096).
//!   An empty string is accepted and returned as `Some("")`.
//! * JSON whitespace (space, tab, LF, CR) is allowed between any two tokens, before the
//!   object and after it; anything else after the closing `}` is
//!   [`ParseError::TrailingText`]. No byte-order mark, no comments, no trailing commas.
//! * The whole input is at most [`ParseLimits::max_input_bytes`] (default 64 KiB), checked
//!   before anything is read.
//!
//! # Cost on hostile input
//!
//! The schema has depth two, so the parser is a flat state machine: no recursion, and any
//! value nested deeper than the schema allows (`[[[[…`, an object as analysis) is
//! [`ParseError::UnexpectedChar`] at its first byte. Every byte is looked at a bounded
//! number of times (a number token once, however long), and the only allocation on the
//! success path is the analysis string (capped). Error values may allocate (an unknown
//! key's text, shortened to 40 bytes).
//!
//! All offsets in errors are 0-based byte offsets into the input.

use hvacrl_schema::{JointAction, Mask, N_LEVELS, N_ZONES};
use thiserror::Error;

/// Default cap on the whole input: 64 KiB.
pub const DEFAULT_MAX_INPUT_BYTES: usize = 64 * 1024;
/// Default cap on the decoded analysis text: 4096 UTF-8 bytes.
pub const DEFAULT_MAX_ANALYSIS_BYTES: usize = 4096;

/// Size limits that bound the parser's time and memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParseLimits {
    /// Longest accepted input in bytes (checked before parsing starts).
    pub max_input_bytes: usize,
    /// Longest accepted analysis text in bytes, after unescaping (UTF-8).
    pub max_analysis_bytes: usize,
}

impl Default for ParseLimits {
    fn default() -> Self {
        ParseLimits {
            max_input_bytes: DEFAULT_MAX_INPUT_BYTES,
            max_analysis_bytes: DEFAULT_MAX_ANALYSIS_BYTES,
        }
    }
}

/// A parsed mask-model output.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParsedOutput {
    /// The 28-bit mask (bit `4*j + l` = level `l` allowed for FCU `j+1`).
    pub mask: Mask,
    /// The same mask as one 4-bit level set per FCU, FCU_1 first (never 0).
    pub sets: [u8; N_ZONES],
    /// The analysis text, unescaped; `None` when the output had no `"analysis"` key.
    pub analysis: Option<String>,
}

/// A parsed direct-control output: one fan level per FCU.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParsedAction {
    /// Fan level of each FCU, FCU_1 first, each in `0..=3`.
    pub levels: [u8; N_ZONES],
    /// The analysis text, unescaped; `None` when the output had no `"analysis"` key.
    pub analysis: Option<String>,
}

impl ParsedAction {
    /// The levels as a joint action.
    pub fn joint_action(&self) -> JointAction {
        // Every level was checked to be in 0..=3 by the parser.
        JointAction::from_levels(self.levels).expect("parsed levels are in 0..=3")
    }
}

/// Everything that can be wrong with a model output. Offsets are 0-based byte offsets.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum ParseError {
    /// The input ended (at `offset`, its length) while `expected` was still to come.
    #[error("the output ends early at byte {offset}: expected {expected}")]
    Truncated {
        offset: usize,
        expected: &'static str,
    },
    /// Something other than whitespace follows the closing `}` of the output object.
    #[error("unexpected text at byte {offset} after the end of the output object")]
    TrailingText { offset: usize },
    /// A character that the grammar does not allow here (this includes values nested
    /// deeper than the schema, raw control characters in strings and bad escapes).
    #[error("unexpected {found:?} at byte {offset}: expected {expected}")]
    UnexpectedChar {
        offset: usize,
        found: char,
        expected: &'static str,
    },
    /// The bytes at `offset` are not valid UTF-8.
    #[error("invalid UTF-8 at byte {offset}")]
    InvalidUtf8 { offset: usize },
    /// A `\uXXXX` escape (starting at `offset`) is half of a UTF-16 surrogate pair whose
    /// other half is missing.
    #[error("unpaired UTF-16 surrogate in the \\u escape at byte {offset}")]
    LoneSurrogate { offset: usize },
    /// A key that the schema does not have (`key` is its text as written, shortened).
    #[error("unknown key \"{key}\" at byte {offset}: expected {expected}")]
    UnknownKey {
        offset: usize,
        key: String,
        expected: &'static str,
    },
    /// A key that already appeared in the same object.
    #[error("duplicate key \"{key}\" at byte {offset}: each key may appear only once")]
    DuplicateKey { offset: usize, key: &'static str },
    /// The FCU object (closed at `offset`) lacks `FCU_{fcu}` (the lowest missing one).
    #[error("FCU_{fcu} is missing from \"{section}\" (object closed at byte {offset}): FCU_1 to FCU_7 must each appear once")]
    MissingFcu {
        offset: usize,
        fcu: u8,
        section: &'static str,
    },
    /// The output object (closed at `offset`) has no `"recommendations"` key.
    #[error("the output has no \"recommendations\" (object closed at byte {offset})")]
    MissingRecommendations { offset: usize },
    /// The output object (closed at `offset`) has no `"actions"` key.
    #[error("the output has no \"actions\" (object closed at byte {offset})")]
    MissingActions { offset: usize },
    /// `FCU_{fcu}`'s level list (opened at `offset`) is empty.
    #[error(
        "FCU_{fcu}: the level list at byte {offset} is empty: at least one of 0, 1, 2, 3 is needed"
    )]
    EmptySet { offset: usize, fcu: u8 },
    /// An integer level outside 0..=3; `level` saturates at `±i64::MAX`.
    #[error("FCU_{fcu}: level {} is out of range: expected 0, 1, 2 or 3 (byte {offset})", show_level(*.level))]
    LevelOutOfRange { offset: usize, fcu: u8, level: i64 },
    /// A level that is not written as a plain integer: a fraction, an exponent, a leading
    /// zero, `-0`, a bare `-` or a quoted number.
    #[error("FCU_{fcu}: the level at byte {offset} is not a plain integer: expected 0, 1, 2 or 3 (no sign, fraction, exponent, leading zero or quotes)")]
    LevelNotInteger { offset: usize, fcu: u8 },
    /// A level listed twice in one FCU's list.
    #[error(
        "FCU_{fcu}: level {level} is listed twice (byte {offset}): each level may appear once"
    )]
    DuplicateLevel { offset: usize, fcu: u8, level: u8 },
    /// The `part` (`"input"` or `"analysis"`) is longer than `limit` bytes; `offset` is the
    /// first byte past the limit.
    #[error("the {part} is too long: it exceeds {limit} bytes at byte {offset}")]
    TooLong {
        offset: usize,
        limit: usize,
        part: &'static str,
    },
}

fn show_level(level: i64) -> String {
    match level {
        i64::MAX => format!("{level} or more"),
        l if l == -i64::MAX => format!("{level} or less"),
        l => l.to_string(),
    }
}

impl ParseError {
    /// The byte offset the error points at.
    pub fn offset(&self) -> usize {
        use ParseError::*;
        match *self {
            Truncated { offset, .. }
            | TrailingText { offset }
            | UnexpectedChar { offset, .. }
            | InvalidUtf8 { offset }
            | LoneSurrogate { offset }
            | UnknownKey { offset, .. }
            | DuplicateKey { offset, .. }
            | MissingFcu { offset, .. }
            | MissingRecommendations { offset }
            | MissingActions { offset }
            | EmptySet { offset, .. }
            | LevelOutOfRange { offset, .. }
            | LevelNotInteger { offset, .. }
            | DuplicateLevel { offset, .. }
            | TooLong { offset, .. } => offset,
        }
    }

    /// The FCU (1..=7) the error is about, where there is one.
    pub fn fcu(&self) -> Option<u8> {
        use ParseError::*;
        match *self {
            MissingFcu { fcu, .. }
            | EmptySet { fcu, .. }
            | LevelOutOfRange { fcu, .. }
            | LevelNotInteger { fcu, .. }
            | DuplicateLevel { fcu, .. } => Some(fcu),
            _ => None,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Public entry points
// ---------------------------------------------------------------------------------------

/// Parse a mask-model output with the default [`ParseLimits`].
pub fn parse_mask_output(input: &str) -> Result<ParsedOutput, ParseError> {
    parse_mask_output_with(input.as_bytes(), &ParseLimits::default())
}

/// Parse a mask-model output given as raw bytes (invalid UTF-8 is an error).
pub fn parse_mask_output_with(
    input: &[u8],
    limits: &ParseLimits,
) -> Result<ParsedOutput, ParseError> {
    let (sets, analysis) = parse_document(input, limits, Schema::Mask, level_set)?;
    // Every set is non-empty (EmptySet) and within 4 bits (levels 0..=3).
    let mask = Mask::from_zone_sets(sets).expect("parsed level sets form a valid mask");
    Ok(ParsedOutput {
        mask,
        sets,
        analysis,
    })
}

/// Parse a direct-control output (`"actions"`: one level per FCU) with default limits.
pub fn parse_action_output(input: &str) -> Result<ParsedAction, ParseError> {
    parse_action_output_with(input.as_bytes(), &ParseLimits::default())
}

/// Parse a direct-control output given as raw bytes (invalid UTF-8 is an error).
pub fn parse_action_output_with(
    input: &[u8],
    limits: &ParseLimits,
) -> Result<ParsedAction, ParseError> {
    let (levels, analysis) = parse_document(input, limits, Schema::Action, level)?;
    Ok(ParsedAction { levels, analysis })
}

/// The canonical mask output: `analysis` first when given, keys `FCU_1`..`FCU_7` in order,
/// levels ascending, `", "` and `": "` separators, the analysis JSON-escaped (only `"`,
/// `\` and control characters are escaped; other text is written as UTF-8).
///
/// The renderer does not apply [`ParseLimits`]: an analysis longer than the parser's cap
/// renders fine but will not parse back.
pub fn render_mask_output(mask: Mask, analysis: Option<&str>) -> String {
    let mut out = String::with_capacity(200 + analysis.map_or(0, |a| a.len() + 16));
    render_open(&mut out, analysis, Schema::Mask);
    for zone in 0..N_ZONES {
        render_fcu_key(&mut out, zone);
        out.push('[');
        for (i, l) in mask.zone_levels(zone).enumerate() {
            if i > 0 {
                out.push_str(", ");
            }
            out.push(char::from(b'0' + l));
        }
        out.push(']');
    }
    out.push_str("}}");
    out
}

/// The canonical direct-control output (same conventions as [`render_mask_output`]).
pub fn render_action_output(action: JointAction, analysis: Option<&str>) -> String {
    let mut out = String::with_capacity(160 + analysis.map_or(0, |a| a.len() + 16));
    render_open(&mut out, analysis, Schema::Action);
    for zone in 0..N_ZONES {
        render_fcu_key(&mut out, zone);
        out.push(char::from(b'0' + action.level(zone)));
    }
    out.push_str("}}");
    out
}

fn render_open(out: &mut String, analysis: Option<&str>, schema: Schema) {
    out.push('{');
    if let Some(text) = analysis {
        out.push_str("\"analysis\": ");
        push_json_string(out, text);
        out.push_str(", ");
    }
    out.push('"');
    out.push_str(schema.key());
    out.push_str("\": {");
}

fn render_fcu_key(out: &mut String, zone: usize) {
    if zone > 0 {
        out.push_str(", ");
    }
    out.push_str("\"FCU_");
    out.push(char::from(b'1' + zone as u8));
    out.push_str("\": ");
}

fn push_json_string(out: &mut String, text: &str) {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    out.push('"');
    let mut run = 0; // start of the pending unescaped run
    for (i, b) in text.bytes().enumerate() {
        let esc: &str = match b {
            b'"' => "\\\"",
            b'\\' => "\\\\",
            b'\n' => "\\n",
            b'\r' => "\\r",
            b'\t' => "\\t",
            0x08 => "\\b",
            0x0C => "\\f",
            0x00..=0x1F => "",
            _ => continue,
        };
        out.push_str(&text[run..i]);
        run = i + 1;
        if esc.is_empty() {
            out.push_str("\\u00");
            out.push(char::from(HEX[(b >> 4) as usize]));
            out.push(char::from(HEX[(b & 0xF) as usize]));
        } else {
            out.push_str(esc);
        }
    }
    out.push_str(&text[run..]);
    out.push('"');
}

// ---------------------------------------------------------------------------------------
// The shared tokenizer
// ---------------------------------------------------------------------------------------

#[derive(Clone, Copy)]
enum Schema {
    Mask,
    Action,
}

impl Schema {
    fn key(self) -> &'static str {
        match self {
            Schema::Mask => "recommendations",
            Schema::Action => "actions",
        }
    }

    fn top_keys(self) -> &'static str {
        match self {
            Schema::Mask => "\"analysis\" or \"recommendations\"",
            Schema::Action => "\"analysis\" or \"actions\"",
        }
    }

    fn missing(self, offset: usize) -> ParseError {
        match self {
            Schema::Mask => ParseError::MissingRecommendations { offset },
            Schema::Action => ParseError::MissingActions { offset },
        }
    }
}

const FCU_KEYS: [&str; N_ZONES] = [
    "FCU_1", "FCU_2", "FCU_3", "FCU_4", "FCU_5", "FCU_6", "FCU_7",
];
const EXPECT_LEVEL: &str = "a level 0, 1, 2 or 3";
const COLON: &str = "':' after the key";

/// Where decoded string contents go.
trait StrSink {
    /// Append `s`, which starts at byte `at` of the input (or is the escape there).
    fn push_str(&mut self, s: &str, at: usize) -> Result<(), ParseError>;
}

/// A key: at most 16 decoded bytes are kept (every schema key is shorter).
struct KeyBuf {
    buf: [u8; 16],
    len: usize,
    overflow: bool,
}

impl KeyBuf {
    fn new() -> Self {
        KeyBuf {
            buf: [0; 16],
            len: 0,
            overflow: false,
        }
    }

    /// The decoded key, `None` when it is longer than any schema key.
    fn bytes(&self) -> Option<&[u8]> {
        (!self.overflow).then_some(&self.buf[..self.len])
    }
}

impl StrSink for KeyBuf {
    fn push_str(&mut self, s: &str, _at: usize) -> Result<(), ParseError> {
        let end = self.len + s.len();
        if self.overflow || end > self.buf.len() {
            self.overflow = true;
        } else {
            self.buf[self.len..end].copy_from_slice(s.as_bytes());
            self.len = end;
        }
        Ok(())
    }
}

/// The analysis text, capped.
struct TextSink<'s> {
    out: &'s mut String,
    cap: usize,
}

impl StrSink for TextSink<'_> {
    fn push_str(&mut self, s: &str, at: usize) -> Result<(), ParseError> {
        let room = self.cap - self.out.len();
        if s.len() > room {
            return Err(ParseError::TooLong {
                offset: at + room,
                limit: self.cap,
                part: "analysis",
            });
        }
        self.out.push_str(s);
        Ok(())
    }
}

struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    #[inline]
    fn peek(&self) -> Option<u8> {
        self.b.get(self.pos).copied()
    }

    #[inline]
    fn skip_ws(&mut self) {
        let mut i = self.pos;
        while let Some(b' ' | b'\t' | b'\n' | b'\r') = self.b.get(i) {
            i += 1;
        }
        self.pos = i;
    }

    fn truncated(&self, expected: &'static str) -> ParseError {
        ParseError::Truncated {
            offset: self.b.len(),
            expected,
        }
    }

    /// The error for the character at `at`, decoded for the message.
    #[cold]
    fn unexpected(&self, at: usize, expected: &'static str) -> ParseError {
        let rest = &self.b[at..self.b.len().min(at + 4)];
        let valid = match std::str::from_utf8(rest) {
            Ok(s) => s,
            Err(e) => std::str::from_utf8(&rest[..e.valid_up_to()]).unwrap_or(""),
        };
        match valid.chars().next() {
            Some(found) => ParseError::UnexpectedChar {
                offset: at,
                found,
                expected,
            },
            None if rest.is_empty() => self.truncated(expected),
            None => ParseError::InvalidUtf8 { offset: at },
        }
    }

    /// Skip whitespace and look at the next byte, which must exist.
    #[inline]
    fn next_token(&mut self, expected: &'static str) -> Result<u8, ParseError> {
        self.skip_ws();
        self.peek().ok_or_else(|| self.truncated(expected))
    }

    /// Skip whitespace and consume `byte`.
    #[inline]
    fn expect(&mut self, byte: u8, expected: &'static str) -> Result<(), ParseError> {
        if self.next_token(expected)? == byte {
            self.pos += 1;
            Ok(())
        } else {
            Err(self.unexpected(self.pos, expected))
        }
    }

    /// After a member: `,` (returns `true`, more to come) or `close` (returns `false`).
    #[inline]
    fn comma_or(&mut self, close: u8, expected: &'static str) -> Result<bool, ParseError> {
        match self.next_token(expected)? {
            b',' => {
                self.pos += 1;
                Ok(true)
            }
            c if c == close => {
                self.pos += 1;
                Ok(false)
            }
            _ => Err(self.unexpected(self.pos, expected)),
        }
    }

    /// A JSON string; `self.pos` is at its opening quote.
    fn string<S: StrSink>(&mut self, sink: &mut S) -> Result<(), ParseError> {
        self.pos += 1;
        loop {
            let start = self.pos;
            // Runs end only at ASCII bytes, never inside a multi-byte UTF-8 sequence, so
            // each run can be validated on its own.
            let run_end = self.b[start..]
                .iter()
                .position(|&c| c == b'"' || c == b'\\' || c < 0x20)
                .map_or(self.b.len(), |n| start + n);
            self.pos = run_end;
            if self.pos > start {
                let run = std::str::from_utf8(&self.b[start..self.pos]).map_err(|e| {
                    let offset = start + e.valid_up_to();
                    if e.error_len().is_none() && self.pos == self.b.len() {
                        self.truncated("the rest of a UTF-8 character")
                    } else {
                        ParseError::InvalidUtf8 { offset }
                    }
                })?;
                sink.push_str(run, start)?;
            }
            match self.peek() {
                None => return Err(self.truncated("the closing '\"' of a string")),
                Some(b'"') => {
                    self.pos += 1;
                    return Ok(());
                }
                Some(b'\\') => {
                    let at = self.pos;
                    let c = self.escape()?;
                    let mut buf = [0u8; 4];
                    sink.push_str(c.encode_utf8(&mut buf), at)?;
                }
                Some(_) => {
                    return Err(self.unexpected(
                        self.pos,
                        "a string character (control characters must be escaped)",
                    ))
                }
            }
        }
    }

    /// One escape; `self.pos` is at the backslash.
    fn escape(&mut self) -> Result<char, ParseError> {
        const EXPECT: &str = "an escape: \\\" \\\\ \\/ \\b \\f \\n \\r \\t or \\uXXXX";
        let at = self.pos;
        self.pos += 1;
        let c = self.peek().ok_or_else(|| self.truncated(EXPECT))?;
        self.pos += 1;
        Ok(match c {
            b'"' => '"',
            b'\\' => '\\',
            b'/' => '/',
            b'b' => '\u{8}',
            b'f' => '\u{c}',
            b'n' => '\n',
            b'r' => '\r',
            b't' => '\t',
            b'u' => {
                let lone = ParseError::LoneSurrogate { offset: at };
                let hi = self.hex4()?;
                match hi {
                    0xD800..=0xDBFF => {
                        const LOW: &str = "a low surrogate \\uDC00..\\uDFFF";
                        match (self.peek(), self.b.get(self.pos + 1)) {
                            (None, _) | (Some(b'\\'), None) => return Err(self.truncated(LOW)),
                            (Some(b'\\'), Some(b'u')) => {}
                            _ => return Err(lone),
                        }
                        self.pos += 2;
                        let lo = self.hex4()?;
                        if !(0xDC00..=0xDFFF).contains(&lo) {
                            return Err(lone);
                        }
                        let code = 0x10000 + ((hi - 0xD800) << 10) + (lo - 0xDC00);
                        char::from_u32(code).ok_or(lone)?
                    }
                    // A low surrogate first, or (impossible) another invalid scalar.
                    _ => char::from_u32(hi).ok_or(lone)?,
                }
            }
            _ => return Err(self.unexpected(self.pos - 1, EXPECT)),
        })
    }

    fn hex4(&mut self) -> Result<u32, ParseError> {
        const EXPECT: &str = "4 hex digits after \\u";
        let mut v = 0u32;
        for _ in 0..4 {
            let c = self.peek().ok_or_else(|| self.truncated(EXPECT))?;
            let d = match c {
                b'0'..=b'9' => c - b'0',
                b'a'..=b'f' => c - b'a' + 10,
                b'A'..=b'F' => c - b'A' + 10,
                _ => return Err(self.unexpected(self.pos, EXPECT)),
            };
            v = v << 4 | d as u32;
            self.pos += 1;
        }
        Ok(v)
    }

    /// A key (without its colon); `self.pos` is at the opening quote.
    #[inline]
    fn key(&mut self) -> Result<KeyBuf, ParseError> {
        let mut key = KeyBuf::new();
        // Fast path: a short key of printable ASCII without escapes (every schema key as
        // a model writes it) is copied as is; anything else takes the general string path.
        let start = self.pos + 1;
        let rest = &self.b[start.min(self.b.len())..];
        for (i, &c) in rest.iter().enumerate().take(key.buf.len() + 1) {
            match c {
                b'"' => {
                    key.buf[..i].copy_from_slice(&rest[..i]);
                    key.len = i;
                    self.pos = start + i + 1;
                    return Ok(key);
                }
                b'\\' | 0..=0x1F | 0x80..=0xFF => break,
                _ => {}
            }
        }
        self.string(&mut key)?;
        Ok(key)
    }

    /// The error for the unknown key just read, which started at `at` (its opening quote)
    /// and ended before `self.pos`.
    #[cold]
    fn unknown_key(&self, at: usize, expected: &'static str) -> ParseError {
        const SHOW: usize = 40;
        // The key's text as written, between the quotes, shortened.
        let raw = &self.b[at + 1..self.pos - 1];
        let mut key = String::from_utf8_lossy(&raw[..raw.len().min(SHOW)]).into_owned();
        if raw.len() > SHOW {
            key.push('…');
        }
        ParseError::UnknownKey {
            offset: at,
            key,
            expected,
        }
    }
}

/// The whole document: the top-level object with an optional analysis and one section
/// whose seven FCU values are read by `value`.
fn parse_document<F>(
    input: &[u8],
    limits: &ParseLimits,
    schema: Schema,
    mut value: F,
) -> Result<([u8; N_ZONES], Option<String>), ParseError>
where
    F: FnMut(&mut Cursor<'_>, u8) -> Result<u8, ParseError>,
{
    if input.len() > limits.max_input_bytes {
        return Err(ParseError::TooLong {
            offset: limits.max_input_bytes,
            limit: limits.max_input_bytes,
            part: "input",
        });
    }
    let mut cur = Cursor { b: input, pos: 0 };
    cur.expect(b'{', "'{' to open the output object")?;
    let mut analysis: Option<String> = None;
    let mut values: Option<[u8; N_ZONES]> = None;
    let mut first = true;
    loop {
        const KEY: &str = "a key in double quotes";
        let c = cur.next_token(KEY)?;
        if first && c == b'}' {
            cur.pos += 1;
            break;
        }
        if c != b'"' {
            return Err(cur.unexpected(cur.pos, KEY));
        }
        let at = cur.pos;
        let key = cur.key()?;
        match key.bytes() {
            Some(b"analysis") => {
                if analysis.is_some() {
                    return Err(ParseError::DuplicateKey {
                        offset: at,
                        key: "analysis",
                    });
                }
                cur.expect(b':', COLON)?;
                const TEXT: &str = "a string (the analysis text)";
                if cur.next_token(TEXT)? != b'"' {
                    return Err(cur.unexpected(cur.pos, TEXT));
                }
                let mut text = String::new();
                cur.string(&mut TextSink {
                    out: &mut text,
                    cap: limits.max_analysis_bytes,
                })?;
                analysis = Some(text);
            }
            Some(k) if k == schema.key().as_bytes() => {
                if values.is_some() {
                    return Err(ParseError::DuplicateKey {
                        offset: at,
                        key: schema.key(),
                    });
                }
                cur.expect(b':', COLON)?;
                values = Some(fcu_object(&mut cur, schema, &mut value)?);
            }
            _ => return Err(cur.unknown_key(at, schema.top_keys())),
        }
        first = false;
        if !cur.comma_or(b'}', "',' or '}'")? {
            break;
        }
    }
    let close = cur.pos - 1;
    let values = values.ok_or_else(|| schema.missing(close))?;
    cur.skip_ws();
    if cur.pos < input.len() {
        return Err(ParseError::TrailingText { offset: cur.pos });
    }
    Ok((values, analysis))
}

/// The `{"FCU_1": v, ..., "FCU_7": v}` object, any order, each key once.
fn fcu_object<F>(
    cur: &mut Cursor<'_>,
    schema: Schema,
    value: &mut F,
) -> Result<[u8; N_ZONES], ParseError>
where
    F: FnMut(&mut Cursor<'_>, u8) -> Result<u8, ParseError>,
{
    const KEY: &str = "a key \"FCU_1\" to \"FCU_7\"";
    cur.expect(b'{', "'{' to open the FCU object")?;
    let mut out = [0u8; N_ZONES];
    let mut seen = 0u8;
    let mut first = true;
    loop {
        let c = cur.next_token(KEY)?;
        if first && c == b'}' {
            cur.pos += 1;
            break;
        }
        if c != b'"' {
            return Err(cur.unexpected(cur.pos, KEY));
        }
        let at = cur.pos;
        let fcu = match cur.b.get(at..at + 7) {
            // Fast path: the key as a model writes it.
            Some(&[b'"', b'F', b'C', b'U', b'_', d @ b'1'..=b'7', b'"']) => {
                cur.pos = at + 7;
                d - b'0'
            }
            _ => match cur.key()?.bytes() {
                Some(&[b'F', b'C', b'U', b'_', d @ b'1'..=b'7']) => d - b'0',
                _ => return Err(cur.unknown_key(at, KEY)),
            },
        };
        let bit = 1u8 << (fcu - 1);
        if seen & bit != 0 {
            return Err(ParseError::DuplicateKey {
                offset: at,
                key: FCU_KEYS[(fcu - 1) as usize],
            });
        }
        seen |= bit;
        cur.expect(b':', COLON)?;
        out[(fcu - 1) as usize] = value(cur, fcu)?;
        first = false;
        if !cur.comma_or(b'}', "',' or '}'")? {
            break;
        }
    }
    if seen != (1 << N_ZONES) - 1 {
        return Err(ParseError::MissingFcu {
            offset: cur.pos - 1,
            fcu: (!seen).trailing_zeros() as u8 + 1,
            section: schema.key(),
        });
    }
    Ok(out)
}

/// One level: exactly `0`, `1`, `2` or `3`. Any number token is read to its end once
/// (no overflow: the value saturates) so the error can say what is wrong with it.
#[inline]
fn level(cur: &mut Cursor<'_>, fcu: u8) -> Result<u8, ParseError> {
    let c = cur.next_token(EXPECT_LEVEL)?;
    let at = cur.pos;
    // Fast path: a one-digit level not followed by more of a number.
    if let b'0'..=b'3' = c {
        if !cur.b.get(at + 1).is_some_and(|&n| is_number_byte(n)) {
            cur.pos = at + 1;
            return Ok(c - b'0');
        }
    }
    match c {
        b'0'..=b'9' | b'-' => {}
        b'"' => return Err(ParseError::LevelNotInteger { offset: at, fcu }),
        _ => return Err(cur.unexpected(at, EXPECT_LEVEL)),
    }
    let mut end = at + 1;
    while cur.b.get(end).is_some_and(|&n| is_number_byte(n)) {
        end += 1;
    }
    cur.pos = end;
    let token = &cur.b[at..end];
    let (negative, digits) = match token {
        [b'-', rest @ ..] => (true, rest),
        _ => (false, token),
    };
    let plain = !digits.is_empty()
        && digits.iter().all(u8::is_ascii_digit)
        && (digits.len() == 1 || digits[0] != b'0')
        && !(negative && digits == b"0");
    if !plain {
        return Err(ParseError::LevelNotInteger { offset: at, fcu });
    }
    let magnitude = digits.iter().fold(0i64, |v, &d| {
        v.saturating_mul(10).saturating_add(i64::from(d - b'0'))
    });
    let level = if negative { -magnitude } else { magnitude };
    if (0..N_LEVELS as i64).contains(&level) {
        Ok(level as u8)
    } else {
        Err(ParseError::LevelOutOfRange {
            offset: at,
            fcu,
            level,
        })
    }
}

/// Can `c` continue a JSON number token?
#[inline]
fn is_number_byte(c: u8) -> bool {
    matches!(c, b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E')
}

/// A level list `[l, ...]`: non-empty, distinct levels, any order; returns the 4-bit set.
fn level_set(cur: &mut Cursor<'_>, fcu: u8) -> Result<u8, ParseError> {
    cur.expect(b'[', "'[' to open the FCU's level list")?;
    let open = cur.pos - 1;
    if cur.next_token(EXPECT_LEVEL)? == b']' {
        return Err(ParseError::EmptySet { offset: open, fcu });
    }
    let mut set = 0u8;
    loop {
        cur.skip_ws();
        let at = cur.pos;
        let l = level(cur, fcu)?;
        if set & (1 << l) != 0 {
            return Err(ParseError::DuplicateLevel {
                offset: at,
                fcu,
                level: l,
            });
        }
        set |= 1 << l;
        if !cur.comma_or(b']', "',' or ']'")? {
            return Ok(set);
        }
    }
}

#[cfg(test)]
mod tests;
