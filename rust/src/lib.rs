//! focus-rs: kernel conditional independence testing for causal structure discovery
//! in offline reinforcement learning (FOCUS).
//!
//! Pure Rust; the Python binding lives behind the `python` feature in `python.rs`.

pub mod error;
pub mod gp;

pub use error::{FocusError, Result};

pub const VERSION: &str = env!("CARGO_PKG_VERSION");

#[cfg(feature = "python")]
mod python;
