//! Prompts (the paper's prompt design): a system instruction, domain knowledge, the last
//! five steps serialised compactly, and the strict output schema. Targets for fine-tuning
//! are the kNN sets with a rule-based analysis.

use std::fmt::Write;

use hvacrl_schema::layout::{self, ObsWindow, STEP_DIM, WINDOW};
use hvacrl_schema::{Mask, N_ZONES};

/// The system instruction: role and objective.
pub const SYSTEM_INSTRUCTION: &str = "You are a building-management assistant for a 7-zone office cooled by fan coil units (FCU_1..FCU_7). \
Balance occupant comfort (PMV near 0, low PPD) against HVAC energy. \
For each FCU, recommend the set of fan levels worth considering next (0 = off, 1 = low, 2 = mid, 3 = high); \
a learning controller will choose one level per FCU inside your sets.";

/// Domain knowledge the paper puts in every prompt.
pub const DOMAIN_KNOWLEDGE: &str = "Domain knowledge: a higher fan level means stronger cooling and more fan power, and every running FCU keeps the pump and the chiller working. \
Zones 1-4 are thermally independent; zones 5, 6 and 7 are thermally coupled, so cooling one also cools its neighbours. \
Occupancy drives demand: occupants add heat and only occupied zones need comfort; empty zones can usually stay off.\n\
The state gives the last five 5-minute steps, oldest first, one per line: time, outdoor temperature (C) | zone 1-7 air temperatures (C, ? = no reading) | zone 1-7 occupants | the fan level each FCU ran in the step before.";

/// The output schema, stated to the model.
pub const OUTPUT_SCHEMA: &str = "Answer with JSON only, exactly: {\"analysis\": \"<one or two sentences>\", \"recommendations\": {\"FCU_1\": [levels], \"FCU_2\": [levels], \"FCU_3\": [levels], \"FCU_4\": [levels], \"FCU_5\": [levels], \"FCU_6\": [levels], \"FCU_7\": [levels]}} with levels ascending integers from 0 to 3, at least one per FCU.";

/// The constant prompt prefix (instruction, knowledge, schema): the part a model can
/// cache once.
pub fn instruction() -> String {
    format!("{SYSTEM_INSTRUCTION}\n{DOMAIN_KNOWLEDGE}\n{OUTPUT_SCHEMA}")
}

/// The system instruction of the direct-control baseline (one level per FCU).
pub const DIRECT_SYSTEM_INSTRUCTION: &str = "You are a building-management assistant for a 7-zone office cooled by fan coil units (FCU_1..FCU_7). \
Balance occupant comfort (PMV near 0, low PPD) against HVAC energy. \
For each FCU, choose the fan level to run next (0 = off, 1 = low, 2 = mid, 3 = high).";

/// The direct-control output schema.
pub const DIRECT_OUTPUT_SCHEMA: &str = "Answer with JSON only, exactly: {\"analysis\": \"<one or two sentences>\", \"actions\": {\"FCU_1\": level, \"FCU_2\": level, \"FCU_3\": level, \"FCU_4\": level, \"FCU_5\": level, \"FCU_6\": level, \"FCU_7\": level}} with each level an integer from 0 to 3.";

/// [`instruction`] for the direct-control baseline.
pub fn direct_instruction() -> String {
    format!("{DIRECT_SYSTEM_INSTRUCTION}\n{DOMAIN_KNOWLEDGE}\n{DIRECT_OUTPUT_SCHEMA}")
}

fn fmt_temp(v: f32) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "?".to_string()
    }
}

/// `hh:mm` of the time features (sine, cosine of the day fraction).
fn clock(sin: f32, cos: f32) -> String {
    let frac = (sin as f64)
        .atan2(cos as f64)
        .rem_euclid(std::f64::consts::TAU)
        / std::f64::consts::TAU;
    let minute = (frac * 1440.0).round() as u32 % 1440;
    format!("{:02}:{:02}", minute / 60, minute % 60)
}

/// The state window, one compact line per step, oldest first (the format is explained once,
/// in the cached [`DOMAIN_KNOWLEDGE`]):
/// `09:25 31.2|27.1,26.8,…|0,1,…|0200100` (zone °C, occupants, the seven levels that ran
/// during the previous step as one digit each).
pub fn serialize_window(obs: &ObsWindow) -> String {
    serialize_recent(obs, WINDOW)
}

/// The newest `steps` steps of the window (1..=5), in [`serialize_window`]'s format, oldest
/// first.
pub fn serialize_recent(obs: &ObsWindow, steps: usize) -> String {
    let steps = steps.clamp(1, WINDOW);
    let mut s = String::with_capacity(steps * 80);
    for k in WINDOW - steps..WINDOW {
        let step = &obs[k * STEP_DIM..(k + 1) * STEP_DIM];
        let _ = write!(
            s,
            "{} {}|",
            clock(step[layout::TIME.offset], step[layout::TIME.offset + 1]),
            fmt_temp(step[layout::OUTDOOR_TEMP.offset])
        );
        for z in 0..N_ZONES {
            if z > 0 {
                s.push(',');
            }
            s.push_str(&fmt_temp(step[layout::ZONE_TEMP.offset + z]));
        }
        s.push('|');
        for z in 0..N_ZONES {
            if z > 0 {
                s.push(',');
            }
            let _ = write!(s, "{}", step[layout::OCCUPANCY.offset + z].round() as i64);
        }
        s.push('|');
        for z in 0..N_ZONES {
            let level = step[layout::PREV_LEVELS.offset + z].round().clamp(0.0, 3.0) as u8;
            s.push(char::from(b'0' + level));
        }
        s.push('\n');
    }
    s
}

/// The rule-based analysis for a window and its mask: who is in, the warmest occupied
/// zone, the outdoor trend, and how much of the action space the mask keeps.
pub fn analysis(obs: &ObsWindow, mask: Mask) -> String {
    let newest = layout::newest(obs);
    let oldest = &obs[..STEP_DIM];
    let occupied: Vec<usize> = (0..N_ZONES)
        .filter(|&z| newest[layout::OCCUPANCY.offset + z] >= 0.5)
        .collect();
    let mut s = String::new();
    if occupied.is_empty() {
        s.push_str("All zones are empty");
    } else {
        let names: Vec<String> = occupied.iter().map(|z| format!("{}", z + 1)).collect();
        let _ = write!(s, "Occupied zones: {}", names.join(", "));
        let warmest = occupied
            .iter()
            .copied()
            .filter(|&z| newest[layout::ZONE_TEMP.offset + z].is_finite())
            .max_by(|&a, &b| {
                newest[layout::ZONE_TEMP.offset + a]
                    .total_cmp(&newest[layout::ZONE_TEMP.offset + b])
            });
        if let Some(z) = warmest {
            let _ = write!(
                s,
                "; warmest occupied is zone {} at {:.1} C",
                z + 1,
                newest[layout::ZONE_TEMP.offset + z]
            );
        }
    }
    let out_now = newest[layout::OUTDOOR_TEMP.offset];
    let out_then = oldest[layout::OUTDOOR_TEMP.offset];
    let trend = if out_now > out_then + 0.3 {
        "rising"
    } else if out_now < out_then - 0.3 {
        "falling"
    } else {
        "steady"
    };
    let _ = write!(
        s,
        ". Outdoor {out_now:.1} C, {trend}. The sets keep {:.1}% of the 16384 joint actions.",
        100.0 * mask.remaining_share()
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_serialisation_is_compact_and_complete() {
        let mut step = [0f32; STEP_DIM];
        for z in 0..N_ZONES {
            step[layout::ZONE_TEMP.offset + z] = 26.0 + z as f32 * 0.1;
            step[layout::OCCUPANCY.offset + z] = z as f32 % 3.0;
            step[layout::PREV_LEVELS.offset + z] = (z % 4) as f32;
        }
        step[layout::ZONE_TEMP.offset + 6] = f32::NAN;
        step[layout::OUTDOOR_TEMP.offset] = 31.25;
        let phase = (9.0 * 60.0 + 25.0) / 1440.0 * std::f32::consts::TAU;
        step[layout::TIME.offset] = phase.sin();
        step[layout::TIME.offset + 1] = phase.cos();
        let w = layout::window_of(&step);
        let text = serialize_window(&w);
        let first = text.lines().next().unwrap();
        assert_eq!(
            first,
            "09:25 31.2|26.0,26.1,26.2,26.3,26.4,26.5,?|0,1,2,0,1,2,0|0123012"
        );
        assert_eq!(text.lines().count(), 5);
        assert!(text.len() < 400, "compact: {} bytes", text.len());
        let a = analysis(&w, Mask::FULL);
        assert!(
            a.contains("Occupied zones: 2, 3, 5, 6") && a.contains("100.0%"),
            "{a}"
        );
    }
}
