//! Evaluation results: the plain records that evaluation and training write and that the
//! report ([`crate::report`]) reads.
//!
//! A run directory holds one JSON file per record kind (see [`ReportInputs::load`]):
//!
//! | file | contents |
//! | --- | --- |
//! | `episodes.json` | [`EvalEpisode`]s: one per algorithm, seed and held-out day |
//! | `curves.json` | [`CurvePoint`]s: every training episode's return, for learning curves |
//! | `traces.json` | [`StepTrace`]s: every control step of the evaluated days |
//! | `shares.json` | [`ShareStats`]: remaining action share of each mask source |
//! | `cache.json` | [`CacheRow`]s: the mask service's cache-efficiency measurement |
//! | `notes.json` | free text lines shown at the top of the report |
//! | `front.json` | [`FrontPoint`]s: the tuned rule's front over λ on the held-out days |
//!
//! Shares are fractions in `[0, 1]` of the 4^7 = 16,384 joint fan-level actions; the
//! report shows them in percent.
//!
//! ```no_run
//! use hvacrl_learner::results::ReportInputs;
//! # fn main() -> Result<(), hvacrl_learner::error::ResultsError> {
//! let mut all = ReportInputs::load("runs/seed-1".as_ref())?;
//! all.merge(ReportInputs::load("runs/seed-2".as_ref())?);
//! all.save("runs/merged".as_ref())?;
//! # Ok(()) }
//! ```

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::ResultsError;

/// One evaluated episode (one algorithm, one seed, one held-out day).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalEpisode {
    /// Algorithm name ("masked-dqn", "dqn", "full-random", ...).
    pub algo: String,
    /// Training seed of the evaluated policy.
    pub seed: u64,
    /// The held-out day, `YYYY-MM-DD` (for example "2021-08-12").
    pub day: String,
    /// Mean predicted percentage of dissatisfied over the occupied zone-steps, in %.
    pub mean_ppd: f64,
    /// Mean absolute predicted mean vote over the occupied zone-steps.
    pub mean_abs_pmv: f64,
    /// Total electric energy of the day (fans, pump and plant), kWh.
    pub energy_kwh: f64,
    /// Fan energy of the day, kWh.
    pub fan_kwh: f64,
    /// Pump energy of the day, kWh.
    pub pump_kwh: f64,
    /// Chilled-water plant energy of the day, kWh.
    pub plant_kwh: f64,
    /// Total reward of the episode.
    pub reward: f64,
    /// Mean over the steps of the allowed share of the 16,384 joint actions (1.0 unmasked).
    pub mean_mask_share: f64,
    /// The cross-validation fold (`hvacrl train --folds K`; 0 for the configured split).
    /// A (fold, seed) pair is one unit of the report's mean ± std.
    #[serde(default)]
    pub fold: u32,
    /// The evaluation seed: the start (initial-temperature noise) of the day, the same for
    /// every controller, so rows with equal (day, eval_seed) are paired.
    #[serde(default)]
    pub eval_seed: u64,
    /// Mean over the steps of the share the mask source leaves in the states this
    /// controller visits (also for controllers that act unmasked).
    #[serde(default = "one")]
    pub source_mask_share: f64,
    /// The value-based policy's Q(s₀, a₀) in reward units (`None` for other controllers).
    #[serde(default)]
    pub q0: Option<f64>,
    /// The discounted return from the first state, Σ γᵏ rₖ with the DQN's γ.
    #[serde(default)]
    pub discounted_return: f64,
    /// Mean wall time the controller took to choose an action, ms (one evaluation thread
    /// per core; `None` in results written before it was measured).
    #[serde(default)]
    pub decision_ms: Option<f64>,
    /// Share of the steps whose action lies inside the mask source's mask of the state
    /// (for `mpc-oracle`: the source's coverage of the ceiling's actions; `None` in
    /// results written before it was measured).
    #[serde(default)]
    pub in_source_mask: Option<f64>,
}

fn one() -> f64 {
    1.0
}

/// One training-episode return, for learning curves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Algorithm name.
    pub algo: String,
    /// Training seed.
    pub seed: u64,
    /// Environment steps done when the episode ended.
    pub env_step: u64,
    /// Total reward of the training episode.
    pub episode_reward: f64,
    /// The cross-validation fold (`hvacrl train --folds K`; 0 for the configured split).
    #[serde(default)]
    pub fold: u32,
    /// `episode_reward` minus the reference controller's (the tuned rule's) reward on the
    /// same start: what the curves are read against, since the raw reward is dominated by
    /// which day was drawn. None where no reference ran (pipeline workers, PPO/A2C).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_reference: Option<f64>,
    /// A periodic greedy evaluation on the held-out days (`episode_reward` is its mean
    /// daily reward) instead of a training episode.
    #[serde(default)]
    pub greedy_eval: bool,
}

/// One control step of an evaluated day (for the time-series figures).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepTrace {
    /// Algorithm name.
    pub algo: String,
    /// Training seed.
    pub seed: u64,
    /// The evaluated day, `YYYY-MM-DD`.
    pub day: String,
    /// Index of the control step within the day (0-based).
    pub step: u32,
    /// Minute of the day at the end of the step.
    pub minute: u32,
    /// Reward of the step.
    pub reward: f64,
    /// Mean PPD over the zones at the end of the step, %.
    pub ppd: f64,
    /// Total electric power during the step, kW.
    pub total_kw: f64,
    /// Allowed share of the 16,384 joint actions at this step (1.0 unmasked).
    pub mask_share: f64,
    /// Air temperature of each zone at the end of the step, °C.
    pub zone_temps_c: [f64; 7],
    /// Occupancy of each zone during the step.
    pub occupancy: [f64; 7],
    /// Fan level (0 off, 1 low, 2 medium, 3 high) of each zone's FCU during the step.
    pub levels: [u8; 7],
}

/// Statistics of a mask source's remaining action share over a set of states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShareStats {
    /// Mask source ("knn", "llm", ...).
    pub source: String,
    /// Number of states the statistics are over.
    pub states: u64,
    /// Largest remaining share, fraction of 16,384.
    pub max: f64,
    /// Smallest remaining share, fraction of 16,384.
    pub min: f64,
    /// Mean remaining share, fraction of 16,384.
    pub mean: f64,
}

/// One row of the cache-efficiency table (filled by the mask-service measurement; may be
/// absent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheRow {
    /// "no cache" or "cache".
    pub mode: String,
    /// Control steps measured.
    pub steps: u32,
    /// Total wall time, s.
    pub total_s: f64,
    /// Mean wall time per step, s.
    pub mean_step_s: f64,
    /// Longest step, s.
    pub max_step_s: f64,
    /// Shortest step, s.
    pub min_step_s: f64,
    /// Total reward of the measured episode.
    pub episode_reward: f64,
}

/// Everything a report is made from.
///
/// Algorithm names are opaque strings; the report recognises the producer's names
/// ("masked-dqn", "dqn", "ppo", "a2c", "masked-ppo", "masked-a2c", "llm", "full-random",
/// "masked-random", "record", "rule") for its claims table and its ordering.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReportInputs {
    /// Evaluated episodes.
    pub episodes: Vec<EvalEpisode>,
    /// Training-episode returns.
    pub curves: Vec<CurvePoint>,
    /// Per-step traces of evaluated days.
    pub traces: Vec<StepTrace>,
    /// Remaining action share of each mask source.
    pub shares: Vec<ShareStats>,
    /// Cache-efficiency rows.
    pub cache: Vec<CacheRow>,
    /// Free text lines shown at the top of the report (mask source, schedule, ...).
    pub notes: Vec<String>,
    /// The tuned rule's front: the best thermostat at each swept λ, evaluated on the
    /// held-out days (for the Pareto figure).
    #[serde(default)]
    pub front: Vec<FrontPoint>,
}

/// One point of the tuned rule's front: the thermostat that is best at `lambda_p` on the
/// training days, evaluated on the held-out days with the evaluation starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrontPoint {
    /// The energy weight it is best at (the task's λ times a factor).
    pub lambda_p: f64,
    /// Its parameters, as text.
    pub thermostat: String,
    /// Fold (0 without `--folds`).
    pub fold: u32,
    /// Mean PPD over the held-out episodes, %.
    pub mean_ppd: f64,
    /// Mean HVAC energy per held-out day, kWh.
    pub energy_kwh: f64,
}

/// File names of the record kinds inside a run directory.
pub mod files {
    /// [`super::EvalEpisode`]s.
    pub const EPISODES: &str = "episodes.json";
    /// [`super::CurvePoint`]s.
    pub const CURVES: &str = "curves.json";
    /// [`super::StepTrace`]s.
    pub const TRACES: &str = "traces.json";
    /// [`super::ShareStats`].
    pub const SHARES: &str = "shares.json";
    /// [`super::CacheRow`]s.
    pub const CACHE: &str = "cache.json";
    /// Note lines.
    pub const NOTES: &str = "notes.json";
    /// [`super::FrontPoint`]s.
    pub const FRONT: &str = "front.json";
}

impl ReportInputs {
    /// Reads the JSON files of a run directory (see the [module docs](self)).
    ///
    /// A missing file (or a missing directory) gives an empty vector; a file that cannot
    /// be read or does not parse is an error naming the file and serde's message.
    pub fn load(dir: &Path) -> Result<ReportInputs, ResultsError> {
        Ok(ReportInputs {
            episodes: read_vec(&dir.join(files::EPISODES))?,
            curves: read_vec(&dir.join(files::CURVES))?,
            traces: read_vec(&dir.join(files::TRACES))?,
            shares: read_vec(&dir.join(files::SHARES))?,
            cache: read_vec(&dir.join(files::CACHE))?,
            notes: read_vec(&dir.join(files::NOTES))?,
            front: read_vec(&dir.join(files::FRONT))?,
        })
    }

    /// Writes all seven JSON files into `dir` (created if needed), empty vectors included,
    /// so that a later [`load`](Self::load) gives back exactly these inputs.
    ///
    /// The large files (curves, traces) are compact; the others are pretty-printed.
    pub fn save(&self, dir: &Path) -> Result<(), ResultsError> {
        fs::create_dir_all(dir).map_err(|source| ResultsError::CreateDir {
            path: dir.to_path_buf(),
            source,
        })?;
        write_json(&dir.join(files::EPISODES), &self.episodes, true)?;
        write_json(&dir.join(files::CURVES), &self.curves, false)?;
        write_json(&dir.join(files::TRACES), &self.traces, false)?;
        write_json(&dir.join(files::SHARES), &self.shares, true)?;
        write_json(&dir.join(files::CACHE), &self.cache, true)?;
        write_json(&dir.join(files::NOTES), &self.notes, true)?;
        write_json(&dir.join(files::FRONT), &self.front, true)?;
        Ok(())
    }

    /// Appends `other`'s records to these (for example the runs of several seeds).
    ///
    /// Records are kept as they are, duplicates included; a note line already present is
    /// not repeated.
    pub fn merge(&mut self, other: ReportInputs) {
        self.episodes.extend(other.episodes);
        self.curves.extend(other.curves);
        self.traces.extend(other.traces);
        self.shares.extend(other.shares);
        self.cache.extend(other.cache);
        self.front.extend(other.front);
        for note in other.notes {
            if !self.notes.contains(&note) {
                self.notes.push(note);
            }
        }
    }

    /// True when there is no record of any kind (notes aside).
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
            && self.curves.is_empty()
            && self.traces.is_empty()
            && self.shares.is_empty()
            && self.cache.is_empty()
            && self.front.is_empty()
    }
}

/// A JSON array file as a vector; a missing file is an empty vector.
fn read_vec<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, ResultsError> {
    let bytes = match fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(ResultsError::Read {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    serde_json::from_slice(&bytes).map_err(|e| ResultsError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes `value` as JSON to `path`.
fn write_json<T: Serialize>(path: &Path, value: &T, pretty: bool) -> Result<(), ResultsError> {
    let write_err = |source| ResultsError::Write {
        path: path.to_path_buf(),
        source,
    };
    let file = fs::File::create(path).map_err(write_err)?;
    let mut w = BufWriter::new(file);
    let encoded = if pretty {
        serde_json::to_writer_pretty(&mut w, value)
    } else {
        serde_json::to_writer(&mut w, value)
    };
    encoded.map_err(|e| ResultsError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    w.write_all(b"\n").map_err(write_err)?;
    w.flush().map_err(write_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("hvacrl-results-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        dir
    }

    fn sample() -> ReportInputs {
        ReportInputs {
            episodes: vec![EvalEpisode {
                algo: "dqn".into(),
                seed: 3,
                day: "2021-08-12".into(),
                mean_ppd: 12.5,
                mean_abs_pmv: 0.61,
                energy_kwh: 80.25,
                fan_kwh: 5.0,
                pump_kwh: 10.0,
                plant_kwh: 65.25,
                reward: -41.125,
                mean_mask_share: 1.0,
                fold: 1,
                eval_seed: 2,
                source_mask_share: 0.125,
                q0: Some(-40.5),
                discounted_return: -39.0,
                decision_ms: Some(0.25),
                in_source_mask: None,
            }],
            curves: vec![CurvePoint {
                algo: "dqn".into(),
                seed: 3,
                env_step: 120,
                episode_reward: -50.0,
                fold: 0,
                vs_reference: None,
                greedy_eval: false,
            }],
            traces: vec![StepTrace {
                algo: "dqn".into(),
                seed: 3,
                day: "2021-08-12".into(),
                step: 0,
                minute: 545,
                reward: -0.5,
                ppd: 9.0,
                total_kw: 12.0,
                mask_share: 1.0,
                zone_temps_c: [25.0, 25.5, 26.0, 26.5, 27.0, 27.5, 28.0],
                occupancy: [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
                levels: [0, 1, 2, 3, 0, 1, 2],
            }],
            shares: vec![ShareStats {
                source: "knn".into(),
                states: 1000,
                max: 0.4219,
                min: 0.0527,
                mean: 0.1844,
            }],
            cache: vec![CacheRow {
                mode: "cache".into(),
                steps: 120,
                total_s: 1.5,
                mean_step_s: 0.0125,
                max_step_s: 0.5,
                min_step_s: 0.001,
                episode_reward: -40.0,
            }],
            notes: vec!["mask source: knn".into()],
            front: vec![FrontPoint {
                lambda_p: 4.0,
                thermostat: "setpoint 26.5 °C".into(),
                fold: 0,
                mean_ppd: 9.5,
                energy_kwh: 50.25,
            }],
        }
    }

    #[test]
    fn save_load_round_trip() {
        let dir = scratch("roundtrip");
        let inputs = sample();
        inputs.save(&dir).expect("save");
        let back = ReportInputs::load(&dir).expect("load");
        assert_eq!(back, inputs);
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn missing_files_are_empty() {
        let dir = scratch("missing");
        let back = ReportInputs::load(&dir).expect("a missing directory loads as empty");
        assert!(back.is_empty() && back.notes.is_empty());
    }

    #[test]
    fn malformed_file_names_the_file() {
        let dir = scratch("malformed");
        sample().save(&dir).expect("save");
        fs::write(
            dir.join(files::SHARES),
            "[{\"source\": \"knn\", \"states\": }]",
        )
        .expect("write");
        let err = ReportInputs::load(&dir).expect_err("a malformed file is an error");
        let msg = err.to_string();
        assert!(matches!(err, ResultsError::Parse { .. }), "{msg}");
        assert!(msg.contains("shares.json"), "{msg}");
        assert!(msg.contains("line 1"), "serde's message is kept: {msg}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn merge_appends_and_keeps_notes_unique() {
        let mut a = sample();
        let mut b = sample();
        b.notes.push("schedule: 09:00-19:00".into());
        b.episodes[0].seed = 4;
        a.merge(b);
        assert_eq!(a.episodes.len(), 2);
        assert_eq!(a.traces.len(), 2);
        assert_eq!(a.notes, vec!["mask source: knn", "schedule: 09:00-19:00"]);
    }
}
