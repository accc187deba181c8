//! Wire types and codecs shared by every hvacrl process.
//!
//! Everything here is plain data with a fixed memory layout: the types cross process
//! boundaries through iceoryx2 shared memory as they are, so the layout *is* the protocol.
//! No I/O lives in this crate.
//!
//! ```
//! use hvacrl_schema::{JointAction, Mask, Rng};
//!
//! // Zone 1 may run levels {0, 1}, zone 2 only level 3, all other zones anything.
//! let mask = Mask::from_zone_sets([0b0011, 0b1000, 0xF, 0xF, 0xF, 0xF, 0xF]).unwrap();
//! assert_eq!(mask.product_size(), 2 * 1 * 4 * 4 * 4 * 4 * 4);
//! let mut rng = Rng::seed_from_u64(7);
//! let a = mask.sample(&mut rng);
//! assert!(mask.contains(a));
//! assert_eq!(JointAction::from_levels(a.levels()).unwrap(), a);
//! ```

pub mod action;
pub mod error;
pub mod fingerprint;
pub mod layout;
pub mod mask;
pub mod math;
pub mod rng;
pub mod wire;

pub use action::{JointAction, N_ACTIONS, N_LEVELS, N_ZONES};
pub use error::SchemaError;
pub use fingerprint::{check_fingerprint, schema_fingerprint, SCHEMA_VERSION};
pub use fingerprint::{checksum64, checksum_words};
pub use mask::Mask;
pub use rng::Rng;
pub use wire::{
    run_tag, MaskRequest, MaskResponse, MaskSourceKind, MaskStatus, PolicyHeader, Transition,
    TransitionBatchHeader, ZeroCopySend,
};
