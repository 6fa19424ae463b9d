//! Each training stage on a small set (10 flights per class, the shipped model's feature spec
//! and the paper's window plan): simulating the flights, stacking the windows, the PCA fit, the
//! forest fit, and scoring validation flights tick by tick with the threshold search. The full
//! protocol (100 flights per class) is timed end to end in the README (`/usr/bin/time
//! damage-monitor train`).

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

use damage_monitor::model::shipped_model;
use damage_monitor::sim::DamageCase;
use damage_monitor::train::dataset::{self, Labeling, SetSpec, WindowPlan};
use damage_monitor::train::forest::{ForestParams, fit};
use damage_monitor::train::{evaluate, pca};

fn stages(c: &mut Criterion) {
    let model = shipped_model().unwrap();
    let spec = model.features.clone();
    let set = SetSpec::paper(7, 10, 200.0);
    let plan = WindowPlan {
        window_s: 5.0,
        step_s: 0.5,
        post_s: 3.0,
        early_s: vec![0.1, 0.2, 0.3, 0.4],
        pre_step_s: 5.0,
    };
    let mut g = c.benchmark_group("train_10_flights_per_class");
    g.sample_size(10);
    g.bench_function("simulate_60_flights", |b| {
        b.iter(|| black_box(dataset::simulate_set(black_box(&set)).unwrap().len()))
    });
    let flights = dataset::simulate_set(&set).unwrap();
    g.bench_function("stack_windows", |b| {
        b.iter(|| black_box(dataset::windows(&flights, &spec, &plan, Labeling::Honest).n))
    });
    let w = dataset::windows(&flights, &spec, &plan, Labeling::Honest);
    g.bench_function(format!("pca_fit_{}x{}", w.n, w.p), |b| {
        b.iter(|| {
            black_box(
                pca::fit_pca(&w.x, w.n, w.p, 0.99, None)
                    .unwrap()
                    .n_components,
            )
        })
    });
    let fitted = pca::fit_pca(&w.x, w.n, w.p, 0.99, None).unwrap();
    let projection = fitted.to_projection().unwrap();
    let t = projection.n_components();
    let mut scores = vec![0.0f32; w.n * t];
    for (r, out) in scores.chunks_exact_mut(t).enumerate() {
        projection.project(&w.x[r * w.p..(r + 1) * w.p], out);
    }
    let params = ForestParams {
        n_trees: 200,
        seed: 1,
        ..ForestParams::default()
    };
    g.bench_function(format!("forest_fit_200_trees_{}x{t}", w.n), |b| {
        b.iter(|| {
            black_box(
                fit(&scores, w.n, t, &w.y, DamageCase::ALL.len(), &params)
                    .unwrap()
                    .oob_error,
            )
        })
    });
    let (probs, steps) = evaluate::paper_grid();
    g.bench_function("score_60_flights_and_search_the_rule", |b| {
        b.iter(|| {
            let traces = evaluate::traces(&model, &flights, false);
            let (rule, _) =
                evaluate::search_thresholds(&flights, &traces, model.n_classes(), &probs, &steps);
            black_box(rule)
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = stages
}
criterion_main!(benches);
