//! RLBench's demonstrations in and out of BridgeVLA's episode format, from Rust alone.
//!
//! - [`pickle`]: Python pickles as plain values (candle's pickle machine, nothing executed).
//! - [`demo`]: RLBench's `Demo` and `Observation` objects, and its CoppeliaSim cameras
//!   turned into this project's pinhole cameras.
//! - [`layout`]: where the episodes are, in PerAct's `all_variations` layout and in
//!   upstream RLBench's `variationK` one.
//! - [`import`]: episodes in, resumable, one broken episode skipped and reported.
//! - [`export`]: episodes out: RLBench's pickles beside their PNGs ([`pickler`] writes them).

pub mod demo;
mod error;
pub mod export;
pub mod import;
pub mod layout;
pub mod pickle;
pub mod pickler;

pub use error::RlbenchError;
pub use export::export_episode;
pub use import::{ImportOptions, ImportReport, import_rlbench};

/// Result type of this crate.
pub type Result<T, E = RlbenchError> = std::result::Result<T, E>;
