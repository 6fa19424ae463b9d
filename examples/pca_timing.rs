//! Timing of PCA fitting and of the tick-path projection on synthetic data.
//!
//! ```text
//! cargo run --release --example pca_timing -- fit [n=4200] [p=13013] [rank=60]
//! cargo run --release --example pca_timing -- project [t=35] [p=13013] [iters=20000]
//! ```
//!
//! `fit` builds an `n x p` low-rank-plus-noise matrix (geometric spectrum, plus a mean and
//! Gaussian noise), fits it with the Gram route and prints the stage timings; run it under
//! `/usr/bin/time -v` for the peak RSS (which includes the `4 n p` bytes of input data).
//! `project` times [`Projection::project`] on a random unit-row basis.

use std::hint::black_box;
use std::time::Instant;

use damage_monitor::model::pca::Projection;
use damage_monitor::train::pca::fit_pca;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

fn arg(args: &[String], i: usize, default: usize) -> usize {
    args.get(i)
        .map_or(default, |s| s.parse().expect("integer argument"))
}

fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    StandardNormal.sample(rng)
}

fn main() {
    tracing_subscriber::fmt()
        .with_max_level(tracing::Level::DEBUG)
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("fit") => fit(arg(&args, 1, 4200), arg(&args, 2, 13013), arg(&args, 3, 60)),
        Some("project") => project(
            arg(&args, 1, 35),
            arg(&args, 2, 13013),
            arg(&args, 3, 20000),
        ),
        _ => eprintln!("usage: pca_timing fit [n] [p] [rank] | project [t] [p] [iters]"),
    }
}

fn fit(n: usize, p: usize, rank: usize) {
    let start = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let factors: Vec<f32> = (0..rank * p)
        .map(|_| gauss(&mut rng) / (p as f32).sqrt())
        .collect();
    let mean: Vec<f32> = (0..p).map(|_| 100.0 * gauss(&mut rng)).collect();
    let scale: Vec<f32> = (0..rank).map(|k| 100.0 * 0.9f32.powi(k as i32)).collect();
    let mut x = vec![0.0f32; n * p];
    x.par_chunks_mut(p).enumerate().for_each(|(i, row)| {
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + i as u64);
        row.copy_from_slice(&mean);
        for (k, f) in factors.chunks_exact(p).enumerate() {
            let l = scale[k] * gauss(&mut rng);
            row.iter_mut().zip(f).for_each(|(v, &fj)| *v += l * fj);
        }
        row.iter_mut().for_each(|v| *v += 0.05 * gauss(&mut rng));
    });
    eprintln!(
        "data {n} x {p} (rank {rank} + noise) built in {:?}",
        start.elapsed()
    );

    let start = Instant::now();
    let fit = fit_pca(&x, n, p, 0.99, None).expect("fit");
    let elapsed = start.elapsed();
    println!(
        "fit_pca {n} x {p}: {:.2} s, t = {} at CPVE 0.99, {} nonzero singular values, sigma_1 = {:.4e}, sigma_t = {:.4e}",
        elapsed.as_secs_f64(),
        fit.n_components,
        fit.singular_values.len(),
        fit.singular_values[0],
        fit.singular_values[fit.n_components - 1],
    );
    // FNV-1a over the bits of the basis and the mean, to compare runs.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in fit.components.iter().chain(&fit.mean) {
        for b in v.to_bits().to_le_bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    println!("basis checksum {h:016x}");
}

fn project(t: usize, p: usize, iters: usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut basis: Vec<f32> = (0..t * p).map(|_| gauss(&mut rng)).collect();
    for row in basis.chunks_exact_mut(p) {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        row.iter_mut().for_each(|v| *v /= norm);
    }
    let mean: Vec<f32> = (0..p).map(|_| 100.0 * gauss(&mut rng)).collect();
    let proj = Projection::new(mean, basis, t, p).expect("projection");
    let windows: Vec<Vec<f32>> = (0..8)
        .map(|_| (0..p).map(|_| 100.0 * gauss(&mut rng)).collect())
        .collect();
    let mut out = vec![0.0f32; t];
    for w in &windows {
        proj.project(w, &mut out);
    }
    // Many short rounds; report the fastest and the median round (the machine is shared, so
    // the fastest round is the best estimate of the uncontended cost).
    let per_round = 10;
    let rounds = (iters / per_round).max(1);
    let mut times: Vec<f64> = (0..rounds)
        .map(|_| {
            let start = Instant::now();
            for i in 0..per_round {
                proj.project(black_box(&windows[i % windows.len()]), black_box(&mut out));
            }
            start.elapsed().as_secs_f64() / per_round as f64
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let per_call = times[0];
    let median = times[rounds / 2];
    println!(
        "project t = {t}, p = {p}: {:.1} us per call best, {:.1} us median ({:.2} GFLOP/s best, basis {:.2} MB)",
        per_call * 1e6,
        median * 1e6,
        2.0 * (t * p) as f64 / per_call / 1e9,
        (t * p * 4) as f64 / 1e6
    );
}
