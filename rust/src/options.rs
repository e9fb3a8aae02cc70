//! What one kernel independence test is asked and what it answers: the kernel-width rule, the
//! null distribution, the options of a test ([`KciOptions`]) and its result ([`TestResult`]).
//! The single test (`kci.rs`), the sweep (`batch.rs`), Fisher z and the block route all speak
//! these types; nothing here computes a kernel.
use crate::error::{FocusError, Result};
use crate::gp::GpOptions;

/// Kernel-width rule for the Gaussian kernels.
#[derive(Debug, Clone)]
pub enum WidthRule {
    /// The reference rule: fixed widths by sample size and dimension (d_z counts constant z
    /// columns too, as the reference keeps them).
    Empirical,
    /// theta = 1 / (2 md^2), md = median non-zero pairwise distance of the z-scored data
    /// (seeded 1000-row subsample when n > 1000). In the unconditional test with
    /// `exact_reference`, of the data as given instead, as causal-learn (which takes that median
    /// before z-scoring, so its width follows the data's units).
    Median,
    /// theta = 1 / width^2 for every kernel; width > 0.
    Manual(f64),
    /// Calibrated conditional test: empirical widths for x and y, the z-kernel (ARD length
    /// scales, signal variance) and epsilon learned by GP marginal likelihood (`gp.rs`),
    /// separately for the x and the y regression, as causal-learn's `use_gp=True`.
    /// Without z it is the empirical unconditional test.
    Gp(GpOptions),
    /// The project default, resolved by [`WidthRule::resolved`] to [`auto_width_rule`].
    Auto,
}

/// What `WidthRule::Auto` means: the GP-learned z-kernel, the calibrated conditional test.
/// Measured (benches/calibration.py, 200 null repeats per cell, rejection rate at 0.05, x and y
/// nonlinear in a correlated z): the reference `Empirical` widths reject far too often as |z|
/// grows (0.28 at n = 500, 0.53 at n = 2000 with |z| = 6), `Gp` stays near alpha (README,
/// "Calibration"), and recovers more of the Toy Car graph (0.98 against 0.93 at n = 800).
/// It costs 2 to 40x the reference's time per test (20-40x at n = 500, 2-4x at n = 2000; 49
/// hyperparameter fits per 7 x 6 sweep).
/// Without z (unconditional test) it is the reference HSIC.
pub fn auto_width_rule() -> WidthRule {
    WidthRule::Gp(GpOptions::default())
}

impl WidthRule {
    /// `Auto` replaced by the rule it stands for.
    pub fn resolved(&self) -> WidthRule {
        match self {
            WidthRule::Auto => auto_width_rule(),
            other => other.clone(),
        }
    }

    /// Whether constant z columns stay in z (z-scored to zeros) instead of being dropped. The
    /// reference keeps them: they add nothing to a kernel but count in the empirical width's
    /// d_z, and a z of constant columns only still gives a conditional test (R = I up to
    /// epsilon). The empirical rule is the parity rule, so it keeps them; the others drop them
    /// (the median and manual kernels do not change; the GP rule has nothing to learn from them).
    pub fn keeps_constant_z_columns(&self) -> bool {
        matches!(self.resolved(), WidthRule::Empirical)
    }
}

/// Null distribution of the statistic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NullDistribution {
    /// Gamma approximation by moment matching; p from the survival function.
    Gamma,
    /// Weighted chi^2_1 sum over the spectrum, `samples` seeded draws.
    Spectral { samples: usize },
}

/// Options of one test.
#[derive(Debug, Clone)]
pub struct KciOptions {
    pub width: WidthRule,
    pub null: NullDistribution,
    /// Ridge of the kernel regression on z (reference 1e-3); ignored by `WidthRule::Gp`,
    /// which learns it.
    pub epsilon: f64,
    /// Seed of the spectral draws and of the median-width subsample.
    pub seed: u64,
    /// Parity mode: the conditional Gamma/spectral null exactly as the reference (eigenpairs of
    /// A and B above 1e-5 of the largest), and the unconditional median width on the data as
    /// given (see [`WidthRule::Median`]); `false` (default) uses the untruncated trace
    /// identities (no eigendecomposition on the Gamma path; p moves by about 1e-5) and the
    /// scale-free median.
    pub exact_reference: bool,
}

impl Default for KciOptions {
    fn default() -> Self {
        Self {
            width: WidthRule::Auto,
            null: NullDistribution::Gamma,
            epsilon: 1e-3,
            seed: 0,
            exact_reference: false,
        }
    }
}

impl KciOptions {
    /// Rejects out-of-domain option values, naming the option.
    pub fn validate(&self) -> Result<()> {
        if !(self.epsilon > 0.0 && self.epsilon.is_finite()) {
            return Err(FocusError::InvalidOption(format!(
                "epsilon must be a positive finite number, got {}",
                self.epsilon
            )));
        }
        if let WidthRule::Manual(w) = self.width {
            if !(w > 0.0 && w.is_finite()) {
                return Err(FocusError::InvalidOption(format!(
                    "kernel_width must be a positive finite number, got {w}"
                )));
            }
        }
        if let WidthRule::Gp(g) = &self.width {
            if g.max_fit_samples < 2 || g.max_iter == 0 {
                return Err(FocusError::InvalidOption(format!(
                    "gp options need max_fit_samples >= 2 and max_iter >= 1, got {} and {}",
                    g.max_fit_samples, g.max_iter
                )));
            }
        }
        if let NullDistribution::Spectral { samples } = self.null {
            if samples == 0 || samples > crate::null::MAX_NULL_SAMPLES {
                return Err(FocusError::InvalidOption(format!(
                    "null_samples must be >= 1 and <= {}, got {samples}",
                    crate::null::MAX_NULL_SAMPLES
                )));
            }
        }
        Ok(())
    }
}

/// Result of one test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TestResult {
    pub statistic: f64,
    pub pvalue: f64,
}

impl TestResult {
    /// The defined result of a trivially true independence (constant x or y).
    pub const INDEPENDENT: TestResult = TestResult {
        statistic: 0.0,
        pvalue: 1.0,
    };

    /// The result, or [`FocusError::Numerical`] naming `what` when the statistic is NaN or
    /// infinite (an infinite statistic is allowed only with p = 0: Fisher z at |r| = 1) or the
    /// p-value is not a number in [0, 1]: a failed computation never passes for a p-value.
    pub(crate) fn checked(self, what: &str) -> Result<TestResult> {
        let p_ok = (0.0..=1.0).contains(&self.pvalue);
        let stat_ok =
            self.statistic.is_finite() || (self.statistic == f64::INFINITY && self.pvalue == 0.0);
        if p_ok && stat_ok {
            return Ok(self);
        }
        Err(FocusError::Numerical(format!(
            "the {what} gave statistic {} and p-value {}; the data may be degenerate (duplicated \
             or near-constant columns)",
            self.statistic, self.pvalue
        )))
    }
}

/// Fewest rows a test accepts.
pub const MIN_ROWS: usize = 5;
