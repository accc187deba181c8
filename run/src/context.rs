//! What every command needs: the effective configuration and the record, loaded once.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result};
use hvacrl_config::{Config, Layer, MaskSourceName};
use hvacrl_sim::record::{BadRowPolicy, DataSource, Record};

/// Command-line context.
pub struct Context {
    config_file: Option<PathBuf>,
    data_dir: Option<PathBuf>,
    task: Option<String>,
    mask_source: Option<MaskSourceName>,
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
            mask_source: None,
        }
    }

    /// With `--mask-source`: `[mask_service] source` for every command of this process
    /// and the processes it starts.
    pub fn with_mask_source(mut self, source: Option<MaskSourceName>) -> Context {
        self.mask_source = source;
        self
    }

    /// The `--mask-source`, if one was given.
    pub fn mask_source(&self) -> Option<MaskSourceName> {
        self.mask_source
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

    /// The user's layers: the config file, then `--task-preset` and `--mask-source` (the
    /// command line wins).
    fn user_layers(&self) -> Result<Vec<Layer>> {
        let mut layers = Config::user_layers(self.config_file.as_deref(), self.task.as_deref())?;
        if let Some(s) = self.mask_source {
            layers.push(Layer::new(
                "--mask-source",
                format!("[mask_service]\nsource = \"{}\"\n", s.name()),
            ));
        }
        Ok(layers)
    }

    /// The effective configuration: defaults, the shipped calibration, a fit saved by
    /// `hvacrl calibrate` under the output directory (when present), the user's file.
    pub fn config(&self) -> Result<Config> {
        let (cfg, fit) = Config::effective(&self.user_layers()?)?;
        if let Some(fit) = fit {
            tracing::info!("using fitted zone parameters from {}", fit.display());
        }
        Ok(cfg)
    }

    /// The configuration without any fitted parameters (user overrides kept).
    pub fn nameplate_config(&self) -> Result<Config> {
        let user = self.user_layers()?;
        Ok(Config::from_layers(false, &user)?)
    }

    /// Where `hvacrl calibrate` saves its fit.
    pub fn fitted_path(&self, cfg: &Config) -> PathBuf {
        cfg.fitted_path()
    }

    /// The record source: `--data`, else the config's `data.record_dir`, else embedded.
    pub fn data_source(&self, cfg: &Config) -> DataSource {
        DataSource::resolve(self.data_dir.as_deref(), &cfg.data.record_dir)
    }

    /// Load the record (bad rows dropped and counted in its quality report).
    pub fn record(&self, cfg: &Config) -> Result<Record> {
        self.record_with_policy(cfg, BadRowPolicy::DropAndCount)
    }

    /// Load the record with an explicit bad-row policy.
    pub fn record_with_policy(&self, cfg: &Config, policy: BadRowPolicy) -> Result<Record> {
        let src = self.data_source(cfg);
        Record::load_with_policy(&src, policy)
            .with_context(|| format!("loading the building record from {}", src.name()))
    }
}
