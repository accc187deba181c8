//! The iceoryx2 plumbing every hvacrl process shares (DESIGN.md: iceoryx2 0.10).
//!
//! The mask service, the pipeline's transports (learner and workers), the tunnel, the
//! benchmarks and the `hvacrl` binary all talk over iceoryx2 shared memory. What they have
//! in common lives here, so that each of them agrees with the others by construction and
//! none borrows it from another's crate (it used to live in the mask service's
//! `service::ipc`):
//!
//! - [`names`]: every per-run name, services (`<run>/mask`, `<run>/transitions`, …) and
//!   nodes (`hvacrl-<role>-<run>`), built in one place. Processes of one run find each other
//!   by these names only, so they must stay byte-identical from build to build;
//! - domains ([`DOMAIN_ENV`], [`in_domain`], [`iceoryx2_config`], [`remove_domain`]): a
//!   separate iceoryx2 system per domain, which lets one machine (a test, a benchmark) play
//!   several hosts;
//! - nodes ([`node`]) and the log level ([`quiet_iceoryx2_logs`]);
//! - [`cleanup_dead_nodes`]: what crashed processes left in shared memory;
//! - [`IpcError`]: why any of it failed, naming the node or service concerned and carrying
//!   iceoryx2's own error.
//!
//! What is particular to one transport stays with it: the mask service's request/response
//! client and server in `hvacrl-mask`, the pipeline's publish/subscribe ports and their
//! limits in `hvacrl-learner`, the link tunnel in `hvacrl-tunnel`. They open their services
//! through [`parse_service_name`] and report iceoryx2's failures as [`IpcError`]s.
//!
//! This crate depends on iceoryx2 and nothing of the project's, so that every other crate
//! may depend on it.

mod cleanup;
mod domain;
mod error;
pub mod names;
mod node;

pub use cleanup::cleanup_dead_nodes;
pub use domain::{iceoryx2_config, in_domain, remove_domain, DOMAIN_ENV};
pub use error::{BoxedSource, IpcError, Port};
pub use node::{node, parse_service_name, quiet_iceoryx2_logs};
