//! Zone air heat balance: envelope (OTTV), solar, occupants, inter-zone exchange.
pub mod observer;
pub mod solar;
pub mod zone;

pub use observer::MassObserver;
pub use solar::{Site, SunPosition};
pub use zone::{ZoneInputs, ZoneParams};
