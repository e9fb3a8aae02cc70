//! Behaviour of the public API: causal motifs, invariances, thread-count bit-identity,
//! seeded spectral nulls, the shared sweep against single tests, subsample votes, errors.
use faer::Mat;
use focus_rs::{
    check_memory, discover, kci_test, CiTest, ConditioningRule, DiscoverOptions, FocusError,
    KciOptions, NullDistribution, ThresholdRule, WidthRule,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::AtomicBool;

fn reference(null: NullDistribution) -> KciOptions {
    KciOptions {
        width: WidthRule::Empirical,
        null,
        epsilon: 1e-3,
        seed: 0,
        exact_reference: false,
    }
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Sum of 12 uniforms - 6: close enough to a standard normal for test data.
    (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0
}

fn col(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), 1, |r, _| v[r])
}

fn p(x: &Mat<f64>, y: &Mat<f64>, z: Option<&Mat<f64>>) -> f64 {
    kci_test(
        x.as_ref(),
        y.as_ref(),
        z.map(|z| z.as_ref()),
        &reference(NullDistribution::Gamma),
    )
    .unwrap()
    .pvalue
}

#[test]
fn chain_fork_and_collider() {
    let n = 300;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // chain x -> m -> y
    let x: Vec<f64> = (0..n).map(|_| gauss(&mut rng)).collect();
    let m: Vec<f64> = x
        .iter()
        .map(|v| (1.2 * v).sin() * 2.0 + 0.3 * gauss(&mut rng))
        .collect();
    let y: Vec<f64> = m
        .iter()
        .map(|v| v * v * 0.5 + 0.3 * gauss(&mut rng))
        .collect();
    let (x, m, y) = (col(&x), col(&m), col(&y));
    assert!(p(&x, &y, None) < 1e-3, "chain ends are dependent");
    assert!(
        p(&x, &y, Some(&m)) > 0.01,
        "chain ends are independent given the middle"
    );
    // fork x <- c -> y
    let c: Vec<f64> = (0..n).map(|_| gauss(&mut rng)).collect();
    let x: Vec<f64> = c
        .iter()
        .map(|v| v.tanh() * 2.0 + 0.3 * gauss(&mut rng))
        .collect();
    let y: Vec<f64> = c
        .iter()
        .map(|v| (0.8 * v).cos() * 2.0 + 0.5 * v + 0.3 * gauss(&mut rng))
        .collect();
    let (x, c, y) = (col(&x), col(&c), col(&y));
    assert!(p(&x, &y, None) < 1e-3, "fork children are dependent");
    assert!(
        p(&x, &y, Some(&c)) > 0.01,
        "fork children are independent given the parent"
    );
    // collider x -> c <- y
    let x: Vec<f64> = (0..n).map(|_| gauss(&mut rng)).collect();
    let y: Vec<f64> = (0..n).map(|_| gauss(&mut rng)).collect();
    let c: Vec<f64> = x
        .iter()
        .zip(&y)
        .map(|(a, b)| a + b + 0.2 * gauss(&mut rng))
        .collect();
    let (x, y, c) = (col(&x), col(&y), col(&c));
    assert!(p(&x, &y, None) > 0.01, "collider parents are independent");
    assert!(
        p(&x, &y, Some(&c)) < 1e-3,
        "collider parents are dependent given the child"
    );
}

#[test]
fn invariant_to_row_permutation_and_column_scaling() {
    let n = 250;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let z = Mat::from_fn(n, 2, |_, _| gauss(&mut rng));
    let x = Mat::from_fn(n, 1, |r, _| {
        (z[(r, 0)] + z[(r, 1)]).sin() + 0.3 * gauss(&mut rng)
    });
    let y = Mat::from_fn(n, 1, |r, _| {
        z[(r, 0)] * 0.5 + 0.2 * x[(r, 0)] + 0.3 * gauss(&mut rng)
    });
    let o = reference(NullDistribution::Gamma);
    let base = kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &o).unwrap();
    let perm: Vec<usize> = (0..n).map(|r| (r * 101 + 7) % n).collect();
    let pm = |m: &Mat<f64>| Mat::from_fn(n, m.ncols(), |r, c| m[(perm[r], c)]);
    let permuted = kci_test(pm(&x).as_ref(), pm(&y).as_ref(), Some(pm(&z).as_ref()), &o).unwrap();
    assert!((permuted.statistic - base.statistic).abs() <= 1e-9 * base.statistic.abs());
    assert!((permuted.pvalue - base.pvalue).abs() <= 1e-9);
    let zs = Mat::from_fn(n, 2, |r, c| z[(r, c)] * [3.7, 0.01][c] + 5.0);
    let xs = Mat::from_fn(n, 1, |r, _| -20.0 * x[(r, 0)]);
    let scaled = kci_test(xs.as_ref(), y.as_ref(), Some(zs.as_ref()), &o).unwrap();
    assert!((scaled.statistic - base.statistic).abs() <= 1e-8 * base.statistic.abs());
    assert!((scaled.pvalue - base.pvalue).abs() <= 1e-8);
}

#[test]
fn spectral_null_is_seeded_and_close_to_gamma() {
    let n = 200;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let z = Mat::from_fn(n, 1, |_, _| gauss(&mut rng));
    let x = Mat::from_fn(n, 1, |r, _| z[(r, 0)].sin() + 0.5 * gauss(&mut rng));
    let y = Mat::from_fn(n, 1, |r, _| {
        z[(r, 0)].cos() + 0.5 * gauss(&mut rng) + 0.15 * x[(r, 0)]
    });
    for zz in [None, Some(z.as_ref())] {
        let spec = |seed| {
            let mut o = reference(NullDistribution::Spectral { samples: 4000 });
            o.seed = seed;
            kci_test(x.as_ref(), y.as_ref(), zz, &o).unwrap().pvalue
        };
        let g = kci_test(
            x.as_ref(),
            y.as_ref(),
            zz,
            &reference(NullDistribution::Gamma),
        )
        .unwrap()
        .pvalue;
        let (a, b, c) = (spec(3), spec(3), spec(4));
        assert_eq!(a, b, "same seed, same p");
        assert!(a != c || a == 0.0 || a == 1.0, "another seed, other draws");
        assert!((a - g).abs() < 0.05, "spectral {a} vs gamma {g}");
    }
}

/// Three states, one action: s'_0 <- s_0, a; s'_1 <- s_1, s_0; s'_2 <- s_2, s_1.
fn toy(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>, Vec<bool>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = Mat::from_fn(n, 3, |_, _| gauss(&mut rng));
    let a = Mat::from_fn(n, 1, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let next = Mat::from_fn(n, 3, |r, c| {
        let parent = if c == 0 {
            2.0 * a[(r, 0)]
        } else {
            1.5 * (s[(r, c - 1)]).sin() * 1.5
        };
        0.6 * s[(r, c)] + parent + 0.2 * gauss(&mut rng)
    });
    let mut truth = vec![false; 4 * 3];
    for c in 0..3 {
        truth[c * 3 + c] = true;
        let parent = if c == 0 { 3 } else { c - 1 };
        truth[parent * 3 + c] = true;
    }
    (s, a, next, truth)
}

/// `discover` with no cancellation and no progress callback.
fn discover_plain(
    s: faer::MatRef<'_, f64>,
    a: faer::MatRef<'_, f64>,
    next: faer::MatRef<'_, f64>,
    opts: &DiscoverOptions,
) -> focus_rs::Result<focus_rs::Structure> {
    discover(s, a, next, opts, &AtomicBool::new(false), &|_, _| {})
}

/// Input i of the temporal rule and its conditioning set (every other input), as columns.
fn input_and_rest(s: &Mat<f64>, a: &Mat<f64>, i: usize) -> (Mat<f64>, Mat<f64>) {
    let (n, n_s, n_x) = (s.nrows(), s.ncols(), s.ncols() + a.ncols());
    let col = |r: usize, c: usize| if c < n_s { s[(r, c)] } else { a[(r, c - n_s)] };
    let others: Vec<usize> = (0..n_x).filter(|&c| c != i).collect();
    let z = Mat::from_fn(n, n_x - 1, |r, c| col(r, others[c]));
    (Mat::from_fn(n, 1, |r, _| col(r, i)), z)
}

fn run(n_jobs: usize, opts: &DiscoverOptions, n: usize) -> focus_rs::Structure {
    let (s, a, next, _) = toy(n, 21);
    let o = DiscoverOptions {
        n_jobs: Some(n_jobs),
        ..opts.clone()
    };
    discover_plain(s.as_ref(), a.as_ref(), next.as_ref(), &o).unwrap()
}

#[test]
fn thread_count_gives_bit_identical_results() {
    for (test, rule) in [
        (
            CiTest::Kci(reference(NullDistribution::Spectral { samples: 300 })),
            ConditioningRule::Temporal,
        ),
        (
            CiTest::Kci(reference(NullDistribution::Gamma)),
            ConditioningRule::All,
        ),
        (CiTest::FisherZ, ConditioningRule::Temporal),
    ] {
        let o = DiscoverOptions {
            test,
            rule,
            threshold: ThresholdRule::Alpha(0.01),
            ..DiscoverOptions::default()
        };
        let one = run(1, &o, 160);
        let two = run(2, &o, 160);
        assert_eq!(
            one.pvalues.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            two.pvalues.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(one, two);
    }
}

/// n = 600 spans three blocks of a test's parallel products (column blocks of the solves, row
/// blocks of R K R): one test and a sweep must not depend on the pool size either.
#[test]
fn tests_past_one_parallel_block_are_thread_count_independent() {
    let (s, a, next, _) = toy(600, 5);
    let (x, z) = input_and_rest(&s, &a, 1);
    let y = Mat::from_fn(600, 1, |r, _| next[(r, 2)]);
    let on = |threads: usize| {
        focus_rs::batch::worker_pool(threads).unwrap().install(|| {
            kci_test(
                x.as_ref(),
                y.as_ref(),
                Some(z.as_ref()),
                &reference(NullDistribution::Gamma),
            )
            .unwrap()
        })
    };
    let (one, two) = (on(1), on(2));
    assert_eq!(one.pvalue.to_bits(), two.pvalue.to_bits());
    assert_eq!(one.statistic.to_bits(), two.statistic.to_bits());
    let o = DiscoverOptions {
        test: CiTest::Kci(reference(NullDistribution::Gamma)),
        threshold: ThresholdRule::Alpha(0.01),
        ..DiscoverOptions::default()
    };
    assert_eq!(run(1, &o, 600), run(2, &o, 600));
}

/// The temporal sweep of (s, a) -> next at alpha 0.01 on 2 threads, with every cell checked
/// against the single conditional test of x_i on next_j given the other inputs.
fn sweep_matches_single_tests(
    s: &Mat<f64>,
    a: &Mat<f64>,
    next: &Mat<f64>,
    k: &KciOptions,
) -> focus_rs::Structure {
    let o = DiscoverOptions {
        test: CiTest::Kci(k.clone()),
        threshold: ThresholdRule::Alpha(0.01),
        n_jobs: Some(2),
        ..DiscoverOptions::default()
    };
    let st = discover_plain(s.as_ref(), a.as_ref(), next.as_ref(), &o).unwrap();
    let (n, n_s, n_x) = (s.nrows(), s.ncols(), s.ncols() + a.ncols());
    for i in 0..n_x {
        let (xi, z) = input_and_rest(s, a, i);
        for j in 0..n_s {
            let yj = Mat::from_fn(n, 1, |r, _| next[(r, j)]);
            let single = kci_test(xi.as_ref(), yj.as_ref(), Some(z.as_ref()), k).unwrap();
            let swept = st.pvalues[i * n_s + j];
            assert!(
                (single.pvalue - swept).abs() <= 1e-9,
                "cell ({i},{j}): {swept} vs {}",
                single.pvalue
            );
        }
    }
    st
}

#[test]
fn shared_temporal_sweep_equals_single_tests_and_finds_the_graph() {
    let n = 300;
    let (s, a, next, truth) = toy(n, 21);
    let st = sweep_matches_single_tests(&s, &a, &next, &reference(NullDistribution::Gamma));
    assert_eq!((st.n_inputs, st.n_outputs, st.samples_used), (4, 3, n));
    let correct = st.mask.iter().zip(&truth).filter(|(a, b)| a == b).count();
    assert!(
        correct >= 11,
        "structure accuracy {correct}/12, mask {:?}",
        st.mask
    );
}

#[test]
fn subsample_votes() {
    let o = DiscoverOptions {
        test: CiTest::Kci(reference(NullDistribution::Gamma)),
        threshold: ThresholdRule::Alpha(0.01),
        max_samples: 120,
        repeats: 3,
        ..DiscoverOptions::default()
    };
    let st = run(2, &o, 400);
    assert_eq!(st.samples_used, 120);
    assert_eq!(st.repeat_pvalues.len(), 3);
    assert_eq!(st.repeat_thresholds, vec![0.01; 3]);
    for k in 0..12 {
        let votes = st.repeat_pvalues.iter().filter(|p| p[k] <= 0.01).count();
        assert_eq!(st.edge_frequency[k], votes as f64 / 3.0);
        assert_eq!(st.mask[k], votes >= 2);
        let mut v: Vec<f64> = st.repeat_pvalues.iter().map(|p| p[k]).collect();
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        assert_eq!(st.pvalues[k], v[1]);
    }
    // The repeats are different subsamples.
    assert_ne!(st.repeat_pvalues[0], st.repeat_pvalues[1]);
}

#[test]
fn errors_and_constant_columns() {
    let n = 50;
    let x = Mat::from_fn(n, 1, |r, _| r as f64);
    let mut y = Mat::from_fn(n, 1, |r, _| ((r * 7) % 11) as f64);
    let o = reference(NullDistribution::Gamma);
    let c = Mat::from_fn(n, 1, |_, _| 4.0);
    let r = kci_test(c.as_ref(), y.as_ref(), Some(x.as_ref()), &o).unwrap();
    assert_eq!((r.statistic, r.pvalue), (0.0, 1.0));
    // A constant z column is dropped under the median, manual and GP rules: the test is then
    // the unconditional one. The empirical (parity) rule keeps it, as the reference: a
    // conditional test whose regression on z is the identity up to epsilon.
    for width in [WidthRule::Median, WidthRule::Manual(0.8), WidthRule::Auto] {
        let ow = KciOptions { width, ..o.clone() };
        let un = kci_test(x.as_ref(), y.as_ref(), None, &ow).unwrap();
        assert_eq!(
            kci_test(x.as_ref(), y.as_ref(), Some(c.as_ref()), &ow).unwrap(),
            un
        );
    }
    let kept = kci_test(x.as_ref(), y.as_ref(), Some(c.as_ref()), &o).unwrap();
    assert_ne!(kept, kci_test(x.as_ref(), y.as_ref(), None, &o).unwrap());
    assert!(kept.statistic > 0.0 && (0.0..=1.0).contains(&kept.pvalue));
    y[(7, 0)] = f64::NAN;
    match kci_test(x.as_ref(), y.as_ref(), None, &o) {
        Err(FocusError::InvalidInput(m)) => assert!(
            m.contains("y") && m.contains("row 7") && m.contains("column 0"),
            "{m}"
        ),
        other => panic!("expected InvalidInput, got {other:?}"),
    }
    let short = Mat::from_fn(n - 1, 1, |r, _| r as f64);
    assert!(matches!(
        kci_test(x.as_ref(), short.as_ref(), None, &o),
        Err(FocusError::InvalidInput(_))
    ));
    let bad = KciOptions {
        epsilon: -1.0,
        ..o.clone()
    };
    assert!(
        matches!(kci_test(x.as_ref(), x.as_ref(), None, &bad), Err(FocusError::InvalidOption(m)) if m.contains("epsilon"))
    );
    match check_memory(1_000_000, 6) {
        Err(FocusError::TooLarge(m)) => {
            assert!(m.contains("max_samples") && m.contains("GiB"), "{m}")
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    assert!(check_memory(100, 6).is_ok());
    // Cancellation.
    let (s, a, next, _) = toy(100, 1);
    let cancel = AtomicBool::new(true);
    let r = discover(
        s.as_ref(),
        a.as_ref(),
        next.as_ref(),
        &DiscoverOptions::default(),
        &cancel,
        &|_, _| {},
    );
    assert_eq!(r.unwrap_err(), FocusError::Interrupted);
    // Wrong width of next_states.
    let r = discover_plain(
        s.as_ref(),
        a.as_ref(),
        s.subcols(0, 2),
        &DiscoverOptions::default(),
    );
    assert!(matches!(r, Err(FocusError::InvalidInput(m)) if m.contains("next_states")));
    // Autonomous system: zero action columns.
    let none = Mat::<f64>::zeros(100, 0);
    let st = discover_plain(
        s.as_ref(),
        none.as_ref(),
        next.as_ref(),
        &DiscoverOptions::default(),
    )
    .unwrap();
    assert_eq!((st.n_inputs, st.n_outputs), (3, 3));
}

#[test]
fn subtract_own_state_tests_the_difference_off_the_diagonal() {
    let n = 200;
    let (s, a, next, _) = toy(n, 4);
    let k = reference(NullDistribution::Gamma);
    let o = DiscoverOptions {
        test: CiTest::Kci(k.clone()),
        threshold: ThresholdRule::Alpha(0.01),
        subtract_own_state: true,
        ..DiscoverOptions::default()
    };
    let st = discover_plain(s.as_ref(), a.as_ref(), next.as_ref(), &o).unwrap();
    for (i, j) in [(1usize, 2usize), (3, 0), (2, 2)] {
        let (xi, z) = input_and_rest(&s, &a, i);
        let y = Mat::from_fn(n, 1, |r, _| {
            if i != j {
                next[(r, j)] - s[(r, j)]
            } else {
                next[(r, j)]
            }
        });
        let single = kci_test(xi.as_ref(), y.as_ref(), Some(z.as_ref()), &k).unwrap();
        assert!(
            (single.pvalue - st.pvalues[i * 3 + j]).abs() <= 1e-9,
            "cell ({i},{j})"
        );
    }
    let bad = DiscoverOptions {
        rule: ConditioningRule::None,
        ..o
    };
    let r = discover_plain(s.as_ref(), a.as_ref(), next.as_ref(), &bad);
    assert!(matches!(r, Err(FocusError::InvalidOption(m)) if m.contains("subtract_own_state")));
}

#[test]
fn gp_sweep_equals_single_gp_tests() {
    let n = 80;
    let (s, a, next, _) = toy(n, 6);
    let s = s.subcols(0, 2).to_owned();
    let next = next.subcols(0, 2).to_owned();
    let k = KciOptions {
        width: WidthRule::Gp(focus_rs::GpOptions::default()),
        ..reference(NullDistribution::Gamma)
    };
    sweep_matches_single_tests(&s, &a, &next, &k);
}
