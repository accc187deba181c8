//! Rotary position embeddings as a Hugging Face `config.json` describes them, in either
//! layout: transformers 4.x (`rope_theta`, `rope_scaling`) or transformers ≥ 5
//! (`rope_parameters = {"rope_type", "rope_theta", …}`).
//!
//! Supported types: `default`, `linear` (positions divided by `factor`) and `llama3`
//! (Llama 3.1's frequency-dependent scaling: `factor`, `low_freq_factor`,
//! `high_freq_factor`, `original_max_position_embeddings`), each computed as
//! transformers' `modeling_rope_utils` does. Every other type (`dynamic`, `yarn`,
//! `longrope`, …) and every key a type does not read is refused by name: a model that loads
//! must compute what it was trained with.

use serde_json::{Map, Value};

/// The rotary embedding of a model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rope {
    /// `θ^(-2i/d)`.
    Default { theta: f64 },
    /// The default frequencies divided by `factor`.
    Linear { theta: f64, factor: f64 },
    /// Llama 3.1: low frequencies divided by `factor`, high ones kept, a smooth blend in
    /// between (wavelengths between `original / high_freq_factor` and
    /// `original / low_freq_factor`).
    Llama3 {
        theta: f64,
        factor: f64,
        low_freq_factor: f64,
        high_freq_factor: f64,
        original_max_position_embeddings: f64,
    },
}

/// transformers' default `rope_theta`.
pub const DEFAULT_THETA: f64 = 10_000.0;

impl Rope {
    /// Resolve a config's rotary embedding: `rope_theta` is the top-level key (4.x),
    /// `rope_scaling` the 4.x scaling object, `rope_parameters` the 5.x object (which
    /// carries its own `rope_theta`). Both layouts at once must agree. `llama3` without
    /// `original_max_position_embeddings` takes `max_positions`, as transformers does.
    pub fn from_config(
        rope_theta: Option<f64>,
        rope_scaling: Option<&Value>,
        rope_parameters: Option<&Value>,
        max_positions: usize,
    ) -> Result<Rope, String> {
        let object = |v: Option<&Value>, key: &str| -> Result<Option<Map<String, Value>>, String> {
            match v {
                None | Some(Value::Null) => Ok(None),
                Some(Value::Object(m)) => Ok(Some(m.clone())),
                Some(other) => Err(format!("{key} must be an object or null, got {other}")),
            }
        };
        let scaling = object(rope_scaling, "rope_scaling")?;
        let params = object(rope_parameters, "rope_parameters")?;
        let (mut p, source) = match (params, scaling) {
            (Some(p), Some(s)) => {
                let strip = |m: &Map<String, Value>| {
                    let mut m = m.clone();
                    m.remove("rope_theta");
                    normalise_type_key(&mut m);
                    m
                };
                if strip(&p) != strip(&s) {
                    return Err(format!(
                        "rope_parameters {} and rope_scaling {} disagree: give one of them",
                        Value::Object(p),
                        Value::Object(s)
                    ));
                }
                (p, "rope_parameters")
            }
            (Some(p), None) => (p, "rope_parameters"),
            (None, Some(s)) => (s, "rope_scaling"),
            (None, None) => (Map::new(), "rope_parameters"),
        };
        normalise_type_key(&mut p);
        let theta = match (p.remove("rope_theta"), rope_theta) {
            (Some(v), top) => {
                let t = number(&v, &format!("{source}.rope_theta"))?;
                if let Some(top) = top {
                    if top != t {
                        return Err(format!(
                            "rope_theta {top} and {source}.rope_theta {t} disagree: give one of them"
                        ));
                    }
                }
                t
            }
            (None, Some(top)) => top,
            (None, None) => DEFAULT_THETA,
        };
        if !(theta.is_finite() && theta > 1.0) {
            return Err(format!("rope_theta {theta} must be a number > 1"));
        }
        let kind = match p.remove("rope_type") {
            None => "default".to_string(),
            Some(Value::String(s)) => s,
            Some(other) => return Err(format!("{source}.rope_type must be a string, got {other}")),
        };
        if let Some(v) = p.remove("partial_rotary_factor") {
            let key = format!("{source}.partial_rotary_factor");
            check_partial_rotary_factor(number(&v, &key)?, &key)?;
        }
        if kind == "llama3" && !p.contains_key("original_max_position_embeddings") {
            p.insert(
                "original_max_position_embeddings".into(),
                Value::from(max_positions as u64),
            );
        }
        let mut take = |key: &str| -> Result<f64, String> {
            let v = p
                .remove(key)
                .ok_or_else(|| format!("{source}: rope type `{kind}` needs `{key}`"))?;
            number(&v, &format!("{source}.{key}"))
        };
        let rope = match kind.as_str() {
            "default" => Rope::Default { theta },
            "linear" => {
                let factor = take("factor")?;
                if !(factor.is_finite() && factor > 0.0) {
                    return Err(format!("{source}.factor {factor} must be > 0"));
                }
                Rope::Linear { theta, factor }
            }
            "llama3" => {
                let factor = take("factor")?;
                let low = take("low_freq_factor")?;
                let high = take("high_freq_factor")?;
                let original = take("original_max_position_embeddings")?;
                if !(factor > 0.0 && low > 0.0 && high > low && original >= 1.0) {
                    return Err(format!(
                        "{source}: llama3 needs factor > 0, 0 < low_freq_factor < high_freq_factor and original_max_position_embeddings >= 1 (got {factor}, {low}, {high}, {original})"
                    ));
                }
                Rope::Llama3 {
                    theta,
                    factor,
                    low_freq_factor: low,
                    high_freq_factor: high,
                    original_max_position_embeddings: original,
                }
            }
            other => {
                return Err(format!(
                    "{source}: rope type `{other}` is not supported (supported: default, linear, llama3)"
                ))
            }
        };
        if let Some(key) = p.keys().next() {
            return Err(format!(
                "{source}: key `{key}` is not read for rope type `{kind}`; this decoder would compute something else than the checkpoint was trained with"
            ));
        }
        Ok(rope)
    }

    /// The inverse frequencies of a head of width `head_dim` (`head_dim / 2` values).
    pub fn inv_freq(&self, head_dim: usize) -> Vec<f64> {
        let base = |theta: f64| -> Vec<f64> {
            (0..head_dim / 2)
                .map(|i| 1.0 / theta.powf(2.0 * i as f64 / head_dim as f64))
                .collect()
        };
        match *self {
            Rope::Default { theta } => base(theta),
            Rope::Linear { theta, factor } => base(theta).into_iter().map(|f| f / factor).collect(),
            Rope::Llama3 {
                theta,
                factor,
                low_freq_factor,
                high_freq_factor,
                original_max_position_embeddings: old,
            } => {
                let low_wavelen = old / low_freq_factor;
                let high_wavelen = old / high_freq_factor;
                base(theta)
                    .into_iter()
                    .map(|f| {
                        let wavelen = 2.0 * std::f64::consts::PI / f;
                        if wavelen < high_wavelen {
                            f
                        } else if wavelen > low_wavelen {
                            f / factor
                        } else {
                            let smooth = (old / wavelen - low_freq_factor)
                                / (high_freq_factor - low_freq_factor);
                            (1.0 - smooth) * f / factor + smooth * f
                        }
                    })
                    .collect()
            }
        }
    }
}

/// A `partial_rotary_factor` (at `key`: the config's top level or inside the rope
/// object): only 1, the whole head rotated, is computed here.
pub fn check_partial_rotary_factor(f: f64, key: &str) -> Result<(), String> {
    if f == 1.0 {
        Ok(())
    } else {
        Err(format!(
            "{key} {f}: only 1 (the whole head rotated) is supported"
        ))
    }
}

/// transformers 4.x wrote the type as `type` in older configs.
fn normalise_type_key(m: &mut Map<String, Value>) {
    if !m.contains_key("rope_type") {
        if let Some(t) = m.remove("type") {
            m.insert("rope_type".into(), t);
        }
    }
}

fn number(v: &Value, key: &str) -> Result<f64, String> {
    v.as_f64()
        .ok_or_else(|| format!("{key} must be a number, got {v}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn both_layouts_give_the_same_rope() {
        let four = Rope::from_config(
            Some(500_000.0),
            Some(
                &json!({"rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0,
                "high_freq_factor": 4.0, "original_max_position_embeddings": 8192}),
            ),
            None,
            131_072,
        )
        .unwrap();
        let five = Rope::from_config(
            None,
            None,
            Some(
                &json!({"rope_type": "llama3", "rope_theta": 500000.0, "factor": 8.0,
                "low_freq_factor": 1.0, "high_freq_factor": 4.0,
                "original_max_position_embeddings": 8192}),
            ),
            131_072,
        )
        .unwrap();
        assert_eq!(four, five);
        // Without its original context, llama3 takes max_position_embeddings.
        let implied = Rope::from_config(
            Some(500_000.0),
            Some(
                &json!({"rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0,
                "high_freq_factor": 4.0}),
            ),
            None,
            8192,
        )
        .unwrap();
        assert_eq!(implied, four);
        // transformers 5 with only a theta, and the 4.x legacy `type` key.
        assert_eq!(
            Rope::from_config(
                None,
                None,
                Some(&json!({"rope_type": "default", "rope_theta": 1e6})),
                64
            )
            .unwrap(),
            Rope::Default { theta: 1e6 }
        );
        assert_eq!(
            Rope::from_config(
                Some(1e4),
                Some(&json!({"type": "linear", "factor": 2.0})),
                None,
                64
            )
            .unwrap(),
            Rope::Linear {
                theta: 1e4,
                factor: 2.0
            }
        );
        assert_eq!(
            Rope::from_config(None, None, None, 64).unwrap(),
            Rope::Default {
                theta: DEFAULT_THETA
            }
        );
    }

    #[test]
    fn what_it_cannot_compute_is_refused_by_name() {
        let err = |s: Option<Value>, p: Option<Value>, top: Option<f64>| {
            Rope::from_config(top, s.as_ref(), p.as_ref(), 64).unwrap_err()
        };
        assert!(err(
            None,
            Some(json!({"rope_type": "yarn", "factor": 4.0})),
            None
        )
        .contains("`yarn`"));
        assert!(
            err(Some(json!({"type": "dynamic", "factor": 2.0})), None, None).contains("`dynamic`")
        );
        assert!(err(
            None,
            Some(json!({"rope_type": "llama3", "factor": 8.0})),
            None
        )
        .contains("low_freq_factor"));
        assert!(err(
            None,
            Some(json!({"rope_type": "linear", "factor": 2.0, "beta_fast": 32})),
            None
        )
        .contains("`beta_fast`"));
        assert!(err(
            None,
            Some(json!({"rope_type": "default", "rope_theta": 1e4, "partial_rotary_factor": 0.5})),
            None
        )
        .contains("partial_rotary_factor"));
        assert!(err(None, Some(json!({"rope_theta": 5e5})), Some(1e4)).contains("disagree"));
        assert!(err(
            Some(json!({"rope_type": "linear", "factor": 2.0})),
            Some(json!({"rope_type": "linear", "factor": 4.0})),
            None
        )
        .contains("disagree"));
    }

    /// transformers' `_compute_llama3_parameters` on θ = 500,000, d = 128 (Llama 3.1 8B):
    /// the first frequencies are kept, the last divided by 8, the middle band blended.
    #[test]
    fn llama3_scaling_matches_its_definition() {
        let r = Rope::Llama3 {
            theta: 500_000.0,
            factor: 8.0,
            low_freq_factor: 1.0,
            high_freq_factor: 4.0,
            original_max_position_embeddings: 8192.0,
        };
        let scaled = r.inv_freq(128);
        let plain = Rope::Default { theta: 500_000.0 }.inv_freq(128);
        assert_eq!(scaled.len(), 64);
        let mut bands = [0; 3];
        for (s, p) in scaled.iter().zip(&plain) {
            let wavelen = 2.0 * std::f64::consts::PI / p;
            if wavelen < 2048.0 {
                assert_eq!(s, p);
                bands[0] += 1;
            } else if wavelen > 8192.0 {
                assert!((s - p / 8.0).abs() <= 1e-15 * p);
                bands[2] += 1;
            } else {
                assert!(
                    *s < *p && *s > p / 8.0,
                    "blended: {s} between {} and {p}",
                    p / 8.0
                );
                bands[1] += 1;
            }
        }
        assert!(
            bands.iter().all(|&n| n > 0),
            "every band is exercised: {bands:?}"
        );
    }
}
