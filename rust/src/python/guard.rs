//! The guard every core call runs under: GIL released, Ctrl-C polled, progress forwarded,
//! panics caught.
//!
//! A long call runs on a scoped worker thread while the calling thread, with the GIL released,
//! waits on a channel and wakes every `POLL_INTERVAL` to re-acquire the GIL, feed the progress
//! callback and call `check_signals`; a pending Ctrl-C sets the cancel flag the core polls
//! between tests and inside each test's long steps, and the original `KeyboardInterrupt` is
//! re-raised once the worker stops.
//! A panic anywhere in the core is caught and becomes a Python exception, never an abort.
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use pyo3::prelude::*;

use super::errors::{panic_to_pyerr, to_pyerr, FocusError};
use crate::error::FocusError as CoreError;

/// How often the waiting thread re-acquires the GIL to check signals and report progress.
const POLL_INTERVAL: Duration = Duration::from_millis(50);

/// What the worker hands to the core: a cancel flag to poll and a counter of finished tests.
pub(crate) struct Control {
    pub(crate) cancel: AtomicBool,
    pub(crate) done: AtomicUsize,
    pub(crate) total: AtomicUsize,
}

impl Control {
    fn new(total: usize) -> Self {
        Self {
            cancel: AtomicBool::new(false),
            done: AtomicUsize::new(0),
            total: AtomicUsize::new(total),
        }
    }

    /// The core's progress callback: workers report out of order, so keep the maximum.
    pub(crate) fn report(&self, done: usize, total: usize) {
        self.total.store(total, Ordering::Relaxed);
        self.done.fetch_max(done, Ordering::Relaxed);
    }
}

/// Runs `job` on a worker thread without the GIL; see the module documentation.
/// `progress`, when given, is called as `progress(done, total)` on the calling thread whenever
/// the finished-test counter moved.
pub(crate) fn run_guarded<T, F>(
    py: Python<'_>,
    total: usize,
    progress: Option<&Bound<'_, PyAny>>,
    job: F,
) -> PyResult<T>
where
    T: Send,
    F: FnOnce(&Control) -> Result<T, CoreError> + Send,
{
    let control = Control::new(total);
    let (sender, receiver) = mpsc::sync_channel::<std::thread::Result<Result<T, CoreError>>>(1);
    std::thread::scope(|scope| -> PyResult<T> {
        let control_ref = &control;
        let spawned = std::thread::Builder::new()
            .name("focus-rs-worker".into())
            .spawn_scoped(scope, move || {
                let outcome = catch_unwind(AssertUnwindSafe(|| job(control_ref)));
                // The calling thread holds the receiver until this result arrives: the send cannot fail.
                let _ = sender.send(outcome);
            });
        if let Err(spawn_error) = spawned {
            return Err(FocusError::new_err(format!(
                "could not start a worker thread: {spawn_error}"
            )));
        }
        let mut receiver = receiver;
        let mut interrupt: Option<PyErr> = None;
        let mut last_reported = usize::MAX;
        let outcome = loop {
            let (back, received) = py.detach(move || {
                let received = receiver.recv_timeout(POLL_INTERVAL);
                (receiver, received)
            });
            receiver = back;
            if let Some(callback) = progress {
                let total = control.total.load(Ordering::Relaxed);
                let done = control.done.load(Ordering::Relaxed).min(total);
                if done != last_reported && interrupt.is_none() {
                    last_reported = done;
                    if let Err(callback_error) = callback.call1((done, total)) {
                        control.cancel.store(true, Ordering::Relaxed);
                        interrupt = Some(callback_error);
                    }
                }
            }
            match received {
                Ok(outcome) => break outcome,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if interrupt.is_none() {
                        if let Err(signal) = py.check_signals() {
                            control.cancel.store(true, Ordering::Relaxed);
                            interrupt = Some(signal);
                        }
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    break Ok(Err(CoreError::Numerical(
                        "the worker thread stopped without a result".into(),
                    )))
                }
            }
        };
        if let Some(err) = interrupt {
            return Err(err);
        }
        match outcome {
            Ok(Ok(value)) => Ok(value),
            Ok(Err(err)) => Err(to_pyerr(py, err)),
            Err(payload) => Err(panic_to_pyerr(py, payload.as_ref())),
        }
    })
}

/// Runs a quick, single-threaded core call with the GIL held, turning a panic into `FocusError`.
pub(crate) fn guarded_inline<T>(
    py: Python<'_>,
    job: impl FnOnce() -> Result<T, CoreError>,
) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(job)) {
        Ok(Ok(value)) => Ok(value),
        Ok(Err(err)) => Err(to_pyerr(py, err)),
        Err(payload) => Err(panic_to_pyerr(py, payload.as_ref())),
    }
}
