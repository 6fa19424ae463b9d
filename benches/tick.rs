//! The scorer's tick with the shipped model: window -> features -> PCA projection -> forest,
//! against the 50 ms budget of a 20 Hz tick.

use criterion::measurement::WallTime;
use criterion::{BenchmarkGroup, Criterion, criterion_group, criterion_main};
use std::hint::black_box;

use damage_monitor::model::{Scratch, shipped_model};
use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec};

/// The shipped model and a rudder flight at `rate_hz` whose last window is scored.
fn setup(
    rate_hz: f64,
) -> (
    damage_monitor::model::Model,
    damage_monitor::telemetry::Flight,
) {
    let mut spec = FlightSpec::paper(DesignPoint::from_seed(1), DamageCase::Rudder);
    spec.rate_hz = rate_hz;
    (
        shipped_model().unwrap(),
        sim::simulate(&spec).unwrap().flight,
    )
}

/// `features_only` and `projection_only` of `model` on `window`, in `g`: the window's
/// features and a buffer of the projection's length.
fn features_and_projection(
    g: &mut BenchmarkGroup<'_, WallTime>,
    model: &damage_monitor::model::Model,
    window: &[damage_monitor::telemetry::Sample],
) -> (Vec<f32>, Vec<f32>) {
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
    (feats, scores)
}

fn tick(c: &mut Criterion) {
    let (model, f) = setup(200.0);
    let window = &f.samples[f.samples.len() - model.window_samples()..];
    let mut scratch = Scratch::new(&model);
    let mut g = c.benchmark_group("tick");
    g.bench_function("score_window_200hz", |b| {
        b.iter(|| {
            model.score(black_box(window), &mut scratch);
            black_box(scratch.proba[0])
        })
    });
    let (feats, mut scores) = features_and_projection(&mut g, &model, window);
    // The same basis rounded to f16 (`train --basis-precision f16`): half the bytes per tick.
    let half = model.projection.rounded_to_f16().unwrap();
    g.bench_function("projection_only_f16_basis", |b| {
        b.iter(|| {
            half.project(black_box(&feats), &mut scores);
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
    // Ingest: one datagram as an autopilot sends it (HEARTBEAT + the four messages, 5 frames),
    // split, CRC-checked, mapped, assembled and resampled.
    let frames = damage_monitor::replay::group_by_time(
        &damage_monitor::replay::autopilot_frames(&f, &Default::default(), 1, 0.0).unwrap(),
    );
    let datagram = frames[0].1.clone();
    let mut pipeline = damage_monitor::ingest::Pipeline::new(1, 200.0, 0.5, 0.25);
    g.bench_function("mavlink_decode_one_datagram", |b| {
        b.iter(|| {
            let mut n = 0u32;
            pipeline.datagram(black_box(&datagram), |_| n += 1, |_, _, _| {});
            black_box(n)
        })
    });
    g.finish();
}

/// How the cost grows: the projection against the number of components, the forest walk
/// against the number of trees, and the whole tick against the window length (the 50 Hz model's
/// 251-sample window beside the 200 Hz model's 1001).
fn growth(c: &mut Criterion) {
    let (model, f) = setup(200.0);
    let window = &f.samples[f.samples.len() - model.window_samples()..];
    let mut feats = vec![0.0f32; model.features.n_features()];
    damage_monitor::features::extract(&model.features, window, &mut feats);
    let mut g = c.benchmark_group("growth");
    for k in [10, 20, 40] {
        let p = model.projection.first_components(k);
        let mut out = vec![0.0f32; k];
        g.bench_function(format!("projection_{k}_components"), |b| {
            b.iter(|| {
                p.project(black_box(&feats), &mut out);
                black_box(out[0])
            })
        });
    }
    let mut scores = vec![0.0f32; model.projection.n_components()];
    model.projection.project(&feats, &mut scores);
    let mut proba = vec![0.0f32; model.n_classes()];
    for k in [25, 50, 100, 200] {
        let forest = model.forest.first_trees(k);
        g.bench_function(format!("forest_{k}_trees"), |b| {
            b.iter(|| {
                forest.predict_proba(black_box(&scores), &mut proba);
                black_box(proba[0])
            })
        });
    }
    let m50 = damage_monitor::model::Model::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/gtm-bank45-50hz.bin"
    )))
    .unwrap();
    let (_, f50) = setup(50.0);
    let w50 = &f50.samples[f50.samples.len() - m50.window_samples()..];
    let mut scratch = Scratch::new(&m50);
    g.bench_function(
        format!("tick_window_{}_samples_50hz", m50.window_samples()),
        |b| {
            b.iter(|| {
                m50.score(black_box(w50), &mut scratch);
                black_box(scratch.proba[0])
            })
        },
    );
    g.finish();
}

/// The flight model's stages (`models/gtm-flight.bin`, embedded: the daemon's default under an
/// autopilot), for issue 15's goal of a 35 us median tick: each member's whole window scored,
/// and the calm member's features, projection (as this CPU reads its half-precision basis, and
/// each other way it can), forest and envelope apart.
fn flight(c: &mut Criterion) {
    let model = damage_monitor::model::flight_model().unwrap();
    let (_, f) = setup(model.sample_rate_hz);
    let window = &f.samples[f.samples.len() - model.window_samples()..];
    let mut g = c.benchmark_group("flight");
    for k in [
        damage_monitor::model::gate::CALM,
        damage_monitor::model::gate::ROUGH,
    ] {
        let m = model.member(k);
        let mut scratch = Scratch::new(m);
        g.bench_function(format!("score_window_member_{k}"), |b| {
            b.iter(|| {
                m.score(black_box(window), &mut scratch);
                black_box(scratch.proba[0])
            })
        });
    }
    let mut scratch = Scratch::new(&model);
    model.score(window, &mut scratch);
    let (feats, mut scores) = features_and_projection(&mut g, &model, window);
    // The same basis read each way this CPU can (the shipped file's way is the fastest it has).
    use damage_monitor::model::pca::Streaming;
    for (how, name) in [
        (Streaming::F32, "f32"),
        (Streaming::F16Rows, "f16_rows"),
        (Streaming::F16Pairs, "f16_pairs"),
    ] {
        if let Some(p) = model.projection.streaming(how) {
            g.bench_function(format!("projection_only_{name}"), |b| {
                b.iter(|| {
                    p.project(black_box(&feats), &mut scores);
                    black_box(scores[0])
                })
            });
        }
    }
    let inputs = scratch.scores().to_vec();
    let mut proba = vec![0.0f32; model.n_classes()];
    g.bench_function("forest_only", |b| {
        b.iter(|| {
            model.forest.predict_proba(black_box(&inputs), &mut proba);
            black_box(proba[0])
        })
    });
    let envelope = model.envelope.as_ref().unwrap();
    let k = model.projection.n_components();
    g.bench_function("envelope_only", |b| {
        b.iter(|| {
            black_box(damage_monitor::model::envelope::EnvelopeStats::of(
                black_box(&feats),
                model.projection.mean(),
                &inputs[..k],
                envelope,
            ))
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    // No HTML plots: criterion's plotters text would need a system font.
    config = Criterion::default().without_plots();
    targets = tick, growth, flight
}
criterion_main!(benches);
