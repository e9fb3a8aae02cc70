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

/// `Err(Interrupted)` once `cancel` is set. Long loops call it every few milliseconds of work,
/// so that Ctrl-C (which the binding turns into the flag) stops a computation promptly.
pub fn check_cancel(cancel: &std::sync::atomic::AtomicBool) -> Result<()> {
    if cancel.load(std::sync::atomic::Ordering::Relaxed) {
        Err(FocusError::Interrupted)
    } else {
        Ok(())
    }
}

/// The value of a cancellable computation run with a flag that is never set: the plain entry
/// point of a `*_cancellable` function whose only error is [`FocusError::Interrupted`].
pub fn uninterruptible<T>(job: impl FnOnce(&std::sync::atomic::AtomicBool) -> Result<T>) -> T {
    match job(&std::sync::atomic::AtomicBool::new(false)) {
        Ok(value) => value,
        Err(_) => unreachable!("a flag that is never set cannot interrupt"),
    }
}
