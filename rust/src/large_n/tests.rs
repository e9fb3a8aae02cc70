use super::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

fn system(n: usize, dependence: f64, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let z = Mat::from_fn(n, 2, |_, _| rng.random::<f64>() * 4.0 - 2.0);
    let x = Mat::from_fn(n, 1, |r, _| {
        z[(r, 0)].sin()
            + 0.5 * {
                let g: f64 = StandardNormal.sample(&mut rng);
                g
            }
    });
    let y = Mat::from_fn(n, 1, |r, _| {
        z[(r, 1)].tanh()
            + dependence * x[(r, 0)]
            + 0.5 * {
                let g: f64 = StandardNormal.sample(&mut rng);
                g
            }
    });
    (x, y, z)
}

#[test]
fn block_test_is_bit_identical_for_any_thread_count() {
    let (x, y, z) = system(1600, 0.0, 1);
    let opts = BlockOptions::new(100, 3);
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| block_kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap())
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    assert_eq!(one.1, 16);
}

#[test]
fn block_test_detects_dependence_and_accepts_the_null() {
    let opts = BlockOptions::new(100, 0);
    let (x, y, z) = system(2000, 0.3, 2);
    let (dep, _) = block_kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap();
    assert!(dep.test.pvalue < 1e-4, "{dep:?}");
    let (x, y, z) = system(2000, 0.0, 2);
    let (ind, _) = block_kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap();
    assert!(ind.test.pvalue > 0.01, "{ind:?}");
}

#[test]
fn too_few_blocks_is_an_option_error() {
    let (x, y, z) = system(300, 0.0, 2);
    let err = block_kci_test(
        x.as_ref(),
        y.as_ref(),
        Some(z.as_ref()),
        &BlockOptions::new(100, 0),
    )
    .unwrap_err();
    assert!(
        matches!(err, FocusError::InvalidOption(ref m) if m.contains("block_size")),
        "{err}"
    );
}

#[test]
fn fits_round_trip_through_their_encoding() {
    let fit = SideFit {
        hyper: GpHyper {
            lengthscales: vec![0.5, 2.0, 1.5],
            signal_variance: 1.3,
            noise_variance: 0.01,
        },
        index: Some(IndexMap {
            coef: vec![0.1, -0.7],
            mean: 0.2,
            sd: 1.1,
        }),
    };
    assert_eq!(SideFit::decode(&fit.encode()).unwrap(), fit);
    let plain = SideFit {
        index: None,
        ..fit.clone()
    };
    assert_eq!(SideFit::decode(&plain.encode()).unwrap(), plain);
    assert!(SideFit::decode(&[3.0, 1.0]).is_err());
    assert!(SideFit::decode(&[f64::NAN; 9]).is_err());
}

#[test]
fn inflation_is_one_for_independent_blocks_and_large_for_correlated_ones() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let iid: Vec<[f64; 3]> = (0..400)
        .map(|_| {
            [
                10.0 + {
                    let g: f64 = StandardNormal.sample(&mut rng);
                    g
                },
                10.0,
                1.0,
            ]
        })
        .collect();
    assert!(serial_inflation(&iid) < 1.3, "{}", serial_inflation(&iid));
    let mut v = 0.0f64;
    let ar: Vec<[f64; 3]> = (0..400)
        .map(|_| {
            v = 0.8 * v
                + 0.6 * {
                    let g: f64 = StandardNormal.sample(&mut rng);
                    g
                };
            [10.0 + v, 10.0, 1.0]
        })
        .collect();
    // Long-run variance of an AR(1) with coefficient 0.8: (1 + 0.8) / (1 - 0.8) = 9.
    let f = serial_inflation(&ar);
    assert!(f > 4.0, "{f}");
    // A shift of every block (a true dependence) is not serial correlation.
    let shifted: Vec<[f64; 3]> = iid.iter().map(|m| [m[0] + 5.0, m[1], m[2]]).collect();
    assert!((serial_inflation(&shifted) - serial_inflation(&iid)).abs() < 1e-9);
}

mod residual_route {
    use super::super::residual::*;
    use super::*;

    fn ar_products(n: usize, phi: f64, seed: u64) -> Mat<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut a, mut b) = (0.0f64, 0.0f64);
        let scale = (1.0 - phi * phi).sqrt();
        Mat::from_fn(n, 1, |_, _| {
            let (ga, gb): (f64, f64) = (
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            a = phi * a + scale * ga;
            b = phi * b + scale * gb;
            a * b
        })
    }

    #[test]
    fn residual_test_is_bit_identical_for_any_thread_count() {
        let (x, y, z) = system(3000, 0.0, 1);
        let opts = ResidualOptions::new(3);
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| residual_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap())
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
        assert_eq!(one.batches, 50);
    }

    #[test]
    fn the_fast_nystrom_passes_agree_with_the_reference() {
        // The vectorised exponential and the Gram's lower triangle change rounding only: the
        // residuals agree to 1e-9 of their scale, so the statistic and p agree to 1e-7.
        let (x, y, z) = system(6000, 0.1, 4);
        let reference = ResidualOptions {
            exact_reference: true,
            ..ResidualOptions::new(5)
        };
        let fast = ResidualOptions::new(5);
        let side = |o: &ResidualOptions| side_residuals(x.as_ref(), z.as_ref(), o, 0).unwrap();
        let (r, f) = (side(&reference), side(&fast));
        assert_eq!(r.features, f.features);
        let scale = (0..r.resid.nrows())
            .map(|t| r.resid[(t, 0)].abs())
            .fold(0.0, f64::max);
        let worst = (0..r.resid.nrows())
            .flat_map(|t| (0..r.resid.ncols()).map(move |c| (t, c)))
            .map(|(t, c)| (r.resid[(t, c)] - f.resid[(t, c)]).abs())
            .fold(0.0, f64::max);
        assert!(
            worst > 0.0 || scale == 0.0,
            "the fast pass ran the reference"
        );
        assert!(
            worst <= 1e-9 * scale,
            "largest residual difference {worst:e} of {scale:e}"
        );
        let test = |o: &ResidualOptions| {
            residual_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), o).unwrap()
        };
        let (tr, tf) = (test(&reference), test(&fast));
        assert_eq!((tr.batches, tr.dof), (tf.batches, tf.dof));
        assert!(
            (tr.statistic - tf.statistic).abs() <= 1e-7 * tr.statistic.abs(),
            "{tr:?} {tf:?}"
        );
        assert!(
            (tr.pvalue - tf.pvalue).abs() <= 1e-7 * tr.pvalue.max(1e-300),
            "{tr:?} {tf:?}"
        );
    }

    #[test]
    fn residual_test_detects_dependence_and_accepts_the_null() {
        let opts = ResidualOptions::new(0);
        let (x, y, z) = system(3000, 0.3, 2);
        let dep = residual_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap();
        assert!(dep.pvalue < 1e-4, "{dep:?}");
        let (x, y, z) = system(3000, 0.0, 2);
        let ind = residual_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap();
        assert!(ind.pvalue > 0.01, "{ind:?}");
    }

    #[test]
    fn too_few_rows_is_an_option_error() {
        let (x, y, z) = system(400, 0.0, 2);
        let err = residual_test(
            x.as_ref(),
            y.as_ref(),
            Some(z.as_ref()),
            &ResidualOptions::new(0),
        )
        .unwrap_err();
        assert!(
            matches!(err, FocusError::InvalidOption(ref m) if m.contains("residual route")),
            "{err}"
        );
    }

    #[test]
    fn f_survival_matches_statrs_fisher_snedecor() {
        use statrs::distribution::{ContinuousCDF, FisherSnedecor};
        for &(f, d1, d2) in &[
            (0.5, 4.0, 40.0),
            (2.6, 4.0, 46.0),
            (9.0, 1.0, 10.0),
            (30.0, 9.0, 11.0),
        ] {
            let want = 1.0 - FisherSnedecor::new(d1, d2).unwrap().cdf(f);
            assert!(
                (f_survival(f, d1, d2) - want).abs() < 1e-10,
                "{f} {d1} {d2}"
            );
        }
        assert_eq!(f_survival(0.0, 2.0, 5.0), 1.0);
        assert_eq!(f_survival(f64::NAN, 2.0, 5.0), 1.0);
    }

    #[test]
    fn batches_lengthen_with_the_autocorrelation_time() {
        let iid = batch_hotelling(ar_products(20_000, 0.0, 5).as_ref(), 50, None).unwrap();
        assert_eq!(iid.batches, 50, "{iid:?}");
        assert!(iid.autocorr_time < 2.0, "{iid:?}");
        // Product of two AR(1) with phi = 0.98: tau = (1 + 0.9604) / (1 - 0.9604), about 49.5, so
        // 50 batches of 400 rows are too short and the ladder must halve them.
        let slow = batch_hotelling(ar_products(20_000, 0.98, 5).as_ref(), 50, None).unwrap();
        assert!(slow.autocorr_time > 20.0, "{slow:?}");
        assert!(slow.batches < 50, "{slow:?}");
        assert!(
            20_000.0 / slow.batches as f64 >= BATCH_AUTOCORR_TIMES * slow.autocorr_time
                || slow.batches <= 14
        );
    }

    /// n x 4 product-like columns: a shared standard normal g plus `spread` times independent
    /// ones (nearly collinear for a small spread), with `shift` added to column 0 only.
    fn collinear_columns(n: usize, spread: f64, shift: f64, seed: u64) -> Mat<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Mat::<f64>::zeros(n, 4);
        for t in 0..n {
            let g: f64 = StandardNormal.sample(&mut rng);
            for c in 0..4 {
                let h: f64 = StandardNormal.sample(&mut rng);
                out[(t, c)] = g + spread * h + if c == 0 { shift } else { 0.0 };
            }
        }
        out
    }

    #[test]
    fn standardised_sum_is_calibrated_on_correlated_columns() {
        // 300 nulls of four columns with pairwise correlation 0.99 and of four independent ones:
        // rejections at 0.05 within the binomial 99.9% range of each.
        for (spread, seed0) in [(0.1, 1000), (100.0, 2000)] {
            let rejected = (0..300)
                .filter(|&s| {
                    let r = collinear_columns(2000, spread, 0.0, seed0 + s);
                    batch_test(r.as_ref(), 50, None, BatchStatistic::StandardisedSum)
                        .unwrap()
                        .pvalue
                        <= 0.05
                })
                .count();
            assert!(
                (5..=28).contains(&rejected),
                "spread {spread}: {rejected} of 300"
            );
        }
    }

    #[test]
    fn standardised_sum_ignores_a_small_bias_that_hotelling_amplifies() {
        // A shift of 0.3 null sd of column 0's mean (0.3 / sqrt(n)) on nearly collinear columns:
        // Hotelling reads it along the low-variance direction column 0 - column 1 (sd 0.14 of
        // a column's), a noncentrality of about (0.3 / 0.14)^2 = 4.5 per column pair; the sum of
        // squared t statistics sees four t's with noncentrality 0.09 at most.
        let n = 4000;
        let shift = 0.3 / (n as f64).sqrt() * (1.0f64 + 0.01).sqrt();
        let (mut hot, mut sum) = (0, 0);
        for s in 0..100 {
            let r = collinear_columns(n, 0.1, shift, 3000 + s);
            hot += (batch_test(r.as_ref(), 50, None, BatchStatistic::Hotelling)
                .unwrap()
                .pvalue
                <= 0.05) as usize;
            sum += (batch_test(r.as_ref(), 50, None, BatchStatistic::StandardisedSum)
                .unwrap()
                .pvalue
                <= 0.05) as usize;
        }
        assert!(hot >= 30, "Hotelling rejected {hot} of 100");
        assert!(sum <= 12, "the standardised sum rejected {sum} of 100");
    }

    #[test]
    fn one_column_gives_the_same_t_test_for_both_statistics() {
        let r = ar_products(5_000, 0.3, 7);
        let hot = batch_test(r.as_ref(), 50, None, BatchStatistic::Hotelling).unwrap();
        let sum = batch_test(r.as_ref(), 50, None, BatchStatistic::StandardisedSum).unwrap();
        assert_eq!(hot, sum);
        assert_eq!(hot.dof, 1);
    }

    #[test]
    fn residual_test_stops_soon_after_the_cancel_flag_is_set() {
        use std::sync::atomic::{AtomicBool, Ordering};
        let (x, y, z) = system(20_000, 0.0, 4);
        let cancel = AtomicBool::new(false);
        let start = std::time::Instant::now();
        let out = std::thread::scope(|s| {
            let job = s.spawn(|| {
                residual_test_cancellable(
                    x.as_ref(),
                    y.as_ref(),
                    Some(z.as_ref()),
                    &ResidualOptions::new(0),
                    &cancel,
                )
            });
            std::thread::sleep(std::time::Duration::from_millis(300));
            cancel.store(true, Ordering::Relaxed);
            let stopped = std::time::Instant::now();
            let out = job.join().unwrap();
            (out, stopped.elapsed())
        });
        assert!(matches!(out.0, Err(FocusError::Interrupted)), "{:?}", out.0);
        assert!(
            out.1.as_secs_f64() < 1.0,
            "took {:?} after the flag (started {:?} ago)",
            out.1,
            start.elapsed()
        );
    }

    #[test]
    fn batch_hotelling_is_calibrated_on_serially_dependent_nulls() {
        // 200 AR(1) nulls with phi = 0.95: rejections at 0.05 within the binomial 99.9% range.
        let rejected = (0..200)
            .filter(|&s| {
                batch_hotelling(ar_products(5_000, 0.95, 100 + s).as_ref(), 50, None)
                    .unwrap()
                    .pvalue
                    <= 0.05
            })
            .count();
        assert!((2..=22).contains(&rejected), "{rejected} of 200");
    }

    /// Products of two AR(1) processes restarted (from their stationary law) at every episode
    /// start; episodes of `lengths` rows. Returns the products and the episode starts.
    fn episodic_ar_products(
        n: usize,
        phi: f64,
        lengths: std::ops::RangeInclusive<usize>,
        seed: u64,
    ) -> (Mat<f64>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut starts = vec![0];
        while let Some(&last) = starts.last() {
            let next = last + rng.random_range(lengths.clone());
            if next >= n {
                break;
            }
            starts.push(next);
        }
        let scale = (1.0 - phi * phi).sqrt();
        let (mut a, mut b) = (0.0f64, 0.0f64);
        let mut out = Mat::<f64>::zeros(n, 1);
        for t in 0..n {
            let (ga, gb): (f64, f64) = (
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            if starts.binary_search(&t).is_ok() {
                (a, b) = (ga, gb);
            } else {
                a = phi * a + scale * ga;
                b = phi * b + scale * gb;
            }
            out[(t, 0)] = a * b;
        }
        (out, starts)
    }

    #[test]
    fn episode_bounds_are_whole_episodes_of_nearly_equal_rows() {
        let (_, starts) = episodic_ar_products(20_000, 0.5, 100..=300, 7);
        let ends: Vec<usize> = starts.iter().skip(1).copied().chain([20_000]).collect();
        for b in [7, 20, 50, ends.len()] {
            let bounds = episode_bounds(&ends, b);
            assert_eq!(bounds.len(), b + 1, "{b}");
            assert_eq!((bounds[0], bounds[b]), (0, 20_000));
            assert!(bounds.windows(2).all(|w| w[0] < w[1]), "{bounds:?}");
            assert!(bounds.iter().all(|t| starts.contains(t) || *t == 20_000));
            // Each batch within one episode (at most 300 rows) of an equal share.
            let share = 20_000 / b;
            assert!(
                bounds
                    .windows(2)
                    .all(|w| (w[1] - w[0]).abs_diff(share) <= 300),
                "{b}: {bounds:?}"
            );
        }
    }

    #[test]
    fn batches_of_whole_episodes_are_calibrated_under_strong_serial_dependence() {
        // AR(1) with phi = 0.995 inside 8-12 episodes of 400-600 rows (the products stay
        // correlated over a whole episode): rows of different episodes are independent, so one
        // batch per episode gives an exact null without the autocorrelation ladder.
        let mut with_episodes = 0;
        for s in 0..200 {
            let (r, starts) = episodic_ar_products(5_000, 0.995, 400..=600, 300 + s);
            let ep = batch_hotelling(r.as_ref(), 50, Some(&starts)).unwrap();
            assert_eq!(ep.batches, starts.len(), "{ep:?}");
            with_episodes += (ep.pvalue <= 0.05) as usize;
        }
        assert!((2..=22).contains(&with_episodes), "{with_episodes} of 200");
    }

    #[test]
    fn malformed_episode_starts_are_an_input_error() {
        let (x, y, z) = system(3000, 0.0, 1);
        for starts in [vec![5, 10], vec![0, 10, 10], vec![0, 3000]] {
            let mut opts = ResidualOptions::new(0);
            opts.episode_starts = Some(starts.clone());
            let err = residual_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap_err();
            assert!(
                matches!(err, FocusError::InvalidInput(ref m) if m.contains("episode_starts")),
                "{starts:?}: {err}"
            );
        }
    }
}
