//! focus-rs: kernel conditional independence testing for causal structure discovery
//! in offline reinforcement learning (FOCUS).
//!
//! Pure Rust; the Python binding lives behind the `python` feature in `python/`.
//!
//! # Public API (stable; the binding binds exactly this)
//! Single tests:
//! - [`kci_test`]`(x, y, z, &KciOptions) -> Result<TestResult>`: unconditional (HSIC, `z = None`)
//!   or conditional KCI with the reference semantics of causal-learn 0.1.4.8.
//!   Options: [`KciOptions`] { `width`: [`WidthRule`], `null`: [`NullDistribution`], `epsilon`,
//!   `seed`, `exact_reference` }.
//! - [`fisher_z_test`]`(x, y, z) -> Result<TestResult>`: linear partial-correlation test.
//!
//! Structure discovery (the FOCUS sweep):
//! - [`discover`]`(states, actions, next_states, &DiscoverOptions, cancel, progress) -> Result<Structure>`
//!   runs every (input i at t, state j at t+1) test; [`DiscoverOptions`] { `test`: [`CiTest`],
//!   `rule`: [`ConditioningRule`], `target`: [`Target`], `threshold`: [`ThresholdRule`],
//!   `max_samples`, `repeats`, `seed`, `n_jobs`, `subtract_own_state` }.
//! - [`choose_threshold`]`(pvalues, &ThresholdRule) -> Result<f64>`: p* (edge iff p <= p*).
//! - [`estimate_sweep_bytes`] / [`check_memory`]: the memory guard (also applied inside `discover`).
//!
//! Defaults and constants the lead may revise: `WidthRule::Auto` -> [`options::auto_width_rule`]
//! (the GP-learned z-kernel), `ThresholdRule::Auto` -> [`threshold::AUTO_THRESHOLD`] (Alpha(0.01)).
//! Constant columns: constant x or y gives statistic 0, p = 1; constant z columns are dropped
//! (see [`kci`]). Seeds: every test of a sweep gets a seed derived from (seed, repeat, i, j),
//! so results are bit-identical for any `n_jobs`.
//!
//! Errors: one enum, [`FocusError`] { InvalidInput, InvalidOption, TooLarge, Numerical, Interrupted }.
//! Nothing in this crate panics on user input: every check returns an error.
//!
//! Matrices are `faer::MatRef<f64>` with rows = samples, columns = variables.

pub mod batch;
pub mod conditioner;
pub mod error;
pub mod fisherz;
pub mod gp;
pub mod kci;
pub mod kernel;
pub mod large_n;
pub mod linalg;
pub mod null;
pub mod options;
pub mod resources;
pub mod rules;
pub mod threshold;
pub mod vexp;

pub use batch::{discover, estimate_sweep_bytes, CiTest, DiscoverOptions, Structure};
pub use error::{FocusError, Result};
pub use fisherz::fisher_z_test;
pub use gp::{GpHyper, GpOptions};
pub use kci::{kci_test, kci_test_cancellable};
pub use options::{KciOptions, NullDistribution, TestResult, WidthRule};
pub use resources::{check_memory, check_memory_bytes};
pub use rules::{ConditioningRule, Target};
pub use threshold::{choose_threshold, ThresholdRule};

pub const VERSION: &str = env!("CARGO_PKG_VERSION");

#[cfg(feature = "python")]
mod python;
