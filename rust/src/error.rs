//! The crate's one error type. The Python binding maps each variant to one exception class.
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum FocusError {
    /// Bad data: wrong shape, non-finite values, too few rows. The message names the array,
    /// the row/column and what was expected.
    #[error("{0}")]
    InvalidInput(String),
    /// An option value outside its domain; the message names the option.
    #[error("{0}")]
    InvalidOption(String),
    /// The computation would not fit in memory; the message says how much and what to do.
    #[error("{0}")]
    TooLarge(String),
    /// A factorisation or optimisation failed on valid input.
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// A cancellation check (Ctrl-C from Python) stopped a long sweep.
    #[error("interrupted")]
    Interrupted,
}

pub type Result<T> = std::result::Result<T, FocusError>;
