//! Criterion bench of the large-n (block) route: one block KCI test on n = 20,000 rows
//! (|z| = 3, blocks of 200 rows: 100 blocks, pilot GP fits included) and the moments of one
//! (block, input) unit of a 7 x 6 sweep at block size 500 (the unit cost that the sweep's time
//! is n / 500 * 7 of); the residual route's test on the same n = 20,000 rows (pilot GP fits and
//! both cross-fitted Nystrom regressions included) and one sweep input of the 7 x 6 system at
//! n = 20,000 (the unit the residual sweep's time is 7 of), with the fast Nystrom passes and
//! with the reference ones (`ResidualOptions::exact_reference`), then their median ratio from
//! alternating runs. `cargo bench --bench large_n`.
use criterion::{criterion_group, criterion_main, Criterion};
use faer::Mat;
use focus_rs::large_n::residual::{self, ResidualOptions};
use focus_rs::large_n::{self, BlockOptions, SweepData};
use focus_rs::Target;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::{Duration, Instant};

fn triple(n: usize, d_z: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let z = Mat::from_fn(n, d_z, |_, _| rng.random::<f64>() * 4.0 - 2.0);
    let x = Mat::from_fn(n, 1, |r, _| z[(r, 0)].sin() + 0.3 * rng.random::<f64>());
    let y = Mat::from_fn(n, 1, |r, _| {
        z[(r, d_z - 1)].tanh() + 0.3 * rng.random::<f64>()
    });
    (x, y, z)
}

/// A 6-state, 1-action nonlinear chain (as the kci_core sweep bench).
fn toy_system(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = Mat::from_fn(n, 6, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let a = Mat::from_fn(n, 1, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let ns = Mat::from_fn(n, 6, |r, c| {
        let parent = if c == 0 { a[(r, 0)] } else { s[(r, c - 1)] };
        0.8 * s[(r, c)] + (1.5 * parent).sin() + 0.1 * rng.random::<f64>()
    });
    (s, a, ns)
}

fn benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("large_n");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    let (x, y, z) = triple(20_000, 3, 1);
    let opts = BlockOptions::new(200, 0);
    g.bench_function("block_kci_test_n20000_dz3_b200", |b| {
        b.iter(|| {
            black_box(
                large_n::block_kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &opts).unwrap(),
            )
        })
    });
    let (s, a, ns) = toy_system(20_000, 2);
    let data = SweepData::new(s.as_ref(), a.as_ref(), ns.as_ref(), Target::Next, false).unwrap();
    let sweep_opts = BlockOptions::new(500, 0);
    let n_blocks = sweep_opts.n_blocks(20_000).unwrap();
    let fits = large_n::fit_sweep(&data, n_blocks, &sweep_opts).unwrap();
    g.bench_function("sweep_unit_7x6_b500", |b| {
        b.iter(|| {
            black_box(
                large_n::moments_for_units(&data, &fits, n_blocks, &[(3, 2)], &|| false, &|| {})
                    .unwrap(),
            )
        })
    });
    // The landmark count the Python route uses at 20,000 rows (`residual_landmarks`: 3 sqrt(n)).
    let mut residual_opts = ResidualOptions::new(0);
    residual_opts.landmarks = 424;
    g.bench_function("residual_test_n20000_dz3", |b| {
        b.iter(|| {
            black_box(
                residual::residual_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &residual_opts)
                    .unwrap(),
            )
        })
    });
    g.bench_function("residual_sweep_input_7x6_n20000", |b| {
        b.iter(|| black_box(residual::residual_sweep_input(&data, 2, &residual_opts).unwrap()))
    });
    let reference_opts = ResidualOptions {
        exact_reference: true,
        ..residual_opts.clone()
    };
    g.bench_function("residual_sweep_input_7x6_n20000_reference", |b| {
        b.iter(|| black_box(residual::residual_sweep_input(&data, 2, &reference_opts).unwrap()))
    });
    g.finish();
    // The two Nystrom passes side by side, alternating which goes first: the median ratio.
    let time = |o: &ResidualOptions| {
        let start = Instant::now();
        black_box(residual::residual_sweep_input(&data, 2, o).unwrap());
        start.elapsed().as_secs_f64()
    };
    let (mut fast, mut reference) = (Vec::new(), Vec::new());
    for round in 0..5 {
        if round % 2 == 0 {
            fast.push(time(&residual_opts));
            reference.push(time(&reference_opts));
        } else {
            reference.push(time(&reference_opts));
            fast.push(time(&residual_opts));
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (f, r) = (median(&mut fast), median(&mut reference));
    println!(
        "residual_sweep_input_7x6_n20000: fast {f:.3} s, reference {r:.3} s (medians of 5), \
         reference / fast = {:.2}",
        r / f
    );
}

criterion_group!(large_n_benches, benches);
criterion_main!(large_n_benches);
