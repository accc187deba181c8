//! Tests of the output grammar: renderings are accepted, wrong bytes refused, the fast path
//! equals the vocabulary scan, random walks parse to what they chose, set tokens.

use super::*;
use crate::tokenizer::ByteTokenizer;
use hvacrl_mask::{
    parse_action_output, parse_mask_output, render_action_output, render_mask_output,
};
use hvacrl_schema::{JointAction, Mask, Rng};

const MASK: GrammarOptions = GrammarOptions {
    schema: OutputSchema::Mask,
    max_analysis_bytes: None,
};

fn random_sets(rng: &mut Rng) -> [u8; 7] {
    std::array::from_fn(|_| rng.below(15) as u8 + 1)
}

fn random_text(rng: &mut Rng, max: usize) -> String {
    let len = rng.below(max as u64 + 1) as usize;
    (0..len)
        .map(|_| loop {
            let b = 0x20 + rng.below(95) as u8;
            if is_text_byte(b) {
                break char::from(b);
            }
        })
        .collect()
}

/// Feed byte by byte, checking `next` agrees with what comes.
fn feed_bytes(opts: &GrammarOptions, text: &str) -> Constraint {
    let mut c = Constraint::new(opts);
    let mut i = 0;
    let bytes = text.as_bytes();
    while i < bytes.len() {
        if let Next::Forced(f) = c.next() {
            assert!(bytes[i..].starts_with(f.as_bytes()), "{text} at {i}: {f}");
        }
        assert!(c.accepts(&bytes[i..]), "{text} at {i}");
        c.push_bytes(&bytes[i..=i])
            .unwrap_or_else(|e| panic!("{text}: {e}"));
        i += 1;
    }
    assert!(c.is_done(), "{text}");
    assert_eq!(c.next(), Next::Done);
    assert_eq!(c.output(), text);
    c
}

#[test]
fn renderings_are_accepted() {
    let mut rng = Rng::seed_from_u64(11);
    for _ in 0..500 {
        let mask = Mask::from_zone_sets(random_sets(&mut rng)).unwrap();
        let action = JointAction::from_index(rng.below(1 << 14) as u32).unwrap();
        let cap = rng.below(60) as usize;
        let text = random_text(&mut rng, cap);
        for schema in [OutputSchema::Mask, OutputSchema::Action] {
            let render = |a: Option<&str>| match schema {
                OutputSchema::Mask => render_mask_output(mask, a),
                OutputSchema::Action => render_action_output(action, a),
            };
            let no = GrammarOptions {
                schema,
                max_analysis_bytes: None,
            };
            let with = GrammarOptions {
                schema,
                max_analysis_bytes: Some(cap),
            };
            feed_bytes(&no, &render(None));
            feed_bytes(&with, &render(Some(&text)));
            // The analysis is required when configured, and absent otherwise.
            assert!(!Constraint::new(&no).accepts(render(Some(&text)).as_bytes()));
            assert!(!Constraint::new(&with).accepts(render(None).as_bytes()));
            // Whole strings at once.
            let mut c = Constraint::new(&with);
            c.push_bytes(render(Some(&text)).as_bytes()).unwrap();
            assert!(c.is_done());
        }
    }
    // Set-like text in the analysis, and the paper's example shape.
    let text = "Zones 2 and 6: [0, 2] are {occupied}, 'warm'.";
    feed_bytes(
        &GrammarOptions {
            schema: OutputSchema::Mask,
            max_analysis_bytes: Some(4096),
        },
        &render_mask_output(Mask::FULL, Some(text)),
    );
}

/// What a walk chose: the values per FCU and the analysis, read off the automaton's
/// state as each byte goes in (independently of the output text).
#[derive(Default)]
struct Chosen {
    values: [u8; 7],
    analysis: Option<String>,
}

fn push_tracked(c: &mut Constraint, bytes: &[u8], chosen: &mut Chosen) {
    for &b in bytes {
        match c.st.pos {
            Pos::Level { .. } => {
                let d = b - b'0';
                chosen.values[c.st.fcu as usize] |= match c.opts.schema {
                    OutputSchema::Mask => 1 << d,
                    OutputSchema::Action => d,
                };
            }
            Pos::Text { .. } if b != b'"' => chosen
                .analysis
                .get_or_insert_with(String::new)
                .push(char::from(b)),
            Pos::Text { .. } => {
                chosen.analysis.get_or_insert_with(String::new);
            }
            _ => {}
        }
        c.push_bytes(&[b]).unwrap();
    }
}

/// One random walk; returns the output and the number of choices made.
fn walk(rng: &mut Rng, opts: &GrammarOptions, prefer: bool) -> (String, usize) {
    let tok = ByteTokenizer;
    let mut c = Constraint::new(opts);
    let mut chosen = Chosen::default();
    let mut allowed = Vec::new();
    let mut choices = 0;
    for _ in 0..10_000 {
        match c.next() {
            Next::Forced(f) => {
                let f = f.to_owned();
                assert!(!f.is_empty());
                push_tracked(&mut c, f.as_bytes(), &mut chosen);
            }
            Next::Choice => {
                choices += 1;
                c.allowed_tokens(&tok, prefer, &mut allowed);
                assert!(!allowed.is_empty());
                let id = allowed[rng.below(allowed.len() as u64) as usize];
                let bytes = tok.token_bytes(id).unwrap().to_vec();
                push_tracked(&mut c, &bytes, &mut chosen);
            }
            Next::Done => break,
        }
    }
    assert!(c.is_done(), "walk did not finish: {}", c.output());
    let text = c.output().to_owned();
    match opts.schema {
        OutputSchema::Mask => {
            let p = parse_mask_output(&text).unwrap_or_else(|e| panic!("{text}: {e}"));
            assert_eq!(p.sets, chosen.values, "{text}");
            assert_eq!(p.analysis, chosen.analysis, "{text}");
            assert_eq!(render_mask_output(p.mask, p.analysis.as_deref()), text);
        }
        OutputSchema::Action => {
            let p = parse_action_output(&text).unwrap_or_else(|e| panic!("{text}: {e}"));
            assert_eq!(p.levels, chosen.values, "{text}");
            assert_eq!(p.analysis, chosen.analysis, "{text}");
            let again = render_action_output(p.joint_action(), p.analysis.as_deref());
            assert_eq!(again, text);
        }
    }
    if let Some(cap) = opts.max_analysis_bytes {
        assert!(chosen.analysis.is_some_and(|a| a.len() <= cap));
    }
    (text, choices)
}

#[test]
fn random_walks_parse_to_what_they_chose() {
    let mut rng = Rng::seed_from_u64(7);
    let mut seen_levels = [0u32; 16];
    for i in 0..2000 {
        let schema = [OutputSchema::Mask, OutputSchema::Action][i % 2];
        let max_analysis_bytes = (i / 2 % 2 == 1).then(|| rng.below(40) as usize);
        let prefer = i / 4 % 2 == 1;
        let opts = GrammarOptions {
            schema,
            max_analysis_bytes,
        };
        let (text, choices) = walk(&mut rng, &opts, prefer);
        if schema == OutputSchema::Mask {
            let p = parse_mask_output(&text).unwrap();
            p.sets.iter().for_each(|&s| seen_levels[s as usize] += 1);
            if prefer && max_analysis_bytes.is_none() {
                assert_eq!(choices, 7, "{text}");
            }
        } else if max_analysis_bytes.is_none() {
            assert_eq!(choices, 7, "{text}");
        }
    }
    // Every level set comes up.
    assert!(seen_levels[1..].iter().all(|&n| n > 0), "{seen_levels:?}");
}

#[test]
fn set_tokens_make_seven_choices() {
    let tok = ByteTokenizer;
    let mut c = Constraint::new(&MASK);
    let mut allowed = Vec::new();
    let mut choices = 0;
    loop {
        match c.next() {
            Next::Done => break,
            Next::Forced(f) => {
                let f = f.to_owned();
                c.push_bytes(f.as_bytes()).unwrap();
            }
            Next::Choice => {
                choices += 1;
                c.allowed_tokens(&tok, true, &mut allowed);
                assert_eq!(allowed, (259..=273).collect::<Vec<_>>());
                let id = allowed[choices * 2 % 15];
                c.push_bytes(tok.token_bytes(id).unwrap()).unwrap();
            }
        }
    }
    assert_eq!(choices, 7);
    // Without preferring, the byte `[` and the set tokens are offered.
    let mut c = Constraint::new(&MASK);
    c.push_bytes(b"{\"recommendations\": {\"FCU_1\": ").unwrap();
    c.allowed_tokens(&tok, false, &mut allowed);
    assert_eq!(allowed.len(), 16);
    assert_eq!(allowed[0], u32::from(b'['));
    // The action schema offers exactly the four digits.
    let c = Constraint::new(&GrammarOptions {
        schema: OutputSchema::Action,
        max_analysis_bytes: None,
    });
    assert_eq!(c.next(), Next::Forced("{\"actions\": {\"FCU_1\": "));
    let mut c = c.clone();
    c.push_bytes(b"{\"actions\": {\"FCU_1\": ").unwrap();
    c.allowed_tokens(&tok, true, &mut allowed);
    assert_eq!(allowed, vec![48, 49, 50, 51]);
}

#[test]
fn wrong_bytes_are_refused_and_change_nothing() {
    let refused = |c: &mut Constraint, bytes: &[u8]| {
        let before = c.clone();
        assert!(!c.accepts(bytes));
        assert!(
            c.push_bytes(bytes).is_err(),
            "{:?}",
            String::from_utf8_lossy(bytes)
        );
        assert_eq!(*c, before);
    };
    let mut c = Constraint::new(&MASK);
    assert_eq!(c.next(), Next::Forced("{\"recommendations\": {\"FCU_1\": "));
    refused(&mut c, b"{ ");
    refused(&mut c, b"{\"analysis\"");
    c.push_bytes(b"{\"recommendations\": {\"FCU_1\": ").unwrap();
    assert_eq!(c.next(), Next::Choice);
    refused(&mut c, b"[2, 1]");
    refused(&mut c, b"[1, 1]");
    refused(&mut c, b"[4]");
    refused(&mut c, b"[]");
    refused(&mut c, b"[1,2]");
    refused(&mut c, b"[0, 1, 2, 3, ");
    refused(&mut c, b"[0, 1]}");
    c.push_bytes(b"[2").unwrap();
    refused(&mut c, b", 2");
    refused(&mut c, b", 1");
    let e = c.push_bytes(b", 0").unwrap_err();
    assert_eq!(
        e,
        GrammarError::Rejected {
            offset: 34,
            byte: b'0',
            expected: "a level above the previous one"
        }
    );
    // After `2`, a comma forces the 3.
    c.push_bytes(b",").unwrap();
    assert_eq!(c.next(), Next::Forced(" 3], \"FCU_2\": "));

    let mut a = Constraint::new(&GrammarOptions {
        schema: OutputSchema::Action,
        max_analysis_bytes: Some(3),
    });
    assert_eq!(a.next(), Next::Forced("{\"analysis\": \""));
    a.push_bytes(b"{\"analysis\": \"a").unwrap();
    refused(&mut a, b"\\");
    refused(&mut a, "\u{e9}".as_bytes());
    refused(&mut a, b"\n");
    a.push_bytes(b"bc").unwrap();
    // The cap is reached: only the closing quote.
    refused(&mut a, b"d");
    refused(&mut a, b"d\"");
    assert_eq!(a.next(), Next::Forced("\", \"actions\": {\"FCU_1\": "));
    a.push_bytes(b"\", \"actions\": {\"FCU_1\": ").unwrap();
    refused(&mut a, b"4");
    refused(&mut a, b"[1]");
    refused(&mut a, b"\"1\"");
    a.push_bytes(b"1, \"FCU_2\": 0, \"FCU_3\": 0, \"FCU_4\": 0, \"FCU_5\": 0, \"FCU_6\": 0")
        .unwrap();
    refused(&mut a, b", \"FCU_8\"");
    a.push_bytes(b", \"FCU_7\": 3}}").unwrap();
    assert!(a.is_done());
    refused(&mut a, b" ");
    let mut out = vec![1];
    a.allowed_tokens(&ByteTokenizer, true, &mut out);
    assert!(out.is_empty());
    assert!(parse_action_output(a.output()).is_ok());

    // An empty analysis cap forces the whole head.
    let z = Constraint::new(&GrammarOptions {
        schema: OutputSchema::Mask,
        max_analysis_bytes: Some(0),
    });
    assert_eq!(
        z.next(),
        Next::Forced("{\"analysis\": \"\", \"recommendations\": {\"FCU_1\": ")
    );
}

/// A byte tokenizer that hides that it is one, so the generic path runs.
struct Scanned;
impl Tokenizer for Scanned {
    fn vocab_size(&self) -> usize {
        ByteTokenizer.vocab_size()
    }
    fn encode(&self, text: &str) -> Vec<u32> {
        ByteTokenizer.encode(text)
    }
    fn decode(&self, ids: &[u32]) -> String {
        ByteTokenizer.decode(ids)
    }
    fn token_bytes(&self, id: u32) -> Option<&[u8]> {
        ByteTokenizer.token_bytes(id)
    }
    fn bos(&self) -> Option<u32> {
        None
    }
    fn eos(&self) -> Option<u32> {
        None
    }
    fn pad(&self) -> u32 {
        0
    }
    fn set_token(&self, bits: u8) -> Option<u32> {
        ByteTokenizer.set_token(bits)
    }
    fn token_id(&self, content: &str) -> Option<u32> {
        ByteTokenizer.token_id(content)
    }
}

#[test]
fn fast_path_equals_vocabulary_scan() {
    let mut rng = Rng::seed_from_u64(3);
    let (mut fast, mut slow) = (Vec::new(), Vec::new());
    for i in 0..200 {
        let opts = GrammarOptions {
            schema: [OutputSchema::Mask, OutputSchema::Action][i % 2],
            max_analysis_bytes: (i % 3 == 0).then_some(8),
        };
        let mut c = Constraint::new(&opts);
        while !c.is_done() {
            for prefer in [false, true] {
                c.allowed_tokens(&ByteTokenizer, prefer, &mut fast);
                c.allowed_tokens(&Scanned, prefer, &mut slow);
                fast.sort_unstable();
                assert_eq!(fast, slow, "{}", c.output());
            }
            let id = slow[rng.below(slow.len() as u64) as usize];
            c.push_bytes(ByteTokenizer.token_bytes(id).unwrap())
                .unwrap();
        }
    }
}
