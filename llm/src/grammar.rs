//! Constrained decoding: an automaton over the output **bytes** that accepts exactly the
//! canonical rendering of the two schemas of [`hvacrl_mask::parse`] (the spacing of
//! [`hvacrl_mask::render_mask_output`] / [`hvacrl_mask::render_action_output`]), so that every
//! finished output parses, and parses to what was decoded.
//!
//! ```text
//! mask    = "{" [analysis] "\"recommendations\": {" fcus(SET) "}}"
//! action  = "{" [analysis] "\"actions\": {" fcus(D) "}}"
//! fcus(V) = "\"FCU_1\": " V ", \"FCU_2\": " V ... ", \"FCU_7\": " V
//! SET     = "[" D (", " D)* "]"        -- levels strictly ascending: 1 to 4 distinct
//! D       = "0" | "1" | "2" | "3"
//! analysis = "\"analysis\": \"" TEXT "\", "
//! TEXT    = 0 ..= max_analysis_bytes bytes of 0x20..=0x7E except '"' and '\'
//! ```
//!
//! The analysis field is there exactly when [`GrammarOptions::max_analysis_bytes`] is
//! `Some` (the decoder decides, not the model). Analysis text counts raw bytes, which equal
//! the parser's decoded bytes (no escapes are possible), so a cap within
//! [`hvacrl_mask::parse::ParseLimits::max_analysis_bytes`] (4096 by default) always parses.
//!
//! The decoder keeps one [`Constraint`] per sequence and at each step asks
//! [`Constraint::next`]: a [`Next::Forced`] literal (the JSON skeleton) is fed without
//! sampling, at a [`Next::Choice`] it picks among [`Constraint::allowed_tokens`], and both
//! advance the constraint with [`Constraint::push_bytes`]. One exception to "forced means
//! one possible byte": the `[` opening a level set is never part of a forced run, because a
//! token may start there that spells more (a set token `[0, 2]`, or `[0` in a BPE
//! vocabulary). So with set tokens the mask schema without analysis is exactly 7 choices.

use super::tokenizer::Tokenizer;
use thiserror::Error;

/// Which of the two output schemas to decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum OutputSchema {
    /// `"recommendations"`: a level set per FCU ([`hvacrl_mask::parse_mask_output`]).
    Mask,
    /// `"actions"`: one level per FCU ([`hvacrl_mask::parse_action_output`]).
    Action,
}

/// What the grammar accepts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GrammarOptions {
    /// The schema.
    pub schema: OutputSchema,
    /// `None`: no analysis field at all; `Some(n)`: the output starts with an analysis of
    /// at most `n` bytes.
    pub max_analysis_bytes: Option<usize>,
}

/// Bytes that the grammar does not allow where they were pushed.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum GrammarError {
    /// `byte` would have been output byte `offset`, where only `expected` is allowed.
    #[error("byte 0x{byte:02x} is not allowed at output byte {offset}: expected {expected}")]
    Rejected {
        /// Offset in the output of the refused byte.
        offset: usize,
        /// The refused byte.
        byte: u8,
        /// What the grammar allows there.
        expected: &'static str,
    },
}

/// What the grammar wants next (see [`Constraint::next`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Next<'a> {
    /// These bytes (ASCII) are the only way on: feed them without sampling.
    Forced(&'a str),
    /// More than one continuation: pick among [`Constraint::allowed_tokens`].
    Choice,
    /// The output is complete: nothing more is accepted.
    Done,
}

/// The fixed pieces of the skeleton.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Lit {
    /// From `{` to the first value, or to the analysis text.
    Head,
    /// After the analysis's closing quote, to the first value.
    Tail,
    /// `, "FCU_n": ` (n from the state's FCU).
    Key,
    /// `[`, opening a level set.
    Open,
    /// `}}`.
    End,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pos {
    /// Byte `at` of a literal (always `< len`).
    Lit {
        lit: Lit,
        at: u8,
    },
    /// Inside the analysis, `len` bytes written.
    Text {
        len: usize,
    },
    /// A level `>= min`.
    Level {
        min: u8,
    },
    /// After level `last` in a set: `]`, or `,` when `last < 3`.
    AfterLevel {
        last: u8,
    },
    /// After `,` in a set: the space.
    Space {
        last: u8,
    },
    Done,
}

/// Automaton state: the position and the FCU (0-based) whose value comes or is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct St {
    pos: Pos,
    fcu: u8,
}

/// Longest forced run (the head with an empty analysis is 47 bytes).
const FORCED_CAP: usize = 64;

/// A 256-bit byte set.
#[derive(Clone, Copy, Default)]
struct ByteSet([u64; 4]);

impl ByteSet {
    fn insert(&mut self, b: u8) {
        self.0[(b >> 6) as usize] |= 1 << (b & 63);
    }
    fn contains(&self, b: u8) -> bool {
        self.0[(b >> 6) as usize] >> (b & 63) & 1 == 1
    }
    fn iter(self) -> impl Iterator<Item = u8> {
        (0..=255u8).filter(move |&b| self.contains(b))
    }
}

/// The grammar state of one sequence being decoded: small, cloned with one allocation
/// (the output text), and no allocation per step once the output's capacity is reserved.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Constraint {
    opts: GrammarOptions,
    st: St,
    out: String,
    forced: [u8; FORCED_CAP],
    forced_len: u8,
}

fn analysis_cap(opts: &GrammarOptions) -> usize {
    opts.max_analysis_bytes.unwrap_or(0)
}

fn lit_text(lit: Lit, opts: &GrammarOptions) -> &'static [u8] {
    match (lit, opts.schema, opts.max_analysis_bytes.is_some()) {
        (Lit::Head, _, true) => b"{\"analysis\": \"",
        (Lit::Head, OutputSchema::Mask, false) => b"{\"recommendations\": {\"FCU_1\": ",
        (Lit::Head, OutputSchema::Action, false) => b"{\"actions\": {\"FCU_1\": ",
        (Lit::Tail, OutputSchema::Mask, _) => b", \"recommendations\": {\"FCU_1\": ",
        (Lit::Tail, OutputSchema::Action, _) => b", \"actions\": {\"FCU_1\": ",
        (Lit::Key, _, _) => b", \"FCU_#\": ",
        (Lit::Open, _, _) => b"[",
        (Lit::End, _, _) => b"}}",
    }
}

/// Byte `at` of a literal, `#` in a key being the FCU's number.
fn lit_byte(lit: Lit, at: u8, fcu: u8, opts: &GrammarOptions) -> Option<u8> {
    let b = *lit_text(lit, opts).get(at as usize)?;
    Some(if lit == Lit::Key && b == b'#' {
        b'1' + fcu
    } else {
        b
    })
}

fn is_text_byte(b: u8) -> bool {
    (0x20..=0x7E).contains(&b) && b != b'"' && b != b'\\'
}

impl St {
    /// The position where a value starts.
    fn value_start(fcu: u8, opts: &GrammarOptions) -> St {
        let pos = match opts.schema {
            OutputSchema::Mask => Pos::Lit {
                lit: Lit::Open,
                at: 0,
            },
            OutputSchema::Action => Pos::Level { min: 0 },
        };
        St { pos, fcu }
    }

    /// The position after a value.
    fn value_end(self) -> St {
        if self.fcu < 6 {
            St {
                pos: Pos::Lit {
                    lit: Lit::Key,
                    at: 0,
                },
                fcu: self.fcu + 1,
            }
        } else {
            St {
                pos: Pos::Lit {
                    lit: Lit::End,
                    at: 0,
                },
                fcu: self.fcu,
            }
        }
    }

    fn start(opts: &GrammarOptions) -> St {
        St {
            pos: Pos::Lit {
                lit: Lit::Head,
                at: 0,
            },
            fcu: 0,
        }
        .settle(opts)
    }

    /// Leave a finished literal for what follows it.
    fn settle(self, opts: &GrammarOptions) -> St {
        let Pos::Lit { lit, at } = self.pos else {
            return self;
        };
        if (at as usize) < lit_text(lit, opts).len() {
            return self;
        }
        let pos = match lit {
            Lit::Head if opts.max_analysis_bytes.is_some() => Pos::Text { len: 0 },
            Lit::Head | Lit::Tail | Lit::Key => return St::value_start(self.fcu, opts),
            Lit::Open => Pos::Level { min: 0 },
            Lit::End => Pos::Done,
        };
        St { pos, ..self }
    }

    /// The state after byte `b`, or None when `b` is not allowed.
    fn step(self, b: u8, opts: &GrammarOptions) -> Option<St> {
        let pos = match self.pos {
            Pos::Lit { lit, at } => {
                if lit_byte(lit, at, self.fcu, opts)? != b {
                    return None;
                }
                return Some(
                    St {
                        pos: Pos::Lit { lit, at: at + 1 },
                        ..self
                    }
                    .settle(opts),
                );
            }
            Pos::Text { .. } if b == b'"' => {
                return Some(
                    St {
                        pos: Pos::Lit {
                            lit: Lit::Tail,
                            at: 0,
                        },
                        ..self
                    }
                    .settle(opts),
                )
            }
            Pos::Text { len } if len < analysis_cap(opts) && is_text_byte(b) => {
                Pos::Text { len: len + 1 }
            }
            Pos::Level { min } if (b'0' + min..=b'3').contains(&b) => match opts.schema {
                OutputSchema::Mask => Pos::AfterLevel { last: b - b'0' },
                OutputSchema::Action => return Some(self.value_end()),
            },
            Pos::AfterLevel { .. } if b == b']' => return Some(self.value_end()),
            Pos::AfterLevel { last } if b == b',' && last < 3 => Pos::Space { last },
            Pos::Space { last } if b == b' ' => Pos::Level { min: last + 1 },
            _ => return None,
        };
        Some(St { pos, ..self })
    }

    /// The bytes allowed here.
    fn allowed(self, opts: &GrammarOptions) -> ByteSet {
        let mut set = ByteSet::default();
        match self.pos {
            Pos::Lit { lit, at } => {
                if let Some(b) = lit_byte(lit, at, self.fcu, opts) {
                    set.insert(b);
                }
            }
            Pos::Text { len } => {
                set.insert(b'"');
                if len < analysis_cap(opts) {
                    (0x20..=0x7E)
                        .filter(|&b| is_text_byte(b))
                        .for_each(|b| set.insert(b));
                }
            }
            Pos::Level { min } => (b'0' + min..=b'3').for_each(|b| set.insert(b)),
            Pos::AfterLevel { last } => {
                set.insert(b']');
                if last < 3 {
                    set.insert(b',');
                }
            }
            Pos::Space { .. } => set.insert(b' '),
            Pos::Done => {}
        }
        set
    }

    /// The one byte allowed here, if exactly one is.
    fn only_byte(self, opts: &GrammarOptions) -> Option<u8> {
        match self.pos {
            Pos::Lit { lit, at } => lit_byte(lit, at, self.fcu, opts),
            Pos::Text { len } if len >= analysis_cap(opts) => Some(b'"'),
            Pos::Level { min: 3 } => Some(b'3'),
            Pos::AfterLevel { last: 3 } => Some(b']'),
            Pos::Space { .. } => Some(b' '),
            _ => None,
        }
    }

    fn is_set_start(self) -> bool {
        self.pos
            == Pos::Lit {
                lit: Lit::Open,
                at: 0,
            }
    }

    fn expected(self) -> &'static str {
        match self.pos {
            Pos::Lit { lit: Lit::Open, .. } => "'[' opening a level set",
            Pos::Lit { .. } => "the JSON skeleton of the schema",
            Pos::Text { .. } => "analysis text (printable ASCII, no '\"' or '\\') or '\"'",
            Pos::Level { min: 0 } => "a level 0..=3",
            Pos::Level { .. } => "a level above the previous one",
            Pos::AfterLevel { last: 3 } => "']'",
            Pos::AfterLevel { .. } => "']' or ','",
            Pos::Space { .. } => "' '",
            Pos::Done => "nothing (the output is complete)",
        }
    }
}

impl Constraint {
    /// The state at the start of an output.
    pub fn new(opts: &GrammarOptions) -> Constraint {
        let mut c = Constraint {
            opts: *opts,
            st: St::start(opts),
            out: String::with_capacity(256 + analysis_cap(opts)),
            forced: [0; FORCED_CAP],
            forced_len: 0,
        };
        c.update_forced();
        c
    }

    /// The options this constraint was made with.
    pub fn options(&self) -> &GrammarOptions {
        &self.opts
    }

    /// The maximal run of bytes the grammar forces from here (the JSON skeleton between
    /// choices, stopping before a set's `[`: see the module docs), or Choice when more than
    /// one byte is possible, or Done.
    pub fn next(&self) -> Next<'_> {
        if self.forced_len > 0 {
            // The forced bytes come from the ASCII skeleton.
            let s = std::str::from_utf8(&self.forced[..self.forced_len as usize]).unwrap_or("");
            Next::Forced(s)
        } else if self.is_done() {
            Next::Done
        } else {
            Next::Choice
        }
    }

    /// Advance by bytes (a forced literal, or a token's bytes). Err if any byte is not
    /// allowed; the state is unchanged then.
    pub fn push_bytes(&mut self, bytes: &[u8]) -> Result<(), GrammarError> {
        let mut st = self.st;
        for (i, &b) in bytes.iter().enumerate() {
            st = st
                .step(b, &self.opts)
                .ok_or_else(|| GrammarError::Rejected {
                    offset: self.out.len() + i,
                    byte: b,
                    expected: st.expected(),
                })?;
        }
        self.st = st;
        // Every accepted byte is ASCII, so this is the same text byte for byte.
        self.out.extend(bytes.iter().map(|&b| char::from(b)));
        self.update_forced();
        Ok(())
    }

    /// Would these bytes be accepted from here (without changing state)?
    pub fn accepts(&self, bytes: &[u8]) -> bool {
        let mut st = self.st;
        for &b in bytes {
            match st.step(b, &self.opts) {
                Some(s) => st = s,
                None => return false,
            }
        }
        true
    }

    /// Token ids allowed here, written into `out` (cleared first): every token whose
    /// bytes (non-empty) are accepted; a multi-byte token may run on into the skeleton.
    /// Two narrowings: with `prefer_set_tokens` and a tokenizer that has set tokens, at the
    /// start of a level set only the 15 set tokens; in the action schema at a level, only
    /// the one-digit tokens. Empty when done. Fast for a byte tokenizer
    /// ([`Tokenizer::is_byte_tokenizer`]: no vocabulary scan); otherwise one pass over the
    /// vocabulary that rejects most tokens on their first byte.
    pub fn allowed_tokens(&self, tok: &dyn Tokenizer, prefer_set_tokens: bool, out: &mut Vec<u32>) {
        out.clear();
        if self.is_done() {
            return;
        }
        let set_tokens = || (1..=15u8).filter_map(|bits| tok.set_token(bits));
        if prefer_set_tokens && self.st.is_set_start() && tok.set_token(1).is_some() {
            out.extend(set_tokens().filter(|&id| self.token_ok(tok, id)));
            return;
        }
        let allowed = self.st.allowed(&self.opts);
        if tok.is_byte_tokenizer() {
            out.extend(allowed.iter().map(u32::from));
            if allowed.contains(b'[') {
                out.extend(set_tokens().filter(|&id| self.token_ok(tok, id)));
            }
            return;
        }
        let one_digit =
            self.opts.schema == OutputSchema::Action && matches!(self.st.pos, Pos::Level { .. });
        for id in 0..tok.vocab_size() as u32 {
            if let Some(b) = tok.token_bytes(id) {
                if !b.is_empty()
                    && allowed.contains(b[0])
                    && (!one_digit || b.len() == 1)
                    && self.accepts(b)
                {
                    out.push(id);
                }
            }
        }
    }

    fn token_ok(&self, tok: &dyn Tokenizer, id: u32) -> bool {
        tok.token_bytes(id)
            .is_some_and(|b| !b.is_empty() && self.accepts(b))
    }

    /// True when the output is complete.
    pub fn is_done(&self) -> bool {
        self.st.pos == Pos::Done
    }

    /// The bytes accepted so far (always ASCII).
    pub fn output(&self) -> &str {
        &self.out
    }

    fn update_forced(&mut self) {
        let mut st = self.st;
        let mut n = 0;
        while n < FORCED_CAP && !st.is_set_start() {
            let Some(b) = st.only_byte(&self.opts) else {
                break;
            };
            let Some(next) = st.step(b, &self.opts) else {
                break;
            };
            self.forced[n] = b;
            n += 1;
            st = next;
        }
        debug_assert!(n < FORCED_CAP, "forced run longer than the buffer");
        self.forced_len = n as u8;
    }
}

#[cfg(test)]
mod tests;
