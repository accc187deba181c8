//! What every command needs: the effective configuration and the record, loaded once.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result};
use hvacrl_config::{Config, Layer};
use hvacrl_sim::record::{BadRowPolicy, DataSource, Record};

/// Command-line context.
pub struct Context {
    config_file: Option<PathBuf>,
    data_dir: Option<PathBuf>,
    task: Option<String>,
}

impl Context {
    pub fn new(
        config_file: Option<PathBuf>,
        data_dir: Option<PathBuf>,
        task: Option<String>,
    ) -> Context {
        Context {
            config_file,
            data_dir,
            task,
        }
    }

    /// The `--task-preset`, if one was given.
    pub fn task(&self) -> Option<&str> {
        self.task.as_deref()
    }

    /// The user's config file, if one was given.
    pub fn config_file(&self) -> Option<&Path> {
        self.config_file.as_deref()
    }

    /// The `--data` directory, if one was given.
    pub fn data_dir(&self) -> Option<&Path> {
        self.data_dir.as_deref()
    }

    /// The user's layers: the config file, then `--task-preset` (the command line wins).
    fn user_layers(&self) -> Result<Vec<Layer>> {
        let mut out: Vec<Layer> = self
            .config_file
            .as_deref()
            .map(Layer::from_file)
            .transpose()?
            .into_iter()
            .collect();
        if let Some(t) = &self.task {
            // A JSON string is a valid TOML basic string.
            let value = serde_json::to_string(t)?;
            out.push(Layer::new(
                "--task-preset",
                format!("[task]\npreset = {value}\n"),
            ));
        }
        Ok(out)
    }

    /// The effective configuration: defaults, the shipped calibration, a fit saved by
    /// `hvacrl calibrate` under the output directory (when present), the user's file.
    pub fn config(&self) -> Result<Config> {
        let user = self.user_layers()?;
        // Where would a saved fit be? Resolve with the user's settings first.
        let probe = Config::from_layers(true, &user)?;
        let fitted = self.fitted_path(&probe);
        let mut layers = Vec::new();
        if fitted.exists() {
            tracing::info!("using fitted zone parameters from {}", fitted.display());
            layers.push(Layer::from_file(&fitted)?);
        }
        layers.extend(user);
        Ok(Config::from_layers(true, &layers)?)
    }

    /// The configuration without any fitted parameters (user overrides kept).
    pub fn nameplate_config(&self) -> Result<Config> {
        let user = self.user_layers()?;
        Ok(Config::from_layers(false, &user)?)
    }

    /// Where `hvacrl calibrate` saves its fit.
    pub fn fitted_path(&self, cfg: &Config) -> PathBuf {
        Path::new(&cfg.data.output_dir).join(&cfg.calibration.fitted_file)
    }

    /// The record source: `--data`, else the config's `data.record_dir`, else embedded.
    pub fn data_source(&self, cfg: &Config) -> DataSource {
        match (&self.data_dir, cfg.data.record_dir.as_str()) {
            (Some(d), _) => DataSource::Dir(d.clone()),
            (None, "") => DataSource::Embedded,
            (None, d) => DataSource::Dir(PathBuf::from(d)),
        }
    }

    /// Load the record (bad rows dropped and counted in its quality report).
    pub fn record(&self, cfg: &Config) -> Result<Record> {
        self.record_with_policy(cfg, BadRowPolicy::DropAndCount)
    }

    /// Load the record with an explicit bad-row policy.
    pub fn record_with_policy(&self, cfg: &Config, policy: BadRowPolicy) -> Result<Record> {
        let src = self.data_source(cfg);
        Record::load_with_policy(&src, policy)
            .with_context(|| format!("loading the building record from {}", describe(&src)))
    }
}

fn describe(src: &DataSource) -> String {
    match src {
        DataSource::Embedded => "the embedded copy".to_string(),
        DataSource::Dir(d) => d.display().to_string(),
    }
}
