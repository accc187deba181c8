//! What every environment of one configuration shares: the effective configuration, the
//! record, its day library, the pool of days episodes are drawn from, and the mask source
//! (built on first use).

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use hvacrl_config::{Config, Layer};
use hvacrl_llm::factory::{build_source, FactoryError, ModelChoice};
use hvacrl_mask::factory::knn_source;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::Mask;
use hvacrl_sim::env::{Env, SharedSolved};
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::{DataSource, Date, Record};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};

use crate::errors;

/// The shared part of an environment (see the module doc).
pub struct World {
    pub cfg: Config,
    pub record: Record,
    pub library: Arc<DayLibrary>,
    /// Library indices of the days an episode without an explicit day is drawn from.
    pub pool: Vec<usize>,
    /// The hydraulic states its environments have solved, shared between them.
    pub solved: SharedSolved,
    masks: OnceLock<Arc<dyn MaskSource>>,
}

/// The environment's constructor arguments, as Python gave them.
pub struct Spec<'py> {
    pub task: Option<String>,
    pub days: Option<Bound<'py, PyAny>>,
    pub mask: Option<String>,
    pub config: Option<Bound<'py, PyAny>>,
    pub data: Option<PathBuf>,
}

impl World {
    /// [`World::build`], shared.
    pub fn shared(
        task: Option<String>,
        days: Option<Bound<'_, PyAny>>,
        mask: Option<String>,
        config: Option<Bound<'_, PyAny>>,
        data: Option<PathBuf>,
    ) -> PyResult<Arc<World>> {
        Ok(Arc::new(World::build(Spec {
            task,
            days,
            mask,
            config,
            data,
        })?))
    }

    /// Build from the arguments, with the CLI's layering: defaults, the shipped
    /// calibration, a saved fit, the config (file or dict), the task preset, the mask
    /// source.
    pub fn build(spec: Spec<'_>) -> PyResult<World> {
        let mut user = match &spec.config {
            None => Vec::new(),
            Some(c) if c.is_none() => Vec::new(),
            Some(c) => vec![config_layer(c)?],
        };
        user.extend(Config::user_layers(None, spec.task.as_deref()).map_err(errors::config)?);
        if let Some(m) = &spec.mask {
            let value = toml::Value::String(m.clone());
            user.push(Layer::new(
                "mask=",
                format!("[mask_service]\nsource = {value}\n"),
            ));
        }
        let (cfg, _fit) = Config::effective(&user).map_err(errors::config)?;
        let src = DataSource::resolve(spec.data.as_deref(), &cfg.data.record_dir);
        let record = Record::load(&src).map_err(|e| {
            errors::value(format!(
                "loading the building record from {}: {}",
                src.name(),
                errors::chain(&e)
            ))
        })?;
        let library = Arc::new(DayLibrary::build(&record, &cfg).map_err(errors::sim)?);
        let pool = day_pool(&library, spec.days.as_ref())?;
        Ok(World {
            solved: Env::solved_states_for(&cfg),
            cfg,
            record,
            library,
            pool,
            masks: OnceLock::new(),
        })
    }

    /// The library index of `day` (YYYY-MM-DD), with the CLI's messages.
    pub fn day_index(&self, day: &str) -> PyResult<usize> {
        day_index(&self.library, day)
    }

    /// The dates of the library, in order.
    pub fn dates(&self) -> Vec<String> {
        self.library
            .days()
            .iter()
            .map(|d| d.date.to_string())
            .collect()
    }

    /// The mask source `[mask_service] source` names (`mask=`), built on first use.
    pub fn mask_source(&self) -> PyResult<&Arc<dyn MaskSource>> {
        if let Some(s) = self.masks.get() {
            return Ok(s);
        }
        let built = build_source::<FactoryError>(
            &self.cfg,
            || Ok(knn_source(&self.cfg, &self.record)?),
            || {
                Ok(hvacrl_mask::factory::planner_over(
                    &self.cfg,
                    &self.library,
                )?)
            },
            None,
            &ModelChoice::default(),
        )
        .map_err(|e| errors::other(&e))?;
        Ok(self.masks.get_or_init(|| built.source))
    }

    /// The masks of `windows`, or the first failure by index.
    pub fn masks(&self, windows: &[ObsWindow]) -> PyResult<Vec<Mask>> {
        let src = self.mask_source()?;
        src.masks(windows)
            .into_iter()
            .enumerate()
            .map(|(i, r)| {
                r.map_err(|e| {
                    errors::value(format!(
                        "mask source {:?} failed on state {i}: {}",
                        self.cfg.mask_service.source.name(),
                        errors::chain(&e)
                    ))
                })
            })
            .collect()
    }
}

/// The library index of `day`, with the CLI's messages (`--day` parsing, then a day the
/// record lacks).
pub fn day_index(library: &DayLibrary, day: &str) -> PyResult<usize> {
    let date: Date = day
        .parse()
        .map_err(|e| errors::value(format!("day {day:?}: {e}")))?;
    library.by_date(date).map_err(errors::sim)
}

/// The days episodes are drawn from: `None` or "train" the training days, "heldout", "all",
/// or a list of dates.
fn day_pool(library: &DayLibrary, days: Option<&Bound<'_, PyAny>>) -> PyResult<Vec<usize>> {
    let expected = "expected \"train\", \"heldout\", \"all\" or a list of dates (YYYY-MM-DD)";
    let Some(days) = days.filter(|d| !d.is_none()) else {
        return Ok(library.train().to_vec());
    };
    if let Ok(name) = days.cast::<PyString>() {
        let name: String = name.extract()?;
        let name = name.as_str();
        let pool = match name {
            "train" => library.train().to_vec(),
            "heldout" => library.heldout().to_vec(),
            "all" => (0..library.days().len()).collect(),
            other => {
                // One date alone is a pool of one.
                if other.parse::<Date>().is_ok() {
                    vec![day_index(library, other)?]
                } else {
                    return Err(errors::value(format!("days = {other:?}: {expected}")));
                }
            }
        };
        if pool.is_empty() {
            return Err(errors::value(format!(
                "days = {name:?}: the configuration has no such days ([episodes] heldout_days)"
            )));
        }
        return Ok(pool);
    }
    let items: Vec<String> = days.extract().map_err(|_| {
        errors::value(format!(
            "days = {}: {expected}",
            days.repr().map_or_else(|_| "?".into(), |r| r.to_string())
        ))
    })?;
    if items.is_empty() {
        return Err(errors::value(format!("days = []: {expected}")));
    }
    let pool = items
        .iter()
        .map(|d| day_index(library, d))
        .collect::<PyResult<Vec<_>>>()?;
    Ok(pool)
}

/// A config layer from a path (a TOML file of overrides) or a dict of sections.
fn config_layer(c: &Bound<'_, PyAny>) -> PyResult<Layer> {
    if let Ok(d) = c.cast::<PyDict>() {
        let mut table = toml::Table::new();
        for (k, v) in d.iter() {
            let key: String = k
                .extract()
                .map_err(|_| errors::value("config keys must be strings (section names)"))?;
            table.insert(key.clone(), toml_value(&v, &key)?);
        }
        let text = toml::to_string(&table)
            .map_err(|e| errors::value(format!("config: cannot write it as TOML: {e}")))?;
        return Ok(Layer::new("config=", text));
    }
    let path: PathBuf = c.extract().map_err(|_| {
        errors::value("config: expected a path to a TOML file or a dict of sections")
    })?;
    Layer::from_file(&path).map_err(errors::config)
}

/// A Python value as TOML (bool, int, float, str, list/tuple, dict); `key` names it.
fn toml_value(v: &Bound<'_, PyAny>, key: &str) -> PyResult<toml::Value> {
    if v.is_instance_of::<PyBool>() {
        return Ok(toml::Value::Boolean(v.extract()?));
    }
    if v.is_instance_of::<PyInt>() {
        let i: i64 = v
            .extract()
            .map_err(|_| errors::value(format!("config key `{key}`: integer out of range")))?;
        return Ok(toml::Value::Integer(i));
    }
    if v.is_instance_of::<PyFloat>() {
        return Ok(toml::Value::Float(v.extract()?));
    }
    if let Ok(s) = v.cast::<PyString>() {
        return Ok(toml::Value::String(s.extract()?));
    }
    if let Ok(d) = v.cast::<PyDict>() {
        let mut t = toml::Table::new();
        for (k, x) in d.iter() {
            let name: String = k
                .extract()
                .map_err(|_| errors::value(format!("config key `{key}`: keys must be strings")))?;
            let path = format!("{key}.{name}");
            t.insert(name, toml_value(&x, &path)?);
        }
        return Ok(toml::Value::Table(t));
    }
    if v.is_instance_of::<PyList>() || v.is_instance_of::<PyTuple>() {
        let mut out = Vec::new();
        for (i, x) in v.try_iter()?.enumerate() {
            out.push(toml_value(&x?, &format!("{key}[{i}]"))?);
        }
        return Ok(toml::Value::Array(out));
    }
    // NumPy scalars and other numbers: as a float when they convert.
    if let Ok(f) = v.extract::<f64>() {
        return Ok(toml::Value::Float(f));
    }
    Err(errors::value(format!(
        "config key `{key}`: {} is not a TOML value (bool, int, float, str, list or dict)",
        v.get_type()
            .name()
            .map_or_else(|_| "?".into(), |n| n.to_string())
    )))
}
