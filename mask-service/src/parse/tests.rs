//! Tests of the mask and action parsers: the paper's example, documented variations, near
//! misses and typed errors, random round trips, hostile input and random mutations (checked
//! against serde_json), and a timing run by hand.

use super::*;
use hvacrl_schema::Rng;
use serde_json::Value;
use std::time::{Duration, Instant};

/// `assert!(matches!(…))` that shows `{value:?}` when it fails.
macro_rules! assert_matches {
    ($value:ident, $pattern:pat $(if $guard:expr)?) => {
        assert!(matches!($value, $pattern $(if $guard)?), "{:?}", $value)
    };
}

const EXAMPLE: &str = r#"{"analysis": "Zones 2 and 6 are occupied and warm.", "recommendations": {"FCU_1": [0], "FCU_2": [2, 3], "FCU_3": [0, 1], "FCU_4": [1, 2, 3], "FCU_5": [0], "FCU_6": [3], "FCU_7": [0, 1]}}"#;

/// `{"recommendations": {"FCU_1": v1, ..., "FCU_7": v7}}`
fn doc(values: [&str; N_ZONES]) -> String {
    let body: Vec<String> = values
        .iter()
        .enumerate()
        .map(|(j, v)| format!("\"FCU_{}\": {v}", j + 1))
        .collect();
    format!("{{\"recommendations\": {{{}}}}}", body.join(", "))
}

/// A valid mask document with FCU_`fcu` given `value`, all others `[0]`.
fn doc_one(fcu: usize, value: &str) -> String {
    let mut v = ["[0]"; N_ZONES];
    v[fcu - 1] = value;
    doc(v)
}

fn err(input: &str) -> ParseError {
    match parse_mask_output(input) {
        Ok(p) => panic!("accepted {input:?} as {p:?}"),
        Err(e) => e,
    }
}

fn err_bytes(input: &[u8], limits: &ParseLimits) -> ParseError {
    match parse_mask_output_with(input, limits) {
        Ok(p) => panic!("accepted as {p:?}"),
        Err(e) => e,
    }
}

fn big_limits() -> ParseLimits {
    ParseLimits {
        max_input_bytes: 4 << 20,
        max_analysis_bytes: DEFAULT_MAX_ANALYSIS_BYTES,
    }
}

fn shuffle<T>(rng: &mut Rng, v: &mut [T]) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.below(i as u64 + 1) as usize);
    }
}

fn random_mask(rng: &mut Rng) -> Mask {
    let sets: [u8; N_ZONES] = std::array::from_fn(|_| 1 + rng.below(15) as u8);
    Mask::from_zone_sets(sets).unwrap()
}

fn random_text(rng: &mut Rng) -> String {
    const POOL: &[char] = &[
        'a', 'Z', '2', ' ', '.', '"', '\\', '/', '\n', '\t', '\r', '\u{0}', '\u{8}', '\u{c}',
        '\u{1f}', '\u{7f}', 'é', '中', '😀', '\u{2028}', '\u{ffff}', '{', '[',
    ];
    let n = rng.below(60) as usize;
    (0..n)
        .map(|_| POOL[rng.below(POOL.len() as u64) as usize])
        .collect()
}

fn ws(rng: &mut Rng) -> &'static str {
    const WS: [&str; 8] = ["", "", "", " ", "\n", "\t", "\r\n", "  \n\t "];
    WS[rng.below(WS.len() as u64) as usize]
}

fn hex4(rng: &mut Rng, v: u32) -> String {
    let s = format!("{v:04x}");
    if rng.below(2) == 0 {
        s.to_uppercase()
    } else {
        s
    }
}

/// The text as a JSON string with randomly chosen (valid) escapes.
fn noisy_string(rng: &mut Rng, text: &str) -> String {
    let mut out = String::from("\"");
    for c in text.chars() {
        let r = rng.below(4);
        let code = c as u32;
        if r == 0 {
            if code > 0xFFFF {
                let v = code - 0x10000;
                out += &format!(
                    "\\u{}\\u{}",
                    hex4(rng, 0xD800 + (v >> 10)),
                    hex4(rng, 0xDC00 + (v & 0x3FF))
                );
            } else {
                out += &format!("\\u{}", hex4(rng, code));
            }
            continue;
        }
        match c {
            '"' => out += "\\\"",
            '\\' => out += "\\\\",
            '/' if r == 1 => out += "\\/",
            '\n' => out += "\\n",
            '\r' => out += "\\r",
            '\t' => out += "\\t",
            '\u{8}' => out += "\\b",
            '\u{c}' => out += "\\f",
            _ if code < 0x20 => out += &format!("\\u{}", hex4(rng, code)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// A valid output with keys shuffled, levels shuffled, random whitespace and escapes.
/// `values[j]` renders FCU j+1's value.
fn noisy_doc(
    rng: &mut Rng,
    section: &str,
    values: &[String; N_ZONES],
    analysis: Option<&str>,
) -> String {
    let mut fcus: Vec<usize> = (0..N_ZONES).collect();
    shuffle(rng, &mut fcus);
    let mut body = String::new();
    for (i, &j) in fcus.iter().enumerate() {
        if i > 0 {
            body += &format!("{},{}", ws(rng), ws(rng));
        }
        body += &format!("\"FCU_{}\"{}:{}{}", j + 1, ws(rng), ws(rng), values[j]);
    }
    let section = format!(
        "\"{section}\"{}:{}{{{}{body}{}}}",
        ws(rng),
        ws(rng),
        ws(rng),
        ws(rng)
    );
    let mut members = vec![section];
    if let Some(a) = analysis {
        members.push(format!(
            "\"analysis\"{}:{}{}",
            ws(rng),
            ws(rng),
            noisy_string(rng, a)
        ));
    }
    shuffle(rng, &mut members);
    let sep = format!("{},{}", ws(rng), ws(rng));
    format!(
        "{}{{{}{}{}}}{}",
        ws(rng),
        ws(rng),
        members.join(&sep),
        ws(rng),
        ws(rng)
    )
}

fn noisy_mask_doc(rng: &mut Rng, mask: Mask, analysis: Option<&str>) -> String {
    let values: [String; N_ZONES] = std::array::from_fn(|z| {
        let mut levels: Vec<u8> = mask.zone_levels(z).collect();
        shuffle(rng, &mut levels);
        let mut s = format!("[{}", ws(rng));
        for (i, l) in levels.iter().enumerate() {
            if i > 0 {
                s += &format!("{},{}", ws(rng), ws(rng));
            }
            s += &l.to_string();
        }
        s + ws(rng) + "]"
    });
    noisy_doc(rng, "recommendations", &values, analysis)
}

fn noisy_action_doc(rng: &mut Rng, action: JointAction, analysis: Option<&str>) -> String {
    let values: [String; N_ZONES] = std::array::from_fn(|z| action.level(z).to_string());
    noisy_doc(rng, "actions", &values, analysis)
}

#[test]
fn parse_accepts_the_paper_example_and_renders_it_back() {
    let p = parse_mask_output(EXAMPLE).unwrap();
    assert_eq!(
        p.sets,
        [0b0001, 0b1100, 0b0011, 0b1110, 0b0001, 0b1000, 0b0011]
    );
    assert_eq!(
        p.mask,
        Mask::from_level_lists(&[&[0], &[2, 3], &[0, 1], &[1, 2, 3], &[0], &[3], &[0, 1]]).unwrap()
    );
    assert_eq!(
        p.analysis.as_deref(),
        Some("Zones 2 and 6 are occupied and warm.")
    );
    // The canonical form is exactly the paper's layout.
    assert_eq!(render_mask_output(p.mask, p.analysis.as_deref()), EXAMPLE);
}

#[test]
fn parse_round_trips_random_masks_canonical_and_noisy() {
    let mut rng = Rng::seed_from_u64(4);
    for i in 0..3000 {
        let mask = random_mask(&mut rng);
        let text = random_text(&mut rng);
        let analysis = (i % 3 != 0).then_some(text.as_str());
        let want = ParsedOutput {
            mask,
            sets: std::array::from_fn(|z| mask.zone_set(z)),
            analysis: analysis.map(str::to_owned),
        };
        let canonical = render_mask_output(mask, analysis);
        assert_eq!(
            parse_mask_output(&canonical).as_ref(),
            Ok(&want),
            "{canonical}"
        );
        let noisy = noisy_mask_doc(&mut rng, mask, analysis);
        let got = parse_mask_output(&noisy);
        assert_eq!(got.as_ref(), Ok(&want), "{noisy:?}");
        // Canonical rendering is a normal form.
        let p = got.unwrap();
        assert_eq!(render_mask_output(p.mask, p.analysis.as_deref()), canonical);
    }
}

#[test]
fn parse_round_trips_random_actions_canonical_and_noisy() {
    let mut rng = Rng::seed_from_u64(5);
    for i in 0..3000 {
        let action = JointAction::from_index(rng.below(16384) as u32).unwrap();
        let text = random_text(&mut rng);
        let analysis = (i % 3 != 0).then_some(text.as_str());
        let want = ParsedAction {
            levels: action.levels(),
            analysis: analysis.map(str::to_owned),
        };
        let canonical = render_action_output(action, analysis);
        assert_eq!(
            parse_action_output(&canonical).as_ref(),
            Ok(&want),
            "{canonical}"
        );
        let noisy = noisy_action_doc(&mut rng, action, analysis);
        let got = parse_action_output(&noisy).unwrap();
        assert_eq!(got, want, "{noisy:?}");
        assert_eq!(got.joint_action(), action);
    }
    let a = JointAction::from_levels([2, 0, 1, 3, 0, 0, 1]).unwrap();
    assert_eq!(
        render_action_output(a, Some("hi")),
        r#"{"analysis": "hi", "actions": {"FCU_1": 2, "FCU_2": 0, "FCU_3": 1, "FCU_4": 3, "FCU_5": 0, "FCU_6": 0, "FCU_7": 1}}"#
    );
}

#[test]
fn parse_accepts_the_documented_variations() {
    let base = parse_mask_output(EXAMPLE).unwrap();
    // No analysis.
    let p = parse_mask_output(&render_mask_output(base.mask, None)).unwrap();
    assert_eq!((p.mask, p.analysis), (base.mask, None));
    // Analysis after the recommendations, every JSON whitespace, empty analysis.
    let src = " \t\r\n{ \"recommendations\" :\n{\"FCU_7\":[1,0],\"FCU_6\":[3],\"FCU_5\":[0],\"FCU_4\":[3,2,1],\"FCU_3\":[1,0],\"FCU_2\":[3,2],\"FCU_1\":[0]}\t,\r\"analysis\":\"\" }\n\n";
    let p = parse_mask_output(src).unwrap();
    assert_eq!(p.mask, base.mask);
    assert_eq!(p.analysis.as_deref(), Some(""));
    // Escaped keys compare after unescaping; all escapes decode.
    let src = doc_one(1, "[0]")
        .replace("\"FCU_1\"", "\"FCU\\u005f1\"")
        .replace(
            "{\"recommendations\"",
            r#"{"analysis": "\"\\\/\b\f\n\r\t\u00e9\uD83D\uDE00\u0000", "recommendations""#,
        );
    let p = parse_mask_output(&src).unwrap();
    assert_eq!(p.analysis.as_deref(), Some("\"\\/\u{8}\u{c}\n\r\té😀\u{0}"));
    // The analysis cap is inclusive, in decoded UTF-8 bytes.
    let limits = ParseLimits {
        max_analysis_bytes: 8,
        ..ParseLimits::default()
    };
    let ok = render_mask_output(base.mask, Some("ééé\\n"));
    assert!(parse_mask_output_with(ok.as_bytes(), &limits).is_ok());
    let long = render_mask_output(base.mask, Some("ééé\\nx"));
    assert!(matches!(
        err_bytes(long.as_bytes(), &limits),
        ParseError::TooLong {
            part: "analysis",
            limit: 8,
            ..
        }
    ));
}

#[test]
fn parse_rejects_near_misses() {
    let good = doc_one(1, "[0]");
    parse_mask_output(&good).unwrap();
    let bad = [
        format!("\u{feff}{good}"),                // byte-order mark
        good.replace("[0]}", "[0],}"),            // trailing comma in object
        doc_one(2, "[0, 1,]"),                    // trailing comma in list
        doc_one(2, "[0 1]"),                      // missing comma
        doc_one(2, "[0,,1]"),                     // double comma
        doc_one(2, "0"),                          // bare level in the mask schema
        doc_one(2, "[true]"),                     // not a number
        doc_one(2, "[null]"),                     //
        doc_one(2, "[+1]"),                       // plus sign
        doc_one(2, "[0x1]"),                      // hex
        doc_one(2, "[NaN]"),                      //
        doc_one(2, "[1_]"),                       //
        doc_one(2, "{\"a\": 1}"),                 // object as value
        doc_one(2, "[0, 1, 2, 3, 0]"),            // five levels
        good.replace("\"FCU_1\"", "'FCU_1'"),     // single quotes
        good.replace("\"FCU_1\"", "FCU_1"),       // bare key
        good.replace("\"FCU_1\"", "\"fcu_1\""),   // case
        good.replace("\"FCU_1\"", "\"FCU_0\""),   //
        good.replace("\"FCU_1\"", "\"FCU_1 \""),  //
        good.replace("\"FCU_1\"", "\"FCU_01\""),  //
        good.replace("\"FCU_1\":", "\"FCU_1\"="), // not a colon
        good.replace("{\"rec", "{\"analysis\": null, \"rec"),
        good.replace("{\"rec", "{\"analysis\": 5, \"rec"),
        good.replace("{\"rec", "{\"analysis\": [\"x\"], \"rec"),
        good.replace("{\"rec", "{\"analysis\": \"a\tb\", \"rec"), // raw tab
        good.replace("{\"rec", "{\"analysis\": \"\\x\", \"rec"),
        good.replace("{\"rec", "{\"analysis\": \"\\u12G4\", \"rec"),
        good.replace("{\"rec", "{\"analysis\": \"\\U0041\", \"rec"),
        good.replace("{\"rec", "// hi\n{\"rec"),
        format!("{good}{good}"),
        format!("[{good}]"),
        "{\"recommendations\": [[0], [0], [0], [0], [0], [0], [0]]}".to_owned(),
        String::new(),
        "   ".to_owned(),
    ];
    for src in &bad {
        assert!(parse_mask_output(src).is_err(), "accepted {src:?}");
    }
    // The action schema is strict the same way.
    let good = r#"{"actions": {"FCU_1": 0, "FCU_2": 0, "FCU_3": 0, "FCU_4": 0, "FCU_5": 0, "FCU_6": 0, "FCU_7": 0}}"#;
    parse_action_output(good).unwrap();
    for (from, to) in [
        ("\"FCU_1\": 0", "\"FCU_1\": [0]"),
        ("\"FCU_1\": 0", "\"FCU_1\": 4"),
        ("\"FCU_1\": 0", "\"FCU_1\": \"0\""),
        ("\"FCU_1\": 0", "\"FCU_1\": 0.0"),
        ("\"FCU_1\": 0", "\"FCU_1\": -0"),
        ("\"FCU_1\": 0, ", ""),
        ("\"actions\"", "\"recommendations\""),
    ] {
        let src = good.replace(from, to);
        assert!(parse_action_output(&src).is_err(), "accepted {src:?}");
    }
    // And neither parser accepts the other's schema.
    assert!(parse_action_output(EXAMPLE).is_err());
    assert!(parse_mask_output(good).is_err());
}

#[test]
fn parse_errors_are_typed_and_say_where() {
    use ParseError::*;
    let at = |src: &str, pat: &str| src.find(pat).unwrap();

    // Truncated
    let src = r#"{"recommendations": {"FCU_1": [0"#;
    let e = err(src);
    assert_matches!(e, Truncated { offset, .. } if offset == src.len());
    assert!(
        e.to_string().contains(&format!("byte {}", src.len())),
        "{e}"
    );

    // TrailingText
    let src = format!("{EXAMPLE} \n x");
    let e = err(&src);
    assert_eq!(
        e,
        TrailingText {
            offset: EXAMPLE.len() + 3
        }
    );
    assert!(
        e.to_string()
            .contains(&format!("byte {}", EXAMPLE.len() + 3)),
        "{e}"
    );

    // UnexpectedChar: deeper nesting than the schema.
    let src = doc_one(1, "[[0]]");
    let e = err(&src);
    let off = at(&src, "[[") + 1;
    assert_eq!(
        e,
        UnexpectedChar {
            offset: off,
            found: '[',
            expected: EXPECT_LEVEL
        }
    );
    assert_eq!(
        e.to_string(),
        format!("unexpected '[' at byte {off}: expected a level 0, 1, 2 or 3")
    );
    // Non-ASCII is named as the character.
    let e = err(&doc_one(1, "[é]"));
    assert_matches!(e, UnexpectedChar { found: 'é', .. });

    // InvalidUtf8
    let mut src = doc_one(1, "[0]")
        .replace("{\"rec", "{\"analysis\": \"ab?\", \"rec")
        .into_bytes();
    let off = src.iter().position(|&b| b == b'?').unwrap();
    src[off] = 0xFF;
    let e = err_bytes(&src, &ParseLimits::default());
    assert_eq!(e, InvalidUtf8 { offset: off });
    assert!(e.to_string().contains(&format!("byte {off}")), "{e}");
    src[off] = 0xC3; // a lead byte followed by '"'
    assert_eq!(
        err_bytes(&src, &ParseLimits::default()),
        InvalidUtf8 { offset: off }
    );
    let mut src = doc_one(1, "[0]").into_bytes();
    src[0] = 0xFF;
    assert_eq!(
        err_bytes(&src, &ParseLimits::default()),
        InvalidUtf8 { offset: 0 }
    );

    // LoneSurrogate
    for s in [
        r"\uD800",
        r"\uDC00",
        r"\uD800\u0041",
        r"\uD800x",
        r"\uD800\n",
        r"\udbff\udbff",
    ] {
        let src = doc_one(1, "[0]").replace("{\"rec", &format!("{{\"analysis\": \"ab{s}\", \"rec"));
        let e = err(&src);
        assert_eq!(e, LoneSurrogate { offset: 16 }, "{s}");
        assert!(e.to_string().contains("byte 16"), "{e}");
    }

    // UnknownKey, at both levels.
    let src = doc_one(1, "[0]").replace("FCU_7", "FCU_8");
    let e = err(&src);
    assert!(
        matches!(&e, UnknownKey { offset, key, .. } if *offset == at(&src, "\"FCU_8") && key == "FCU_8"),
        "{e:?}"
    );
    assert!(e.to_string().contains("\"FCU_8\""), "{e}");
    let e = err(r#"{"analysis": "x", "confidence": 0.9}"#);
    assert!(
        matches!(&e, UnknownKey { offset: 18, key, .. } if key == "confidence"),
        "{e:?}"
    );
    assert!(
        e.to_string()
            .contains("\"analysis\" or \"recommendations\""),
        "{e}"
    );
    // A long key is shortened in the message.
    let long = "k".repeat(1000);
    let e = err(&format!("{{\"{long}\": 1}}"));
    assert!(
        matches!(&e, UnknownKey { key, .. } if key.len() < 50),
        "{e:?}"
    );

    // DuplicateKey
    let src = doc_one(1, "[0]").replace("\"FCU_4\": [0]", "\"FCU_3\": [1]");
    let e = err(&src);
    let off = src.rfind("\"FCU_3\"").unwrap();
    assert_eq!(
        e,
        DuplicateKey {
            offset: off,
            key: "FCU_3"
        }
    );
    assert!(e.to_string().contains("FCU_3") && e.to_string().contains(&format!("byte {off}")));
    let src =
        doc_one(1, "[0]").replace("{\"rec", "{\"analysis\": \"a\", \"analysis\": \"b\", \"rec");
    assert_eq!(
        err(&src),
        DuplicateKey {
            offset: 18,
            key: "analysis"
        }
    );
    let src = format!(
        "{}, \"recommendations\": {{}}}}",
        &EXAMPLE[..EXAMPLE.len() - 1]
    );
    assert!(matches!(
        err(&src),
        DuplicateKey {
            key: "recommendations",
            ..
        }
    ));

    // MissingFcu
    let src = doc_one(1, "[0]").replace("\"FCU_4\": [0], ", "");
    let e = err(&src);
    assert_eq!(
        e,
        MissingFcu {
            offset: src.len() - 2,
            fcu: 4,
            section: "recommendations"
        }
    );
    assert!(e.to_string().contains("FCU_4"), "{e}");
    assert!(matches!(
        err(r#"{"recommendations": {}}"#),
        MissingFcu { fcu: 1, .. }
    ));

    // MissingRecommendations / MissingActions
    let e = err(r#"{"analysis": "x"}"#);
    assert_eq!(e, MissingRecommendations { offset: 16 });
    assert!(e.to_string().contains("recommendations") && e.to_string().contains("byte 16"));
    assert_eq!(err("{ }"), MissingRecommendations { offset: 2 });
    assert_eq!(
        parse_action_output(r#"{"analysis": "x"}"#),
        Err(MissingActions { offset: 16 })
    );

    // EmptySet
    let src = doc_one(2, "[ ]");
    let e = err(&src);
    assert_eq!(
        e,
        EmptySet {
            offset: at(&src, "[ ]"),
            fcu: 2
        }
    );
    assert!(e.to_string().starts_with("FCU_2: "), "{e}");

    // LevelOutOfRange, with the message of the issue.
    let src = doc_one(3, "[0, 4]");
    let e = err(&src);
    let off = at(&src, "4]");
    assert_eq!(
        e,
        LevelOutOfRange {
            offset: off,
            fcu: 3,
            level: 4
        }
    );
    assert_eq!(
        e.to_string(),
        format!("FCU_3: level 4 is out of range: expected 0, 1, 2 or 3 (byte {off})")
    );
    assert!(matches!(
        err(&doc_one(1, "[-1]")),
        LevelOutOfRange {
            level: -1,
            fcu: 1,
            ..
        }
    ));
    let e = err(&doc_one(1, "[99999999999999999999999]"));
    assert_matches!(
        e,
        LevelOutOfRange {
            level: i64::MAX,
            ..
        }
    );
    assert!(e.to_string().contains("or more"), "{e}");
    let e = parse_action_output(
        r#"{"actions": {"FCU_1": 0, "FCU_2": 0, "FCU_3": 0, "FCU_4": 0, "FCU_5": 7, "FCU_6": 0, "FCU_7": 0}}"#,
    )
    .unwrap_err();
    assert_matches!(
        e,
        LevelOutOfRange {
            fcu: 5,
            level: 7,
            ..
        }
    );

    // LevelNotInteger
    for v in [
        "1.0", "1e0", "1E+0", "-0", "01", "00", "-", "\"1\"", "1.", "-01", "2-1",
    ] {
        let src = doc_one(6, &format!("[0, {v}]"));
        let e = err(&src);
        let off = at(&src, &format!("{v}]"));
        assert_eq!(
            e,
            LevelNotInteger {
                offset: off,
                fcu: 6
            },
            "{v}"
        );
        assert!(
            e.to_string().starts_with("FCU_6: ") && e.to_string().contains(&format!("byte {off}"))
        );
    }

    // DuplicateLevel
    let src = doc_one(7, "[1, 2, 1]");
    let e = err(&src);
    let off = at(&src, "1]");
    assert_eq!(
        e,
        DuplicateLevel {
            offset: off,
            fcu: 7,
            level: 1
        }
    );
    assert!(
        e.to_string().starts_with("FCU_7: level 1 is listed twice"),
        "{e}"
    );

    // TooLong: the input, then the analysis.
    let src = format!("{}{EXAMPLE}", " ".repeat(DEFAULT_MAX_INPUT_BYTES));
    let e = err(&src);
    assert_eq!(
        e,
        TooLong {
            offset: DEFAULT_MAX_INPUT_BYTES,
            limit: DEFAULT_MAX_INPUT_BYTES,
            part: "input"
        }
    );
    assert!(e.to_string().contains("input is too long"), "{e}");
    let text = "x".repeat(DEFAULT_MAX_ANALYSIS_BYTES + 1);
    let e = err(&render_mask_output(Mask::FULL, Some(&text)));
    assert_eq!(
        e,
        TooLong {
            offset: 14 + DEFAULT_MAX_ANALYSIS_BYTES,
            limit: DEFAULT_MAX_ANALYSIS_BYTES,
            part: "analysis"
        }
    );
    assert!(e.to_string().contains("analysis is too long"), "{e}");

    // The accessors.
    assert_eq!(err(&doc_one(3, "[9]")).fcu(), Some(3));
    assert_eq!(
        err(&doc_one(3, "[9]")).offset(),
        at(&doc_one(3, "[9]"), "9")
    );
}

/// The valid outputs used as prefixes and fuzz seeds (none ends in whitespace).
fn seeds() -> Vec<Vec<u8>> {
    let mut rng = Rng::seed_from_u64(11);
    let mut out = vec![EXAMPLE.as_bytes().to_vec()];
    for i in 0..24 {
        let mask = random_mask(&mut rng);
        let action = mask.sample(&mut rng);
        let text = random_text(&mut rng);
        let analysis = (i % 4 != 0).then_some(text.as_str());
        out.push(render_mask_output(mask, analysis).into_bytes());
        out.push(render_action_output(action, analysis).into_bytes());
        out.push(
            noisy_mask_doc(&mut rng, mask, analysis)
                .trim_end()
                .as_bytes()
                .to_vec(),
        );
        out.push(
            noisy_action_doc(&mut rng, action, analysis)
                .trim_end()
                .as_bytes()
                .to_vec(),
        );
    }
    out
}

#[test]
fn parse_rejects_every_strict_prefix_as_truncated() {
    let limits = ParseLimits::default();
    for seed in seeds() {
        let is_mask = parse_mask_output_with(&seed, &limits).is_ok();
        assert!(is_mask || parse_action_output_with(&seed, &limits).is_ok());
        for k in 0..seed.len() {
            let prefix = &seed[..k];
            let e = if is_mask {
                parse_mask_output_with(prefix, &limits).map(|_| ())
            } else {
                parse_action_output_with(prefix, &limits).map(|_| ())
            };
            match e {
                Err(ParseError::Truncated { offset, .. }) if offset == k => {}
                other => panic!(
                    "prefix {:?} gave {other:?}",
                    String::from_utf8_lossy(prefix)
                ),
            }
        }
    }
}

/// Does `v` satisfy the schema (as serde_json sees it; duplicate keys are invisible)?
/// A rejected input `m`: the error points inside it, and whatever serde_json (`judge`,
/// where it can judge) finds schema-valid for `section` we accept, except for what
/// serde_json cannot see (duplicate keys) or does not reject (-0).
fn check_rejection(
    e: &ParseError,
    m: &[u8],
    judge: Option<&Value>,
    section: &str,
    limits: &ParseLimits,
) {
    assert!(e.offset() <= m.len(), "{e:?}");
    assert!(!e.to_string().is_empty());
    if let Some(v) = judge {
        if schema_sets(v, section, limits.max_analysis_bytes).is_some() {
            assert!(
                matches!(
                    e,
                    ParseError::DuplicateKey { .. } | ParseError::LevelNotInteger { .. }
                ),
                "rejected schema-valid {:?}: {e}",
                String::from_utf8_lossy(m)
            );
        }
    }
}

fn schema_sets(v: &Value, section: &str, cap: usize) -> Option<([u8; N_ZONES], Option<String>)> {
    let top = v.as_object()?;
    if top.keys().any(|k| k != "analysis" && k != section) {
        return None;
    }
    let analysis = match top.get("analysis") {
        None => None,
        Some(a) => Some(a.as_str().filter(|a| a.len() <= cap)?.to_owned()),
    };
    let fcus = top.get(section)?.as_object()?;
    if fcus.len() != N_ZONES {
        return None;
    }
    let mut sets = [0u8; N_ZONES];
    for (j, set) in sets.iter_mut().enumerate() {
        let value = fcus.get(&format!("FCU_{}", j + 1))?;
        let levels: Vec<&Value> = match value.as_array() {
            Some(list) if section == "recommendations" => list.iter().collect(),
            None if section == "actions" => vec![value],
            _ => return None,
        };
        if levels.is_empty() {
            return None;
        }
        for l in levels {
            let l = l.as_u64().filter(|&l| l < 4)?;
            if *set & (1 << l) != 0 {
                return None;
            }
            *set |= 1 << l;
        }
    }
    Some((sets, analysis))
}

#[test]
fn parse_survives_100k_random_mutations_and_agrees_with_serde_json() {
    const INTERESTING: &[u8] = b"[]{}\",:0123456789-+.eE \\u\nxF_\x00\x7f\xff\xc3\xa9";
    let limits = ParseLimits::default();
    let seeds = seeds();
    let mut rng = Rng::seed_from_u64(2024);
    let (mut ok, mut rejected) = (0u32, 0u32);
    let started = Instant::now();
    for _ in 0..100_000 {
        let mut m = seeds[rng.below(seeds.len() as u64) as usize].clone();
        for _ in 0..1 + rng.below(4) {
            let pick = |rng: &mut Rng| INTERESTING[rng.below(INTERESTING.len() as u64) as usize];
            let n = m.len() as u64;
            let i = rng.below(n.max(1)) as usize;
            match rng.below(7) {
                0 if n > 0 => m[i] ^= 1 << rng.below(8),
                1 if n > 0 => m[i] = pick(&mut rng),
                2 => m.insert(i.min(m.len()), pick(&mut rng)),
                3 if n > 0 => {
                    m.remove(i);
                }
                4 => {
                    let b = pick(&mut rng);
                    let k = 1 + rng.below(20) as usize;
                    let at = i.min(m.len());
                    m.splice(at..at, std::iter::repeat_n(b, k));
                }
                5 if n > 0 => {
                    let j = i + rng.below(n - i as u64) as usize;
                    let chunk = m[i..=j].to_vec();
                    let at = rng.below(n + 1) as usize;
                    m.splice(at..at, chunk);
                }
                6 if n > 1 => {
                    let j = rng.below(n) as usize;
                    m.swap(i, j);
                }
                _ => {}
            }
        }
        let json: Option<Value> = serde_json::from_slice(&m).ok();
        // serde_json keeps the last of duplicate keys and so cannot judge inputs that
        // repeat one (seen textually: the seeds never escape keys).
        let repeats_key = ["\"analysis\"", "\"recommendations\"", "\"actions\""]
            .iter()
            .copied()
            .chain(FCU_KEYS.iter().map(|k| &k[..]))
            .any(|k| {
                let k = if k.starts_with('"') {
                    k.to_owned()
                } else {
                    format!("\"{k}\"")
                };
                m.windows(k.len()).filter(|w| *w == k.as_bytes()).count() > 1
            });
        let judge = json.as_ref().filter(|_| !repeats_key);
        // Mask schema.
        match parse_mask_output_with(&m, &limits) {
            Ok(p) => {
                ok += 1;
                assert!(p.sets.iter().all(|&s| (1..=15).contains(&s)));
                assert_eq!(Mask::from_zone_sets(p.sets), Ok(p.mask));
                let again = render_mask_output(p.mask, p.analysis.as_deref());
                assert_eq!(parse_mask_output(&again).as_ref(), Ok(&p));
                // Everything accepted is JSON, with the same meaning.
                let v = json
                    .as_ref()
                    .expect("accepted input that serde_json rejects");
                let want = schema_sets(v, "recommendations", limits.max_analysis_bytes);
                assert_eq!(want, Some((p.sets, p.analysis.clone())));
            }
            Err(e) => {
                rejected += 1;
                check_rejection(&e, &m, judge, "recommendations", &limits);
            }
        }
        // Action schema.
        match parse_action_output_with(&m, &limits) {
            Ok(p) => {
                ok += 1;
                let again = render_action_output(p.joint_action(), p.analysis.as_deref());
                assert_eq!(parse_action_output(&again).as_ref(), Ok(&p));
                let v = json
                    .as_ref()
                    .expect("accepted input that serde_json rejects");
                let want = schema_sets(v, "actions", limits.max_analysis_bytes);
                let sets = p.levels.map(|l| 1u8 << l);
                assert_eq!(want, Some((sets, p.analysis.clone())));
            }
            Err(e) => {
                rejected += 1;
                check_rejection(&e, &m, judge, "actions", &limits);
            }
        }
    }
    println!("mutants: {ok} accepted, {rejected} rejected (two parsers each)");
    // Both outcomes must be well represented, or the mutations test nothing.
    assert!(
        ok > 1000 && rejected > 50_000,
        "ok {ok}, rejected {rejected}"
    );
    assert!(started.elapsed() < Duration::from_secs(60));
}

#[test]
fn parse_fails_fast_on_hostile_input() {
    use ParseError::*;
    const MB: usize = 1 << 20;
    let big = big_limits();
    let fast = |what: &str, f: &dyn Fn() -> ParseError| -> ParseError {
        let t = Instant::now();
        let e = f();
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "{what}: {:?}",
            t.elapsed()
        );
        e
    };
    let opens = "[".repeat(MB);
    // 1 MB of '[': over the default size cap, and rejected at once under a larger one.
    assert!(matches!(
        fast("[ default", &|| err(&opens)),
        TooLong { part: "input", .. }
    ));
    let e = fast("[ big", &|| err_bytes(opens.as_bytes(), &big));
    assert_matches!(
        e,
        UnexpectedChar {
            offset: 0,
            found: '[',
            ..
        }
    );
    let src = format!("{{\"recommendations\": {{\"FCU_1\": {opens}");
    let e = fast("nested lists", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(
        e,
        UnexpectedChar {
            offset: 31,
            found: '[',
            ..
        }
    );
    // Deeply nested objects, as a key's value, as the analysis, as the whole document.
    let src = "{\"a\": ".repeat(MB / 6);
    let e = fast("nested objects", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(e, UnknownKey { offset: 1, .. });
    let src = "{\"analysis\": ".repeat(MB / 13);
    let e = fast("nested analysis", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(
        e,
        UnexpectedChar {
            offset: 13,
            found: '{',
            ..
        }
    );
    let src = "{".repeat(MB);
    let e = fast("braces", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(e, UnexpectedChar { offset: 1, .. });
    // A 1 MB string: stops at the analysis cap; accepted when the cap allows it.
    let text = "x".repeat(MB);
    let src = render_mask_output(Mask::FULL, Some(&text));
    let e = fast("1 MB string", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(
        e,
        TooLong {
            part: "analysis",
            ..
        }
    );
    let huge = ParseLimits {
        max_input_bytes: 4 * MB,
        max_analysis_bytes: 4 * MB,
    };
    let t = Instant::now();
    let p = parse_mask_output_with(src.as_bytes(), &huge).unwrap();
    assert!(t.elapsed() < Duration::from_secs(2));
    assert_eq!(p.analysis.map(|a| a.len()), Some(MB));
    // An unterminated 1 MB string of escapes.
    let src = format!("{{\"analysis\": \"{}", "\\n".repeat(MB / 2));
    let e = fast("escapes", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(
        e,
        TooLong {
            part: "analysis",
            ..
        }
    );
    let e = fast("escapes uncapped", &|| err_bytes(src.as_bytes(), &huge));
    assert_matches!(e, Truncated { .. });
    // 1 MB of whitespace.
    let src = " ".repeat(MB);
    let e = fast("whitespace", &|| err_bytes(src.as_bytes(), &big));
    assert_matches!(e, Truncated { offset, .. } if offset == MB);
    // Numbers with 10,000 digits: no overflow, one pass.
    let digits = "7".repeat(10_000);
    let e = fast("digits", &|| err(&doc_one(1, &format!("[{digits}]"))));
    assert_matches!(
        e,
        LevelOutOfRange {
            level: i64::MAX,
            fcu: 1,
            ..
        }
    );
    let e = fast("neg digits", &|| err(&doc_one(1, &format!("[-{digits}]"))));
    assert_matches!(e, LevelOutOfRange { level, .. } if level == -i64::MAX);
    let zeros = "0".repeat(10_000);
    let e = fast("zeros", &|| err(&doc_one(1, &format!("[{zeros}]"))));
    assert_matches!(e, LevelNotInteger { .. });
    let e = fast("fraction", &|| err(&doc_one(1, &format!("[1.{digits}]"))));
    assert_matches!(e, LevelNotInteger { .. });
    let src = r#"{"actions": {"FCU_1": "#.to_owned() + &digits;
    let e = parse_action_output(&src).unwrap_err();
    assert_matches!(
        e,
        LevelOutOfRange {
            level: i64::MAX,
            ..
        }
    );
    // A lone surrogate.
    let e = err(r#"{"analysis": "\uD800"}"#);
    assert_eq!(e, LoneSurrogate { offset: 14 });
    // Random bytes of every kind.
    let mut rng = Rng::seed_from_u64(99);
    let noise: Vec<u8> = (0..MB).map(|_| rng.below(256) as u8).collect();
    fast("noise", &|| err_bytes(&noise, &big));
}

/// `cargo test -p hvacrl-mask --release parse_timing -- --ignored --nocapture`
#[test]
#[ignore = "timing, run by hand in release mode"]
fn parse_timing() {
    let no_analysis = render_mask_output(parse_mask_output(EXAMPLE).unwrap().mask, None);
    let action = render_action_output(
        JointAction::from_levels([2, 0, 1, 3, 0, 0, 1]).unwrap(),
        Some("Zones 2 and 6 are occupied and warm."),
    );
    let n: u32 = std::env::var("PARSE_TIMING_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    for (name, src, mask) in [
        ("paper example", EXAMPLE, true),
        ("no analysis", no_analysis.as_str(), true),
        ("action", action.as_str(), false),
    ] {
        let t = Instant::now();
        for _ in 0..n {
            let src = std::hint::black_box(src);
            if mask {
                std::hint::black_box(parse_mask_output(src).unwrap());
            } else {
                std::hint::black_box(parse_action_output(src).unwrap());
            }
        }
        let ns = t.elapsed().as_nanos() as f64 / n as f64;
        println!("{name} ({} bytes): {ns:.0} ns per parse", src.len());
    }
    let mask = parse_mask_output(EXAMPLE).unwrap();
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(render_mask_output(
            std::hint::black_box(mask.mask),
            mask.analysis.as_deref(),
        ));
    }
    let ns = t.elapsed().as_nanos() as f64 / n as f64;
    println!("render paper example: {ns:.0} ns");
}
