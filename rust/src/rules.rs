//! Conditioning rules of the FOCUS sweep (the paper's conditioning sets) and the target kind.
use crate::error::{FocusError, Result};

/// Which variables are conditioned on when testing input i at t against state j at t+1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConditioningRule {
    /// FOCUS (default): Z = X_t without column i; never a t+1 variable.
    Temporal,
    /// FOCUS(-CONDITION): Z = X_t without i plus the targets at t+1 without j.
    All,
    /// Z empty: pairwise unconditional tests.
    None,
}

/// The t+1 quantity tested.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// s_{t+1} (the paper's X_{t+1}^j).
    Next,
    /// s_{t+1} - s_t.
    Delta,
}

impl std::str::FromStr for ConditioningRule {
    type Err = FocusError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "temporal" => Ok(Self::Temporal),
            "all" => Ok(Self::All),
            "none" => Ok(Self::None),
            _ => Err(FocusError::InvalidOption(format!(
                "rule must be 'temporal', 'all' or 'none', got {s:?}"
            ))),
        }
    }
}

impl std::str::FromStr for Target {
    type Err = FocusError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "next" => Ok(Self::Next),
            "delta" => Ok(Self::Delta),
            _ => Err(FocusError::InvalidOption(format!(
                "target must be 'next' or 'delta', got {s:?}"
            ))),
        }
    }
}

/// Conditioning columns for the test (input i, target j): `(inputs, targets)` where `inputs`
/// index columns of X_t (n_x of them) and `targets` index the t+1 targets (n_s of them).
pub fn conditioning_columns(
    rule: ConditioningRule,
    i: usize,
    j: usize,
    n_x: usize,
    n_s: usize,
) -> (Vec<usize>, Vec<usize>) {
    match rule {
        ConditioningRule::Temporal => ((0..n_x).filter(|&k| k != i).collect(), Vec::new()),
        ConditioningRule::All => (
            (0..n_x).filter(|&k| k != i).collect(),
            (0..n_s).filter(|&k| k != j).collect(),
        ),
        ConditioningRule::None => (Vec::new(), Vec::new()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_pick_the_right_columns() {
        assert_eq!(
            conditioning_columns(ConditioningRule::Temporal, 1, 0, 4, 3),
            (vec![0, 2, 3], vec![])
        );
        assert_eq!(
            conditioning_columns(ConditioningRule::All, 1, 2, 4, 3),
            (vec![0, 2, 3], vec![0, 1])
        );
        assert_eq!(
            conditioning_columns(ConditioningRule::None, 1, 2, 4, 3),
            (vec![], vec![])
        );
        assert!("bogus".parse::<ConditioningRule>().is_err());
        assert_eq!("delta".parse::<Target>().unwrap(), Target::Delta);
    }
}
