//! The one configuration file of hvacrl (`hvacrl.toml`), shared by every component.
//!
//! The defaults live in one commented file, `config/defaults.toml`, embedded in the binary:
//! each value there names its source (the paper, the building record, the paper's code).
//! A user's file overrides any subset of keys; it is merged over the defaults, then
//! deserialised strictly (unknown keys and wrong types are errors naming the key) and
//! validated (out-of-range values are errors naming the key, the value and what is allowed).
//!
//! ```
//! let cfg = hvacrl_config::Config::from_toml_str("[dqn]\ngamma = 0.95\n").unwrap();
//! assert_eq!(cfg.dqn.gamma, 0.95);
//! assert_eq!(cfg.dqn.batch_size, 64); // untouched keys keep their defaults
//! let err = hvacrl_config::Config::from_toml_str("[dqn]\ngamma = 1.5\n").unwrap_err();
//! assert!(err.to_string().contains("dqn.gamma"));
//! ```

mod sections;
mod validate;

use std::path::{Path, PathBuf};

pub use sections::*;

/// The commented default configuration, as shipped: nameplate and paper values.
pub const DEFAULTS_TOML: &str = include_str!("../defaults.toml");

/// The zone parameters fitted to the shipped record by `hvacrl calibrate`, layered over
/// [`DEFAULTS_TOML`] to form the default configuration.
pub const CALIBRATED_TOML: &str = include_str!("../calibrated.toml");

/// The task presets (`[task] preset`, `--task-preset`): name, TOML overrides.
pub const TASK_PRESETS: [(&str, &str); 2] = [
    ("hvac", include_str!("../tasks/hvac.toml")),
    ("paper", include_str!("../tasks/paper.toml")),
];

/// The overrides of task preset `name` ("none": no overrides); `None` for an unknown name.
pub fn task_preset(name: &str) -> Option<&'static str> {
    if name == "none" {
        return Some("");
    }
    TASK_PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
}

/// One layer of configuration text and where it came from (for error messages).
#[derive(Clone, Debug)]
pub struct Layer {
    /// File name or description.
    pub origin: String,
    /// TOML text (a subset of keys).
    pub text: String,
}

impl Layer {
    /// A layer from text.
    pub fn new(origin: impl Into<String>, text: impl Into<String>) -> Layer {
        Layer {
            origin: origin.into(),
            text: text.into(),
        }
    }

    /// A layer read from a file.
    pub fn from_file(path: &Path) -> Result<Layer, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Layer::new(path.display().to_string(), text))
    }
}

/// Why a configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The text is not valid TOML.
    #[error("{origin} is not valid TOML: {message}")]
    Syntax { origin: String, message: String },
    /// A key is unknown or has the wrong type.
    #[error("{origin}: key `{key}`: {message}")]
    Invalid {
        origin: String,
        key: String,
        message: String,
    },
    /// A value is out of its allowed range.
    #[error("{origin}: key `{key}` = {value} is out of range: expected {allowed}")]
    OutOfRange {
        origin: String,
        key: String,
        value: String,
        allowed: String,
    },
}

impl Config {
    /// The built-in defaults: nameplate values with the shipped calibration.
    pub fn defaults() -> Config {
        // The embedded files are checked by a unit test; failing here is a build defect.
        Config::from_toml_str("")
            .unwrap_or_else(|e| panic!("embedded configuration is invalid: {e}"))
    }

    /// The nameplate configuration without any fitted parameters (calibration starts here).
    pub fn nameplate() -> Config {
        Config::from_layers(false, &[])
            .unwrap_or_else(|e| panic!("embedded defaults.toml is invalid: {e}"))
    }

    /// The layers a command line (or the Python package) gives, in order: the config file,
    /// then the task preset (`--task-preset`), which wins over the file.
    pub fn user_layers(file: Option<&Path>, task: Option<&str>) -> Result<Vec<Layer>, ConfigError> {
        let mut out: Vec<Layer> = file
            .map(Layer::from_file)
            .transpose()?
            .into_iter()
            .collect();
        if let Some(t) = task {
            let value = toml::Value::String(t.to_string());
            out.push(Layer::new(
                "--task-preset",
                format!("[task]\npreset = {value}\n"),
            ));
        }
        Ok(out)
    }

    /// The effective configuration of a command: the defaults, the shipped calibration, a
    /// fit saved by `hvacrl calibrate` under `[data] output_dir` (when that file exists),
    /// then `user` (see [`Config::user_layers`]). Also returns the fit file when one was used.
    pub fn effective(user: &[Layer]) -> Result<(Config, Option<PathBuf>), ConfigError> {
        // Where would a saved fit be? Resolve with the user's settings first.
        let probe = Config::from_layers(true, user)?;
        let fitted = probe.fitted_path();
        let fit = fitted.exists().then_some(fitted);
        let mut layers = Vec::with_capacity(user.len() + 1);
        if let Some(f) = &fit {
            layers.push(Layer::from_file(f)?);
        }
        layers.extend_from_slice(user);
        Ok((Config::from_layers(true, &layers)?, fit))
    }

    /// Where `hvacrl calibrate` saves its fit: `[calibration] fitted_file` under
    /// `[data] output_dir`.
    pub fn fitted_path(&self) -> PathBuf {
        Path::new(&self.data.output_dir).join(&self.calibration.fitted_file)
    }

    /// Overrides in TOML text merged over the defaults.
    pub fn from_toml_str(text: &str) -> Result<Config, ConfigError> {
        Self::from_layers(true, &[Layer::new("config", text)])
    }

    /// Load a file of overrides.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        Self::from_layers(true, &[Layer::from_file(path)?])
    }

    /// Load `path` if given, else the defaults.
    pub fn load_or_default(path: Option<&Path>) -> Result<Config, ConfigError> {
        match path {
            Some(p) => Self::load(p),
            None => Ok(Self::defaults()),
        }
    }

    /// The defaults (with the shipped calibration when `calibrated`), then each layer in
    /// order, later layers overriding earlier ones. Errors name the last layer that sets
    /// the offending key.
    ///
    /// The task preset that the merged layers name (`[task] preset`) goes in right after
    /// the defaults and the calibration: a user's file and later layers override it.
    pub fn from_layers(calibrated: bool, layers: &[Layer]) -> Result<Config, ConfigError> {
        let mut all = Vec::with_capacity(layers.len() + 2);
        if calibrated {
            all.push(Layer::new("embedded calibrated.toml", CALIBRATED_TOML));
        }
        let preset = Self::preset_named(&all, layers)?;
        if let Some((name, text)) = preset {
            all.push(Layer::new(format!("task preset {name:?}"), text));
        }
        all.extend_from_slice(layers);
        let mut base = parse_table(DEFAULTS_TOML, "embedded defaults.toml")?;
        let mut tables = Vec::with_capacity(all.len());
        for layer in &all {
            let t = parse_table(&layer.text, &layer.origin)?;
            merge(&mut base, t.clone());
            tables.push(t);
        }
        // Blame the last layer that sets the offending key (the defaults if none does).
        let origin_of = |key: &str| -> String {
            all.iter()
                .zip(&tables)
                .rev()
                .find(|(_, t)| has_key(t, key))
                .map_or("embedded defaults.toml".to_string(), |(l, _)| {
                    l.origin.clone()
                })
        };
        Self::finish(base, origin_of)
    }

    /// The preset the layers name, with its overrides.
    fn preset_named(
        first: &[Layer],
        layers: &[Layer],
    ) -> Result<Option<(String, &'static str)>, ConfigError> {
        let mut base = parse_table(DEFAULTS_TOML, "embedded defaults.toml")?;
        let mut origin = "embedded defaults.toml".to_string();
        for layer in first.iter().chain(layers) {
            let t = parse_table(&layer.text, &layer.origin)?;
            if has_key(&t, "task.preset") {
                origin = layer.origin.clone();
            }
            merge(&mut base, t);
        }
        let Some(value) = base.get("task").and_then(|t| t.get("preset")) else {
            return Ok(None);
        };
        let Some(name) = value.as_str() else {
            return Err(ConfigError::Invalid {
                origin,
                key: "task.preset".into(),
                message: format!("expected a string, got {value}"),
            });
        };
        match task_preset(name) {
            Some(text) => Ok(Some((name.to_string(), text))),
            None => Err(ConfigError::OutOfRange {
                origin,
                key: "task.preset".into(),
                value: format!("{name:?}"),
                allowed: format!(
                    "one of {}, \"none\"",
                    TASK_PRESETS
                        .iter()
                        .map(|(n, _)| format!("{n:?}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }),
        }
    }

    fn finish(
        base: toml::Table,
        origin_of: impl Fn(&str) -> String,
    ) -> Result<Config, ConfigError> {
        let cfg: Config = serde_path_to_error::deserialize(toml::Value::Table(base)).map_err(
            |e: serde_path_to_error::Error<toml::de::Error>| {
                let key = e.path().to_string();
                ConfigError::Invalid {
                    origin: origin_of(&key),
                    key,
                    message: e.inner().message().to_string(),
                }
            },
        )?;
        cfg.validate().map_err(|v| ConfigError::OutOfRange {
            origin: origin_of(&v.key),
            key: v.key,
            value: v.value,
            allowed: v.allowed,
        })?;
        Ok(cfg)
    }

    /// The effective configuration as TOML.
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot render config: {e}\n"))
    }
}

/// Does `table` set `key` (a dotted path such as `zones.beta[6]`; the index is ignored)?
fn has_key(table: &toml::Table, key: &str) -> bool {
    let mut t = table;
    let parts: Vec<&str> = key
        .split('.')
        .map(|p| p.split('[').next().unwrap_or(p))
        .collect();
    for (i, part) in parts.iter().enumerate() {
        match t.get(*part) {
            Some(toml::Value::Table(inner)) if i + 1 < parts.len() => t = inner,
            Some(_) => return true,
            None => return false,
        }
    }
    true
}

fn parse_table(text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
    text.parse()
        .map_err(|e: toml::de::Error| ConfigError::Syntax {
            origin: origin.to_string(),
            message: e.to_string(),
        })
}

/// Merge `over` into `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The error text for a configuration that must be refused.
    fn refused(text: &str) -> String {
        Config::from_toml_str(text).unwrap_err().to_string()
    }

    #[test]
    fn defaults_parse_and_validate() {
        let cfg = Config::defaults();
        assert_eq!(cfg.dqn.gamma, 0.95);
        assert_eq!(cfg.labels.k, 50);
        assert_eq!(cfg.comfort.clothing_clo, 0.63);
        assert_eq!(cfg.fcu.airflow_m3_per_h, [0.0, 510.0, 765.0, 1020.0]);
    }

    #[test]
    fn a_taught_batch_shares_its_rows_and_placement_follows_the_source() {
        let mut d = Config::defaults().dqn;
        assert_eq!((d.batch_size, d.teacher_share), (64, 0.25));
        assert_eq!(d.taught_rows(), (48, 16));
        d.batch_size = 16;
        assert_eq!(d.taught_rows(), (12, 4));
        d.batch_size = 2;
        d.teacher_share = 0.01;
        assert_eq!(d.taught_rows(), (1, 1), "at least one of each");
        d.teacher_share = 0.0;
        assert_eq!(d.taught_rows(), (2, 2), "0: a whole batch of each");
        assert!(refused("[dqn]\nteacher_share = 1.0\n").contains("dqn.teacher_share"));
        let mut ms = Config::defaults().mask_service;
        assert_eq!(ms.placement, MaskPlacement::Auto);
        assert!(ms.in_worker(), "kNN masks: in the workers by default");
        assert!(!ms.in_worker_for(MaskSourceName::Llm));
        assert!(!ms.in_worker_for(MaskSourceName::Planner));
        ms.placement = MaskPlacement::Service;
        assert!(!ms.in_worker());
        let e = refused("[mask_service]\nplacement = \"worker\"\nsource = \"llm\"\n");
        assert!(e.contains("mask_service.placement"), "{e}");
    }

    #[test]
    fn rendered_config_reparses_to_the_same_values() {
        let cfg = Config::defaults();
        let again = Config::from_toml_str(&cfg.to_toml_string()).unwrap();
        assert_eq!(cfg, again);
    }

    #[test]
    fn unknown_key_is_named() {
        let err = Config::from_toml_str("[dqn]\ngama = 0.9\n").unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, ConfigError::Invalid { .. }), "{text}");
        assert!(text.contains("dqn") && text.contains("gama"), "{text}");

        let err = Config::from_toml_str("[nosuchsection]\nx = 1\n").unwrap_err();
        assert!(err.to_string().contains("nosuchsection"), "{err}");
    }

    #[test]
    fn wrong_type_is_named() {
        let err = Config::from_toml_str("[dqn]\nbatch_size = \"big\"\n").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("dqn.batch_size"), "{text}");
        assert!(text.contains("big"), "{text}");
    }

    #[test]
    fn out_of_range_names_key_value_and_range() {
        let err = Config::from_toml_str("[labels]\ntau = 1.5\n").unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("labels.tau") && text.contains("1.5"),
            "{text}"
        );
        assert!(text.contains("expected"), "{text}");

        let err = Config::from_toml_str("[zones]\nbeta = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0]\n")
            .unwrap_err();
        assert!(err.to_string().contains("zones.beta[6]"), "{err}");

        let err =
            Config::from_toml_str("[episodes]\nheldout_days = [\"2021-13-40\"]\n").unwrap_err();
        assert!(
            err.to_string().contains("episodes.heldout_days[0]"),
            "{err}"
        );
    }

    #[test]
    fn errors_blame_the_layer_that_sets_the_key() {
        let layers = [
            Layer::new(
                "saved-fit.toml",
                "[zones]\nbeta = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 3.0]\n",
            ),
            Layer::new("mine.toml", "[dqn]\ngamma = 0.9\n"),
        ];
        let err = Config::from_layers(true, &layers).unwrap_err().to_string();
        assert!(err.starts_with("saved-fit.toml"), "{err}");
        let layers = [Layer::new("mine.toml", "[dqn]\ngamma = 2.0\n")];
        let err = Config::from_layers(true, &layers).unwrap_err().to_string();
        assert!(err.starts_with("mine.toml"), "{err}");
    }

    /// `config/learners/paper.toml` is the paper code's DQN: it parses, validates and
    /// sets every learner option back to the paper's; `dqn.decomposed` needs the factored
    /// head.
    #[test]
    fn the_paper_learner_file_restores_the_papers_dqn() {
        let c = Config::from_toml_str(include_str!("../learners/paper.toml")).unwrap();
        assert_eq!(c.dqn.head, QHead::Joint);
        assert!(!c.dqn.double && !c.dqn.decomposed && !c.episodes.mix_training_days);
        assert_eq!(
            (c.dqn.n_step, c.dqn.gamma, c.dqn.learning_rate),
            (1, 0.99, 2.3e-3)
        );
        assert_eq!((c.dqn.reward_scale, c.dqn.lr_final_fraction), (1.0, 1.0));
        assert_eq!(c.dqn.teacher, Teacher::None);
        assert!(
            !c.dqn.state_estimate && !c.dqn.forecast,
            "the paper's learner sees the 5-step window alone"
        );
        let err = refused("[dqn]\nhead = \"joint\"\ndecomposed = true\n");
        assert!(err.contains("dqn.decomposed"), "{err}");
    }

    /// `config/masks/wide.toml` widens the kNN sets one level up and nothing else; the
    /// defaults keep the paper's labels; a widening past the three levels is refused by key.
    #[test]
    fn the_wide_masks_file_sets_only_the_upward_dilation() {
        let d = Config::defaults();
        assert_eq!((d.labels.dilate_up, d.labels.dilate_down), (0, 0));
        assert_eq!(d.mpc.mask_scope, MaskScope::Horizon);
        let c = Config::from_toml_str(include_str!("../masks/wide.toml")).unwrap();
        assert_eq!((c.labels.dilate_up, c.labels.dilate_down), (1, 0));
        let mut back = c.clone();
        back.labels.dilate_up = 0;
        assert_eq!(back, d, "the file changes nothing else");
        let err = refused("[labels]\ndilate_down = 4\n");
        assert!(err.contains("labels.dilate_down"), "{err}");
        let err = refused("[mpc]\nmask_scope = \"tomorrow\"\n");
        assert!(err.contains("mask_scope"), "{err}");
    }

    /// `[dqn] teacher`: the shipped one, and an unknown planner and an empty buffer refused
    /// by key. (A teacher with the joint head is refused where it would teach, by the
    /// one-process DQN loop: pipeline runs of the joint head do not use it.)
    #[test]
    fn the_teacher_is_checked_by_key() {
        assert_eq!(Config::defaults().dqn.teacher, Teacher::MpcForecast);
        for (text, key, expect) in [
            ("teacher = \"mpc\"", "dqn.teacher", "mpc-oracle"),
            ("teacher_buffer = 0", "dqn.teacher_buffer", ""),
            ("teacher_weight = -1.0", "dqn.teacher_weight", ""),
        ] {
            let err = refused(&format!("[dqn]\n{text}\n"));
            assert!(err.contains(key) && err.contains(expect), "{text}: {err}");
        }
        let joint = Config::from_toml_str("[dqn]\nhead = \"joint\"\ndecomposed = false\n");
        assert!(joint.is_ok(), "{joint:?}");
    }

    /// `[mpc]`: the shipped controllers, and bad names, repeats and block sizes refused by
    /// key.
    #[test]
    fn mpc_settings_are_checked_by_key() {
        let d = Config::defaults();
        assert_eq!(
            d.mpc.controllers,
            [
                MpcController::MpcOracle,
                MpcController::MaskedMpcOracle,
                MpcController::MpcForecast
            ]
        );
        assert_eq!((d.mpc.horizon_steps, d.mpc.block_steps), (12, 4));
        assert_eq!(d.mpc.occupancy_forecast, OccupancyForecast::Persistence);
        for (text, key) in [
            ("controllers = [\"mpc\"]", "mpc.controllers[0]"),
            (
                "controllers = [\"mpc-oracle\", \"mpc-oracle\"]",
                "mpc.controllers[1]",
            ),
            ("block_steps = 13", "mpc.block_steps"),
            ("horizon_steps = 0", "mpc.horizon_steps"),
            ("outdoor_error_c = -1.0", "mpc.outdoor_error_c"),
        ] {
            let err = refused(&format!("[mpc]\n{text}\n"));
            assert!(err.contains(key), "{text}: {err}");
        }
        let c =
            Config::from_toml_str("[mpc]\ncontrollers = []\noccupancy_forecast = \"profile\"\n")
                .unwrap();
        assert!(c.mpc.controllers.is_empty());
        assert_eq!(c.mpc.occupancy_forecast, OccupancyForecast::Profile);
    }

    #[test]
    fn task_presets_sit_between_the_defaults_and_the_user() {
        let d = Config::defaults();
        assert_eq!(d.task.preset, "hvac");
        assert_eq!(d.reward.energy, EnergyTerm::Hvac);
        let p = Config::from_toml_str("[task]\npreset = \"paper\"\n").unwrap();
        assert_eq!(p.reward.energy, EnergyTerm::Fans);
        assert_eq!(p.reward.lambda_p, 50.0);
        assert!(p.episodes.terminal_at_end);
        // A later layer names the preset, an earlier one sets a key: the key still wins,
        // the preset only replaces the defaults.
        let layers = [
            Layer::new("mine.toml", "[reward]\nlambda_p = 7.0\n"),
            Layer::new("--task-preset", "[task]\npreset = \"paper\"\n"),
        ];
        let c = Config::from_layers(true, &layers).unwrap();
        assert_eq!(
            (c.reward.energy, c.reward.lambda_p),
            (EnergyTerm::Fans, 7.0)
        );
        let none = Config::from_toml_str("[task]\npreset = \"none\"\n").unwrap();
        // defaults.toml says what the default preset sets: the two agree.
        assert_eq!(none.reward, d.reward);
        assert_eq!(none.episodes, d.episodes);
        let err = refused("[task]\npreset = \"fans\"\n");
        assert!(
            err.contains("task.preset") && err.contains("fans") && err.contains("paper"),
            "{err}"
        );
        for (name, text) in TASK_PRESETS {
            let c = Config::from_toml_str(&format!("[task]\npreset = {name:?}\n")).unwrap();
            assert_eq!(c.task.preset, name);
            assert!(!text.is_empty());
        }
    }

    #[test]
    fn syntax_error_is_reported() {
        let err = Config::from_toml_str("[dqn\n").unwrap_err();
        assert!(matches!(err, ConfigError::Syntax { .. }));
    }

    #[test]
    fn array_length_is_checked() {
        let err = Config::from_toml_str("[zones]\nbeta = [1.0]\n").unwrap_err();
        assert!(err.to_string().contains("zones.beta"), "{err}");
    }
}
