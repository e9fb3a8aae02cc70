//! p-value threshold rules: edge (i, j) exists iff `G_p[i, j] <= p*`.
use crate::error::{FocusError, Result};

/// How p* is chosen from the whole p-value matrix of a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ThresholdRule {
    /// The paper's rule, exactly as written: sort ascending, p_1 <= ... <= p_n
    /// (1-based), i* = argmax over i in 1..n-1 of (p_{i+1} / (i + 1) - p_i / i), p* = p_{i*}.
    /// Ties: the FIRST (smallest) maximising i. All p-values equal: the differences
    /// -p/(i(i+1)) grow with i, so i* = n - 1 and every edge is kept. n = 1: p* = p_1
    /// (no gap exists; consistent with the all-equal case, the single edge is kept).
    Gap,
    /// Fixed level: p* = alpha, 0 < alpha < 1.
    Alpha(f64),
    /// Benjamini-Hochberg at false-discovery rate q (0 < q < 1): p* = p_(k) for the largest k
    /// with p_(k) <= k q / n; p* = 0 when there is no such k (then all p > 0 and no edge is kept).
    Fdr(f64),
    /// The project default, resolved to [`AUTO_THRESHOLD`].
    Auto,
}

/// What `ThresholdRule::Auto` means: alpha 0.01, best or tied best on structure accuracy in every
/// measured system and kernel width (benches/RESULTS.md: vehicle, chain and car at n = 800 with
/// both widths, and the car's Table 1 with `gp` at n = 1000 and 2000); the paper's gap rule is
/// worst everywhere.
pub const AUTO_THRESHOLD: ThresholdRule = ThresholdRule::Alpha(0.01);

impl ThresholdRule {
    /// `Auto` replaced by the rule it stands for; the others unchanged.
    pub fn resolved(&self) -> ThresholdRule {
        match self {
            ThresholdRule::Auto => AUTO_THRESHOLD,
            other => *other,
        }
    }

    /// Validates the level of `Alpha` / `Fdr`.
    pub fn validate(&self) -> Result<()> {
        match self.resolved() {
            ThresholdRule::Alpha(a) if !(a > 0.0 && a < 1.0) => Err(FocusError::InvalidOption(
                format!("threshold alpha must be in (0, 1), got {a}"),
            )),
            ThresholdRule::Fdr(q) if !(q > 0.0 && q < 1.0) => Err(FocusError::InvalidOption(
                format!("threshold fdr level must be in (0, 1), got {q}"),
            )),
            _ => Ok(()),
        }
    }
}

/// p* for a list of p-values (any order). Errors on an empty list, on p-values that are NaN
/// or outside [0, 1], and on invalid levels.
pub fn choose_threshold(pvalues: &[f64], rule: &ThresholdRule) -> Result<f64> {
    rule.validate()?;
    if pvalues.is_empty() {
        return Err(FocusError::InvalidInput(
            "pvalues: empty list, cannot choose a threshold".into(),
        ));
    }
    if let Some((k, p)) = pvalues
        .iter()
        .enumerate()
        .find(|(_, p)| !(**p >= 0.0 && **p <= 1.0))
    {
        return Err(FocusError::InvalidInput(format!(
            "pvalues[{k}] = {p} is not a probability in [0, 1]"
        )));
    }
    let mut sorted = pvalues.to_vec();
    sorted.sort_by(|a, b| a.partial_cmp(b).expect("finite values"));
    let n = sorted.len();
    Ok(match rule.resolved() {
        ThresholdRule::Alpha(a) => a,
        ThresholdRule::Gap => {
            if n == 1 {
                sorted[0]
            } else {
                // 1-based i in 1..=n-1  <->  0-based index i-1.
                let mut best_i = 1usize;
                let mut best = f64::NEG_INFINITY;
                for i in 1..n {
                    let score = sorted[i] / (i + 1) as f64 - sorted[i - 1] / i as f64;
                    if score > best {
                        best = score;
                        best_i = i;
                    }
                }
                sorted[best_i - 1]
            }
        }
        ThresholdRule::Fdr(q) => {
            let mut p_star = 0.0;
            for (k0, &p) in sorted.iter().enumerate() {
                if p <= (k0 + 1) as f64 * q / n as f64 {
                    p_star = p;
                }
            }
            p_star
        }
        ThresholdRule::Auto => unreachable!("resolved above"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gap_rule_on_hand_made_list() {
        // sorted: 0.001 0.002 0.003 0.5 0.6 0.7 ; scores i=1..5:
        // 0.002/2-0.001=0, 0.003/3-0.001=0, 0.5/4-0.001=0.124, 0.6/5-0.125=-0.005, 0.7/6-0.12=-0.003
        let p = [0.6, 0.001, 0.5, 0.003, 0.7, 0.002];
        assert_eq!(choose_threshold(&p, &ThresholdRule::Gap).unwrap(), 0.003);
    }

    #[test]
    fn gap_rule_ties_take_first_maximiser() {
        // sorted 0.1 0.2 0.3: scores i=1: 0.2/2-0.1 = 0, i=2: 0.3/3-0.1 = 0 -> tie, first (i=1).
        let p = [0.3, 0.1, 0.2];
        assert_eq!(choose_threshold(&p, &ThresholdRule::Gap).unwrap(), 0.1);
    }

    #[test]
    fn gap_rule_degenerate_lists() {
        assert_eq!(
            choose_threshold(&[0.4; 5], &ThresholdRule::Gap).unwrap(),
            0.4
        );
        assert_eq!(
            choose_threshold(&[0.25], &ThresholdRule::Gap).unwrap(),
            0.25
        );
        assert!(matches!(
            choose_threshold(&[], &ThresholdRule::Gap),
            Err(FocusError::InvalidInput(_))
        ));
        assert!(matches!(
            choose_threshold(&[0.1, f64::NAN], &ThresholdRule::Gap),
            Err(FocusError::InvalidInput(_))
        ));
    }

    #[test]
    fn alpha_and_fdr_rules() {
        let p = [
            0.001, 0.008, 0.039, 0.041, 0.042, 0.06, 0.074, 0.205, 0.212, 0.216,
        ];
        assert_eq!(
            choose_threshold(&p, &ThresholdRule::Alpha(0.05)).unwrap(),
            0.05
        );
        // BH at q=0.05, n=10: k q / n = 0.005 k; p_(1)=0.001<=0.005, p_(2)=0.008<=0.01, p_(3)=0.039>0.015.
        assert_eq!(
            choose_threshold(&p, &ThresholdRule::Fdr(0.05)).unwrap(),
            0.008
        );
        // Nothing passes: p* = 0 keeps no edge.
        assert_eq!(
            choose_threshold(&[0.5, 0.9], &ThresholdRule::Fdr(0.05)).unwrap(),
            0.0
        );
        assert!(matches!(
            choose_threshold(&p, &ThresholdRule::Alpha(1.5)),
            Err(FocusError::InvalidOption(_))
        ));
        assert!(matches!(
            choose_threshold(&p, &ThresholdRule::Fdr(0.0)),
            Err(FocusError::InvalidOption(_))
        ));
        assert_eq!(choose_threshold(&p, &ThresholdRule::Auto).unwrap(), 0.01);
    }
}
