//! Parity with causal-learn 0.1.4.8 (`KCI_UInd` / `KCI_CInd`, default arguments) on seeded data
//! regenerated here bit-for-bit; expected values from rust/tests/data/make_parity_fixture.py.
use faer::Mat;
use focus_rs::{kci_test, KciOptions, NullDistribution, WidthRule};

struct SplitMix(u64);
impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

fn make_case(
    seed: u64,
    n: usize,
    dx: usize,
    dy: usize,
    dz: usize,
    dependent: bool,
) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut g = SplitMix(seed);
    let (mut x, mut y, mut z) = (Mat::zeros(n, dx), Mat::zeros(n, dy), Mat::zeros(n, dz));
    for r in 0..n {
        for c in 0..dz {
            z[(r, c)] = 2.0 * g.uniform() - 1.0;
        }
        // Python's sum() adds left to right starting from 0.
        let zs = (0..dz).fold(0.0, |acc, c| acc + z[(r, c)]);
        let ex: Vec<f64> = (0..dx).map(|_| g.uniform() - 0.5).collect();
        let ey: Vec<f64> = (0..dy).map(|_| g.uniform() - 0.5).collect();
        for c in 0..dx {
            x[(r, c)] = (1.3 * zs + c as f64).sin() + 0.5 * ex[c];
        }
        for c in 0..dy {
            y[(r, c)] = (0.9 * zs - c as f64).cos()
                + 0.5 * ey[c]
                + if dependent { 0.25 * ex[0] } else { 0.0 };
        }
    }
    (x, y, z)
}

/// One fixture line: (seed, n, d_x, d_y, d_z, dependent, statistic, p-value).
type ParityCase = (u64, usize, usize, usize, usize, bool, f64, f64);

fn cases() -> Vec<ParityCase> {
    include_str!("data/parity_fixture.txt")
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].parse().unwrap(),
                f[4].parse().unwrap(),
                f[5] == "1",
                f[6].parse().unwrap(),
                f[7].parse().unwrap(),
            )
        })
        .collect()
}

fn run(exact: bool) {
    let all = cases();
    assert_eq!(all.len(), 10);
    for (seed, n, dx, dy, dz, dep, stat_ref, p_ref) in all {
        let (x, y, z) = make_case(seed, n, dx, dy, dz, dep);
        let opts = KciOptions {
            width: WidthRule::Empirical,
            null: NullDistribution::Gamma,
            epsilon: 1e-3,
            seed: 0,
            exact_reference: exact,
        };
        let zr = (dz > 0).then(|| z.as_ref());
        let r = kci_test(x.as_ref(), y.as_ref(), zr, &opts).unwrap();
        let rel = (r.statistic - stat_ref).abs() / stat_ref.abs();
        eprintln!("case {seed} n={n} dz={dz} exact={exact}: stat {} vs {stat_ref} (rel {rel:.1e}), p {} vs {p_ref}", r.statistic, r.pvalue);
        assert!(
            rel < 1e-6,
            "case {seed}: statistic {} vs reference {stat_ref}",
            r.statistic
        );
        assert!(
            (r.pvalue - p_ref).abs() < 1e-3,
            "case {seed}: p {} vs reference {p_ref}",
            r.pvalue
        );
    }
}

#[test]
fn parity_with_causal_learn_exact_reference_path() {
    run(true);
}

#[test]
fn parity_with_causal_learn_fast_path() {
    run(false);
}
