//! The scorer's tick with the shipped model: window -> features -> PCA projection -> forest,
//! against the 50 ms budget of a 20 Hz tick.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

use damage_monitor::model::{Scratch, shipped_model};
use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec};

fn tick(c: &mut Criterion) {
    let model = shipped_model().unwrap();
    let f = sim::simulate(&FlightSpec::paper(
        DesignPoint::from_seed(1),
        DamageCase::Rudder,
    ))
    .unwrap()
    .flight;
    let w = model.window_samples();
    let window = &f.samples[f.samples.len() - w..];
    let mut scratch = Scratch::new(&model);
    let mut g = c.benchmark_group("tick");
    g.bench_function("score_window_200hz", |b| {
        b.iter(|| {
            model.score(black_box(window), &mut scratch);
            black_box(scratch.proba[0])
        })
    });
    let mut feats = vec![0.0f32; model.features.n_features()];
    g.bench_function("features_only", |b| {
        b.iter(|| {
            damage_monitor::features::extract(&model.features, black_box(window), &mut feats);
            black_box(feats[0])
        })
    });
    let mut scores = vec![0.0f32; model.projection.n_components()];
    g.bench_function("projection_only", |b| {
        b.iter(|| {
            model.projection.project(black_box(&feats), &mut scores);
            black_box(scores[0])
        })
    });
    let mut proba = vec![0.0f32; model.n_classes()];
    g.bench_function("forest_only", |b| {
        b.iter(|| {
            model.forest.predict_proba(black_box(&scores), &mut proba);
            black_box(proba[0])
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    // No HTML plots: criterion's plotters text would need a system font.
    config = Criterion::default().without_plots();
    targets = tick
}
criterion_main!(benches);
