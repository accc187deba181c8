//! The building record, the calibrated 7-zone fan-coil simulator and its episodes.
//!
//! - [`record`]: the operation record (loader, data-quality report), weather, occupancy.
//! - [`comfort`]: PMV/PPD (ISO 7730).
//! - [`thermal`]: zone air heat balance (envelope by OTTV, solar, occupants, coupling).
//! - [`fcu`], [`hydraulics`], [`water`], [`plant`]: the air and water sides of the HVAC.
//! - [`building`]: all of it coupled, one physics step at a time.
//! - [`episode`], [`env`]: recorded-day episodes, the control environment, `VecEnv`.
//! - [`calibration`]: fitting the zone parameters to the record.
//! - [`team`]: spinning threads that step many environments in lock-step (the Python
//!   package's vector environment).
//!
//! ```no_run
//! use std::sync::Arc;
//! use hvacrl_sim::{env::Env, episode::DayLibrary, record::{DataSource, Record}};
//! let cfg = hvacrl_config::Config::defaults();
//! let record = Record::load(&DataSource::Embedded).unwrap();
//! let library = Arc::new(DayLibrary::build(&record, &cfg).unwrap());
//! let mut env = Env::new(&cfg, library).unwrap();
//! env.reset(0, 42).unwrap();
//! let out = env.step(hvacrl_schema::JointAction::ALL_HIGH).unwrap();
//! println!("reward {:.2}, PPD {:.1} %", out.reward, out.info.ppd_mean);
//! ```

// Zone-indexed physics reads clearer with explicit zone indices across parallel arrays.
#![allow(clippy::needless_range_loop)]

pub mod building;
pub mod calibration;
pub mod comfort;
pub mod control;
pub mod env;
pub mod episode;
pub mod error;
pub mod fcu;
pub mod hydraulics;
pub mod plant;
pub mod plot;
pub mod policy;
pub mod record;
pub mod team;
pub mod thermal;
pub mod throughput;
pub mod water;

pub use error::SimError;

/// Zones (one FCU each).
pub const N_ZONES: usize = hvacrl_schema::N_ZONES;
