//! Criterion benches of the KCI core: kernels, the Cholesky factorisation of a regularised kernel
//! (faer's single call against the cancellable one in panels, n = 2000), one conditional test
//! (n = 500, 1000, 2000, |z| = 6, reference widths, Gamma null, fast path), the GP hyperparameter
//! fit of the calibrated test, and the 7 x 6 temporal sweep at n = 2000.
//! `cargo bench --bench kci_core` (a few minutes on 2 cores). Set FOCUS_BENCH_N5000=1 to add
//! n = 5000 to the factorisation and the sweep.
use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion};
use faer::Mat;
use focus_rs::conditioner::gp_targets;
use focus_rs::gp::{fit_gp_hyper, GpOptions};
use focus_rs::kernel::{center_in_place, gaussian_kernel};
use focus_rs::linalg::cholesky_in_place;
use focus_rs::{
    discover, kci_test, CiTest, DiscoverOptions, KciOptions, NullDistribution, ThresholdRule,
    WidthRule,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

fn uniform(n: usize, d: usize, seed: u64) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Mat::from_fn(n, d, |_, _| rng.random::<f64>() * 2.0 - 1.0)
}

fn reference() -> KciOptions {
    KciOptions {
        width: WidthRule::Empirical,
        null: NullDistribution::Gamma,
        epsilon: 1e-3,
        seed: 0,
        exact_reference: false,
    }
}

/// A 6-state, 1-action nonlinear chain: s'_c <- s_c and s_{c-1} (a for c = 0); 7 inputs x 6 outputs.
pub fn toy_system(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = Mat::from_fn(n, 6, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let a = Mat::from_fn(n, 1, |r, _| {
        (s[(r, 0)] + 0.5 * (rng.random::<f64>() - 0.5)).tanh()
    });
    let next = Mat::from_fn(n, 6, |r, c| {
        let noise = 0.1 * (rng.random::<f64>() - 0.5);
        let prev = if c == 0 { a[(r, 0)] } else { s[(r, c - 1)] };
        0.5 * s[(r, c)] + (1.5 * prev).sin() + noise
    });
    (s, a, next)
}

/// n = 2000, and 5000 when FOCUS_BENCH_N5000 is set.
fn large_sizes() -> Vec<usize> {
    let mut sizes = vec![2000usize];
    if std::env::var("FOCUS_BENCH_N5000").is_ok() {
        sizes.push(5000);
    }
    sizes
}

/// faer's LLT of `m` in place, one sequential call.
fn faer_llt(m: &mut Mat<f64>) {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::cholesky::llt::factor;
    let mut buf = MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
        m.nrows(),
        faer::Par::Seq,
        Default::default(),
    ));
    factor::cholesky_in_place(
        m.as_mut(),
        Default::default(),
        faer::Par::Seq,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .unwrap();
}

fn benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("kernels");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    for &n in &[1000usize, 2000] {
        let x = uniform(n, 7, 1);
        g.bench_with_input(BenchmarkId::new("gaussian_centred_d7", n), &n, |b, _| {
            b.iter(|| {
                let mut k = gaussian_kernel(x.as_ref(), 1.0);
                center_in_place(&mut k);
                black_box(k)
            })
        });
    }
    g.finish();

    // The conditional test's z factorisation: faer's LLT in one call, and the same LLT in the
    // cancellable panels that the tests run (the same bits; the ratio is the cost of the split).
    let mut g = c.benchmark_group("cholesky");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(10))
        .warm_up_time(Duration::from_millis(500));
    for n in large_sizes() {
        let mut k = gaussian_kernel(uniform(n, 3, 5).as_ref(), 1.0);
        center_in_place(&mut k);
        for t in 0..n {
            k[(t, t)] += 1e-3;
        }
        g.bench_with_input(BenchmarkId::new("faer_single_call", n), &n, |b, _| {
            b.iter_batched(
                || k.clone(),
                |mut m| {
                    faer_llt(&mut m);
                    black_box(m)
                },
                BatchSize::LargeInput,
            )
        });
        g.bench_with_input(BenchmarkId::new("cancellable_panels", n), &n, |b, _| {
            b.iter_batched(
                || k.clone(),
                |mut m| {
                    cholesky_in_place(&mut m, "k").unwrap();
                    black_box(m)
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();

    let mut g = c.benchmark_group("conditional_test_dz6");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(5))
        .warm_up_time(Duration::from_millis(500));
    // One test's independent blocks are rayon tasks: timed on a 1-thread and a 2-thread pool.
    let pools: Vec<(usize, rayon::ThreadPool)> = [1usize, 2]
        .into_iter()
        .map(|t| (t, focus_rs::batch::worker_pool(t).unwrap()))
        .collect();
    for &n in &[500usize, 1000, 2000] {
        let z = uniform(n, 6, 2);
        let x = Mat::from_fn(n, 1, |r, _| (z[(r, 0)] + z[(r, 1)]).sin());
        let y = Mat::from_fn(n, 1, |r, _| (z[(r, 2)] - z[(r, 0)]).cos());
        for (threads, pool) in &pools {
            let id = BenchmarkId::new(format!("threads{threads}"), n);
            g.bench_with_input(id, &n, |b, _| {
                b.iter(|| {
                    pool.install(|| {
                        black_box(
                            kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &reference())
                                .unwrap(),
                        )
                    })
                })
            });
        }
    }
    g.finish();

    // The GP marginal-likelihood fit of the calibrated test (400 fit rows, d_z = 6 + the index
    // column, targets from gp_targets): 49 of these dominate the calibrated 7 x 6 sweep.
    let mut g = c.benchmark_group("gp_hyper_fit");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(10))
        .warm_up_time(Duration::from_millis(500));
    {
        let n = 2000;
        let z = uniform(n, 7, 4);
        let y = Mat::from_fn(n, 1, |r, _| (1.5 * z[(r, 0)]).sin() + 0.5 * z[(r, 3)]);
        let targets = gp_targets(y.as_ref(), 1.0).unwrap();
        g.bench_function("n2000_fit400_dz7", |b| {
            b.iter(|| {
                black_box(
                    fit_gp_hyper(z.as_ref(), targets.as_ref(), &GpOptions::default()).unwrap(),
                )
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("temporal_sweep_7x6");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(20))
        .warm_up_time(Duration::from_millis(500));
    for n in large_sizes() {
        let (s, a, next) = toy_system(n, 3);
        let opts = DiscoverOptions {
            test: CiTest::Kci(reference()),
            threshold: ThresholdRule::Alpha(0.01),
            max_samples: n,
            n_jobs: Some(2),
            ..DiscoverOptions::default()
        };
        let cancel = AtomicBool::new(false);
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                black_box(
                    discover(
                        s.as_ref(),
                        a.as_ref(),
                        next.as_ref(),
                        &opts,
                        &cancel,
                        &|_, _| {},
                    )
                    .unwrap(),
                )
            })
        });
    }
    g.finish();
}

criterion_group!(kci_core, benches);
criterion_main!(kci_core);
