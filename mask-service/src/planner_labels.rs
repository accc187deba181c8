//! Feasible sets from the planner: what is good, not what the operators did.
//!
//! The kNN labels say which levels the operators applied in similar recorded states; the
//! planner (`[planner_labels] planner`, `mpc-oracle` by default, which on the training
//! days knows what history knows) says which levels are worth applying. The planner
//! drives `starts` episodes of every training day, taking a uniformly random action on a
//! share `explore` of the steps so that the states off its own path (a learner's) are
//! labelled too. At every state it plans from, each level of each FCU gets its **regret**:
//! the plan's reward over the horizon minus the reward of the same plan with that FCU at
//! that level for the first block ([`hvacrl_planner::Mpc::first_block_regrets`]). A level
//! is feasible when its regret is at most `margin`; the planner's own level always is.
//!
//! The file (`planner-labels.jsonl`, written by `hvacrl labels build --from planner`):
//! line 1 a header (format, version, schema fingerprint, the task and reward it was
//! labelled under, the planner and the days), then one state per line (its day, start,
//! step, observation window, the planner's action and the regrets). Regrets rather than
//! sets are stored so that the margin is chosen when the file is read. Reading refuses,
//! naming the line: another format or version, another schema, a level outside 0–3, a
//! regret that is negative or not a number, a window of the wrong length, a day the
//! header does not list, a training day with no state, a held-out day, and a task or
//! reward other than the configuration's.
//!
//! [`PlannerSource`] serves a new state, per FCU, the levels feasible in its `k` nearest
//! labelled states (nearest in the whole state, or in that FCU's own zone: `search`; the
//! kNN source's search, [`crate::knn::KnnIndex::over_sets_weighted`]).

use std::io::{BufRead, Write};
use std::path::Path;
use std::sync::Arc;

use hvacrl_config::{Config, LabelsConfig, MpcController, PlannerLabelsConfig, PlannerSearch};
use hvacrl_planner::{Mpc, MpcSpec};
use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{Mask, MaskSourceKind, Rng, N_LEVELS, N_ZONES};
use hvacrl_sim::control::Controller;
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::SimError;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::knn::{KnnIndex, N_FEATURES};
use crate::source::{newest_step, MaskSource, MaskSourceError};

/// The file's format name (header line).
pub const FORMAT: &str = "hvacrl-planner-labels";
/// The version this build writes and reads.
pub const VERSION: u32 = 1;
/// The file name `labels build --from planner` writes.
pub const FILE_NAME: &str = "planner-labels.jsonl";

/// Why planner labels could not be made or read.
#[derive(Debug, thiserror::Error)]
pub enum PlannerLabelError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A line of a label file is refused.
    #[error("{path}, line {line}: {message}")]
    Line {
        path: String,
        line: usize,
        message: String,
    },
    #[error("labelling with the planner: {0}")]
    Sim(#[from] SimError),
    #[error("{0}")]
    Invalid(String),
}

/// Line 1 of the file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    pub format: String,
    pub version: u32,
    pub schema_fingerprint: u64,
    /// The planner whose plans gave the regrets.
    pub planner: MpcController,
    /// `[task]` and `[reward]` as labelled under (the regrets are in this reward).
    pub task: serde_json::Value,
    pub reward: serde_json::Value,
    /// The days labelled (the training days of the split).
    pub days: Vec<String>,
    pub starts: u32,
    pub explore: f64,
    /// The planner's first block, control steps (the regrets' move).
    pub block_steps: u32,
    pub horizon_steps: u32,
}

/// One labelled state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerState {
    pub date: String,
    /// Which of the day's episodes (0..starts).
    pub start: u32,
    /// Control step within the episode.
    pub step: u32,
    /// The observation window the planner decided from (wire layout, oldest step first).
    pub window: Vec<f32>,
    /// The planner's action, one level per FCU.
    pub action: [u8; N_ZONES],
    /// Per FCU and level, the reward over the horizon the level costs against the plan.
    pub regret: [[f32; N_LEVELS]; N_ZONES],
    /// The episode took a random action at this step instead of the planner's.
    pub explored: bool,
}

impl PlannerState {
    /// Per FCU, the levels whose regret is at most `margin`, and the planner's own.
    pub fn sets(&self, margin: f64) -> [u8; N_ZONES] {
        std::array::from_fn(|z| {
            let mut set = 1u8 << self.action[z].min(3);
            for (l, &r) in self.regret[z].iter().enumerate() {
                if f64::from(r) <= margin {
                    set |= 1 << l;
                }
            }
            set
        })
    }

    /// The feasible sets as a mask.
    pub fn mask(&self, margin: f64) -> Mask {
        Mask::from_zone_sets(self.sets(margin)).unwrap_or(Mask::FULL)
    }

    /// The window as the fixed array.
    pub fn obs(&self) -> ObsWindow {
        let mut o = [0f32; OBS_DIM];
        for (d, s) in o.iter_mut().zip(&self.window) {
            *d = *s;
        }
        o
    }
}

/// A header and its states.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannerLabels {
    pub header: Header,
    pub states: Vec<PlannerState>,
}

fn header_for(cfg: &Config, days: Vec<String>) -> Header {
    let p = &cfg.planner_labels;
    Header {
        format: FORMAT.to_string(),
        version: VERSION,
        schema_fingerprint: hvacrl_schema::schema_fingerprint(),
        planner: p.planner,
        task: serde_json::to_value(&cfg.task).unwrap_or_default(),
        reward: serde_json::to_value(&cfg.reward).unwrap_or_default(),
        days,
        starts: p.starts,
        explore: p.explore,
        block_steps: cfg.mpc.block_steps,
        horizon_steps: cfg.mpc.horizon_steps,
    }
}

/// Label `days` (library indices; the training days) with the planner of
/// `[planner_labels]`, in parallel over (day, start); `done` is called after each episode.
pub fn label_days(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    days: &[usize],
    done: &(dyn Fn() + Sync),
) -> Result<PlannerLabels, PlannerLabelError> {
    let p = &cfg.planner_labels;
    let spec = MpcSpec::of(p.planner, cfg, library)?;
    let jobs: Vec<(usize, u32)> = days
        .iter()
        .flat_map(|&d| (0..p.starts).map(move |s| (d, s)))
        .collect();
    let episodes: Vec<Result<Vec<PlannerState>, PlannerLabelError>> = jobs
        .par_iter()
        .map(|&(day, start)| {
            let r = label_episode(cfg, library, spec.clone(), day, start);
            done();
            r
        })
        .collect();
    let mut states = Vec::new();
    for e in episodes {
        states.extend(e?);
    }
    let names = days
        .iter()
        .map(|&d| library.day(d).date.to_string())
        .collect();
    Ok(PlannerLabels {
        header: header_for(cfg, names),
        states,
    })
}

/// The seed of start `start` of a labelling episode (apart from the evaluation's 0, 1, …).
fn start_seed(start: u32) -> u64 {
    0x706c_6162_0000 + u64::from(start)
}

fn label_episode(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    spec: MpcSpec,
    day: usize,
    start: u32,
) -> Result<Vec<PlannerState>, PlannerLabelError> {
    let seed = start_seed(start);
    let mut env = Env::new(cfg, library.clone())?;
    let mut mpc = Mpc::new(cfg, library, spec);
    let mut obs = env.reset(day, seed)?;
    mpc.reset(seed);
    let mut rng = Rng::derive(seed, 0x6578_706c ^ day as u64);
    let date = library.day(day).date.to_string();
    let mut out = Vec::with_capacity(env.steps_per_episode() as usize);
    for step in 0..env.steps_per_episode() {
        let action = mpc.act(&env, &obs, Mask::FULL);
        if let Some(e) = mpc.take_error() {
            return Err(e.into());
        }
        let regrets = mpc.first_block_regrets()?;
        let explored = rng.uniform() < cfg.planner_labels.explore;
        out.push(PlannerState {
            date: date.clone(),
            start,
            step,
            window: obs.to_vec(),
            action: action.levels(),
            regret: regrets.map(|z| z.map(|r| r as f32)),
            explored,
        });
        let executed = if explored {
            Mask::FULL.sample(&mut rng)
        } else {
            action
        };
        let next = env.step(executed)?;
        obs = next.obs;
        if next.done {
            break;
        }
    }
    Ok(out)
}

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> PlannerLabelError + '_ {
    move |source| PlannerLabelError::Io {
        path: path.display().to_string(),
        source,
    }
}

impl PlannerLabels {
    /// Write the file (header, then a state per line), through a temporary file renamed
    /// into place.
    pub fn write(&self, path: &Path) -> Result<(), PlannerLabelError> {
        let tmp = path.with_extension("jsonl.tmp");
        let f = std::fs::File::create(&tmp).map_err(io_error(&tmp))?;
        let mut w = std::io::BufWriter::new(f);
        let encode = |e: serde_json::Error| {
            PlannerLabelError::Invalid(format!("encoding {}: {e}", path.display()))
        };
        writeln!(
            w,
            "{}",
            serde_json::to_string(&self.header).map_err(encode)?
        )
        .map_err(io_error(&tmp))?;
        for s in &self.states {
            writeln!(w, "{}", serde_json::to_string(s).map_err(encode)?).map_err(io_error(&tmp))?;
        }
        w.flush().map_err(io_error(&tmp))?;
        drop(w);
        std::fs::rename(&tmp, path).map_err(io_error(path))
    }

    /// Read a file, checking every line (see the module's notes); `cfg` gives the task
    /// and reward it must have been labelled under, `training_days` the days it must
    /// cover and `heldout_days` those it must not hold.
    pub fn read(
        path: &Path,
        cfg: &Config,
        training_days: &[String],
        heldout_days: &[String],
    ) -> Result<PlannerLabels, PlannerLabelError> {
        let f = std::fs::File::open(path).map_err(io_error(path))?;
        let bad = |line: usize, message: String| PlannerLabelError::Line {
            path: path.display().to_string(),
            line,
            message,
        };
        let mut lines = std::io::BufReader::new(f).lines();
        let first = match lines.next() {
            Some(l) => l.map_err(io_error(path))?,
            None => {
                return Err(bad(
                    1,
                    "the file is empty: a header line was expected".into(),
                ))
            }
        };
        let header = read_header(&first).map_err(|m| bad(1, m))?;
        let want = header_for(cfg, header.days.clone());
        for (key, ours, theirs) in [
            ("[task]", &want.task, &header.task),
            ("[reward]", &want.reward, &header.reward),
        ] {
            if ours != theirs {
                return Err(bad(
                    1,
                    format!(
                        "labelled under another {key} ({theirs}) than this configuration's ({ours}): the regrets are in that reward; relabel with `hvacrl labels build --from planner` under this configuration"
                    ),
                ));
            }
        }
        if let Some(d) = header.days.iter().find(|d| heldout_days.contains(d)) {
            return Err(bad(
                1,
                format!("lists the held-out day {d}: masks from its plans would leak the evaluation days"),
            ));
        }
        let steps = cfg.episodes.steps_per_episode();
        let mut states = Vec::new();
        for (i, l) in lines.enumerate() {
            let n = i + 2;
            let l = l.map_err(io_error(path))?;
            if l.trim().is_empty() {
                continue;
            }
            let s: PlannerState = serde_json::from_str(&l)
                .map_err(|e| bad(n, format!("not a planner-labelled state: {e}")))?;
            check_state(&s, &header, steps).map_err(|m| bad(n, m))?;
            states.push(s);
        }
        for d in training_days {
            if !states.iter().any(|s| &s.date == d) {
                return Err(bad(
                    1,
                    format!(
                        "no line holds a state of the training day {d} (the header lists {:?}): relabel with `hvacrl labels build --from planner` for this split",
                        header.days
                    ),
                ));
            }
        }
        Ok(PlannerLabels { header, states })
    }
}

fn read_header(line: &str) -> Result<Header, String> {
    let v: serde_json::Value =
        serde_json::from_str(line).map_err(|e| format!("the header is not JSON: {e}"))?;
    let format = v.get("format").and_then(|f| f.as_str()).unwrap_or("");
    if format != FORMAT {
        return Err(format!(
            "the header's format is {format:?}, expected {FORMAT:?} (a file of `hvacrl labels build --from planner`)"
        ));
    }
    let version = v.get("version").and_then(|f| f.as_u64());
    if version != Some(u64::from(VERSION)) {
        return Err(format!(
            "a planner-labels file of version {}; this build reads version {VERSION}: relabel with `hvacrl labels build --from planner`",
            version.map_or("(none)".to_string(), |v| v.to_string())
        ));
    }
    let h: Header = serde_json::from_value(v).map_err(|e| format!("the header: {e}"))?;
    hvacrl_schema::check_fingerprint(h.schema_fingerprint).map_err(|e| e.to_string())?;
    Ok(h)
}

fn check_state(s: &PlannerState, h: &Header, steps: u32) -> Result<(), String> {
    if !h.days.contains(&s.date) {
        return Err(format!(
            "the day {} is not among the header's days {:?}",
            s.date, h.days
        ));
    }
    if s.start >= h.starts {
        return Err(format!(
            "start {} of a file with {} starts a day",
            s.start, h.starts
        ));
    }
    if s.step >= steps {
        return Err(format!("step {} outside the episode's 0..{steps}", s.step));
    }
    if s.window.len() != OBS_DIM {
        return Err(format!(
            "a window of {} values, expected {OBS_DIM}",
            s.window.len()
        ));
    }
    if let Some((z, l)) = s.action.iter().enumerate().find(|(_, &l)| l > 3) {
        return Err(format!("FCU {} has level {l}, outside 0–3", z + 1));
    }
    for (z, row) in s.regret.iter().enumerate() {
        if let Some(r) = row.iter().find(|r| !r.is_finite() || **r < 0.0) {
            return Err(format!(
                "FCU {}'s regrets {row:?} hold {r}: a regret is a reward cost, finite and at least 0",
                z + 1
            ));
        }
    }
    Ok(())
}

/// The search `[planner_labels]` serves with: its k and tau, no stay-put or widening.
pub fn index_config(cfg: &Config) -> LabelsConfig {
    let p = &cfg.planner_labels;
    LabelsConfig {
        k: p.k,
        tau: p.tau,
        stay_put: false,
        dilate_up: 0,
        dilate_down: 0,
        ..cfg.labels.clone()
    }
}

/// The distance weights of `[planner_labels]`: over every zone's features
/// ([`PlannerSearch::State`]), or over zone `zone`'s own only ([`PlannerSearch::Zone`]);
/// the outdoor temperature and the time of day in both.
fn weights(cfg: &PlannerLabelsConfig, zone: Option<usize>) -> [f32; N_FEATURES] {
    let mut w = [0f32; N_FEATURES];
    for z in (0..N_ZONES).filter(|&z| zone.is_none_or(|own| own == z)) {
        w[z] = cfg.weight_zone_temp as f32;
        w[N_ZONES + z] = cfg.weight_occupancy as f32;
        w[2 * N_ZONES + 1 + z] = cfg.weight_prev_level as f32;
    }
    w[2 * N_ZONES] = cfg.weight_outdoor_temp as f32;
    w[3 * N_ZONES + 1] = cfg.weight_time as f32;
    w[3 * N_ZONES + 2] = cfg.weight_time as f32;
    w
}

/// Planner-labelled states for any new state: per FCU, the levels feasible in the
/// labelled states nearest to it (`[planner_labels] search`: nearest in the whole state,
/// one search for all FCUs, or nearest in each FCU's own zone, one search per FCU).
#[derive(Clone, Debug)]
pub struct PlannerSource {
    /// One index for every FCU, or one per FCU over that FCU's features.
    indexes: Vec<KnnIndex>,
}

impl PlannerSource {
    /// The source over `labels`, levels feasible within `[planner_labels] margin`.
    pub fn new(labels: &PlannerLabels, cfg: &Config) -> PlannerSource {
        let p = &cfg.planner_labels;
        let steps: Vec<_> = labels
            .states
            .iter()
            .map(|s| newest_step(&s.obs()))
            .collect();
        let sets: Vec<[u8; N_ZONES]> = labels.states.iter().map(|s| s.sets(p.margin)).collect();
        let search = index_config(cfg);
        let build =
            |zone| KnnIndex::over_sets_weighted(&steps, sets.clone(), weights(p, zone), &search);
        let indexes = match p.search {
            PlannerSearch::State => vec![build(None)],
            PlannerSearch::Zone => (0..N_ZONES).map(|z| build(Some(z))).collect(),
        };
        PlannerSource { indexes }
    }

    fn label(&self, step: &hvacrl_schema::layout::StepFeatures, exclude: Option<usize>) -> Mask {
        if let [one] = self.indexes.as_slice() {
            return one.label(step, exclude).mask;
        }
        let sets: [u8; N_ZONES] =
            std::array::from_fn(|z| self.indexes[z].label(step, exclude).mask.zone_set(z));
        Mask::from_zone_sets(sets).unwrap_or(Mask::FULL)
    }

    /// The mask of every labelled state of `labels` (the states this source was built
    /// on, in order) from its nearest *other* states: what the source answers a state it
    /// has not seen, as the kNN labels of the record are made (leave-one-out). The
    /// fine-tuning dataset's targets.
    pub fn leave_one_out(&self, labels: &PlannerLabels) -> Vec<Mask> {
        labels
            .states
            .par_iter()
            .enumerate()
            .map(|(i, s)| self.label(&newest_step(&s.obs()), Some(i)))
            .collect()
    }
}

impl MaskSource for PlannerSource {
    fn kind(&self) -> MaskSourceKind {
        MaskSourceKind::Planner
    }

    fn mask(&self, obs: &ObsWindow) -> Result<Mask, MaskSourceError> {
        Ok(self.label(&newest_step(obs), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_sim::record::{DataSource, Record};

    /// A short planner (horizon 6, blocks of 3, one sweep), one start a day.
    fn setup() -> (Config, Arc<DayLibrary>) {
        let mut cfg = Config::defaults();
        cfg.mpc.horizon_steps = 6;
        cfg.mpc.block_steps = 3;
        cfg.mpc.sweeps = 1;
        cfg.planner_labels.starts = 1;
        let record = Record::load(&DataSource::Embedded).expect("embedded record");
        let lib = Arc::new(DayLibrary::build(&record, &cfg).expect("days"));
        (cfg, lib)
    }

    fn one_day(cfg: &Config, lib: &Arc<DayLibrary>) -> PlannerLabels {
        label_days(cfg, lib, &lib.train()[..1], &|| {}).expect("labelled")
    }

    fn names(lib: &DayLibrary, days: &[usize]) -> Vec<String> {
        days.iter().map(|&d| lib.day(d).date.to_string()).collect()
    }

    /// Every state's regrets are at least 0 and 0 at the plan's own levels; the sets at a
    /// margin hold the plan's levels and exactly the levels within the margin; a larger
    /// margin never keeps fewer; about `explore` of the steps were random.
    #[test]
    fn regrets_price_each_level_against_the_plan() {
        let (cfg, lib) = setup();
        let labels = one_day(&cfg, &lib);
        let steps = cfg.episodes.steps_per_episode() as usize;
        assert_eq!(labels.states.len(), steps);
        let mut priced = 0;
        for s in &labels.states {
            for z in 0..N_ZONES {
                assert_eq!(s.regret[z][s.action[z] as usize], 0.0, "{s:?}");
                assert!(s.regret[z].iter().all(|r| *r >= 0.0 && r.is_finite()));
                priced += s.regret[z].iter().filter(|r| **r > 0.0).count();
            }
            let (tight, loose) = (s.sets(0.5), s.sets(5.0));
            for z in 0..N_ZONES {
                assert_ne!(tight[z] & (1 << s.action[z]), 0);
                assert_eq!(
                    tight[z] & !loose[z],
                    0,
                    "a larger margin keeps at least as much"
                );
                for l in 0..N_LEVELS {
                    let kept = tight[z] >> l & 1 == 1;
                    assert_eq!(
                        kept,
                        l == s.action[z] as usize || f64::from(s.regret[z][l]) <= 0.5
                    );
                }
            }
        }
        assert!(
            priced > steps,
            "the levels are priced, not all free: {priced}"
        );
        let explored = labels.states.iter().filter(|s| s.explored).count() as f64 / steps as f64;
        assert!((0.08..0.35).contains(&explored), "explored {explored}");
    }

    fn refusal(path: &Path, cfg: &Config, train: &[String], heldout: &[String]) -> String {
        PlannerLabels::read(path, cfg, train, heldout)
            .expect_err("refused")
            .to_string()
    }

    /// The file reads back as written; a level outside 0–3, a negative regret, a training
    /// day without states, a held-out day, another version or format, another reward are
    /// refused, each naming the line.
    #[test]
    fn label_files_round_trip_and_bad_lines_are_refused_by_line() {
        let (cfg, lib) = setup();
        let labels = one_day(&cfg, &lib);
        let dir =
            std::env::temp_dir().join(format!("hvacrl-planner-labels-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(FILE_NAME);
        labels.write(&path).unwrap();
        let train = names(&lib, &lib.train()[..1]);
        let heldout = names(&lib, lib.heldout());
        let back = PlannerLabels::read(&path, &cfg, &train, &heldout).unwrap();
        assert_eq!(back, labels);
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let bad = dir.join("bad.jsonl");
        let write = |edit: &dyn Fn(&mut Vec<String>)| {
            let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
            edit(&mut l);
            std::fs::write(&bad, l.join("\n") + "\n").unwrap();
        };
        let state = |l: &str| -> serde_json::Value { serde_json::from_str(l).unwrap() };
        // A level 5 on line 3.
        write(&|l| {
            let mut v = state(&l[2]);
            v["action"][3] = 5.into();
            l[2] = v.to_string();
        });
        let e = refusal(&bad, &cfg, &train, &heldout);
        assert!(
            e.contains("line 3") && e.contains("FCU 4 has level 5, outside 0–3"),
            "{e}"
        );
        // A negative regret on line 10.
        write(&|l| {
            let mut v = state(&l[9]);
            v["regret"][0][1] = (-1.0).into();
            l[9] = v.to_string();
        });
        let e = refusal(&bad, &cfg, &train, &heldout);
        assert!(e.contains("line 10") && e.contains("at least 0"), "{e}");
        // A training day without a state.
        let more = names(&lib, &lib.train()[..2]);
        let e = refusal(&path, &cfg, &more, &heldout);
        assert!(
            e.contains("line 1") && e.contains(&format!("training day {}", more[1])),
            "{e}"
        );
        // A state of a day the header does not list, on line 2.
        write(&|l| {
            let mut v = state(&l[1]);
            v["date"] = "2021-08-09x".into();
            l[1] = v.to_string();
        });
        let e = refusal(&bad, &cfg, &train, &heldout);
        assert!(e.contains("line 2") && e.contains("2021-08-09x"), "{e}");
        // The header lists a held-out day.
        let e = refusal(&path, &cfg, &train, &train);
        assert!(e.contains("line 1") && e.contains("held-out day"), "{e}");
        // Another version; another format; a schema from another build.
        for (key, value, says) in [
            (
                "version",
                serde_json::json!(2),
                "version 2; this build reads version 1",
            ),
            (
                "format",
                serde_json::json!("hvacrl-labels"),
                "expected \"hvacrl-planner-labels\"",
            ),
            ("schema_fingerprint", serde_json::json!(7), "fingerprint"),
        ] {
            write(&|l| {
                let mut v = state(&l[0]);
                v[key] = value.clone();
                l[0] = v.to_string();
            });
            let e = refusal(&bad, &cfg, &train, &heldout);
            assert!(
                e.contains("line 1") && e.to_lowercase().contains(&says.to_lowercase()),
                "{key}: {e}"
            );
        }
        // Labelled under another reward.
        let mut other = cfg.clone();
        other.reward.lambda_p *= 2.0;
        let e = refusal(&path, &other, &train, &heldout);
        assert!(e.contains("line 1") && e.contains("[reward]"), "{e}");
        // A line that is not a state.
        write(&|l| l[4] = "{\"date\": 3}".into());
        let e = refusal(&bad, &cfg, &train, &heldout);
        assert!(
            e.contains("line 5") && e.contains("not a planner-labelled state"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    /// With k = 1 a labelled state is its own nearest neighbour: the source serves it its
    /// own sets; left out, it gets another state's, always a valid mask; the per-zone
    /// search the same per FCU.
    #[test]
    fn the_source_serves_the_nearest_labelled_sets() {
        let (mut cfg, lib) = setup();
        cfg.planner_labels.k = 1;
        let labels = one_day(&cfg, &lib);
        for search in [PlannerSearch::State, PlannerSearch::Zone] {
            cfg.planner_labels.search = search;
            let src = PlannerSource::new(&labels, &cfg);
            let mut own = 0;
            for s in &labels.states {
                let m = src.mask(&s.obs()).unwrap();
                own += usize::from(m == s.mask(cfg.planner_labels.margin));
            }
            // Repeated states (the same window twice) may tie with an earlier index.
            assert!(own * 10 >= labels.states.len() * 9, "{search:?}: {own}");
            let loo = src.leave_one_out(&labels);
            assert_eq!(loo.len(), labels.states.len());
            assert!(loo.iter().all(|m| m.remaining_share() > 0.0));
        }
    }
}
