//! Hostile input at scale: random and mutated datagrams through the whole pure ingest path. No
//! panic, every datagram counted, every accepted sample finite and in time order.

use damage_monitor::ingest::{Continuity, Pipeline};
use damage_monitor::replay::{Rates, autopilot_frames, group_by_time};
use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec};
use proptest::prelude::*;

fn real_datagrams() -> Vec<Vec<u8>> {
    let f = sim::simulate(&FlightSpec {
        duration_s: 1.0,
        onset_s: 0.5,
        ..FlightSpec::paper(DesignPoint::from_seed(9), DamageCase::Wing)
    })
    .unwrap()
    .flight;
    group_by_time(&autopilot_frames(&f, &Rates::default(), 1, 0.0).unwrap())
        .into_iter()
        .map(|x| x.1)
        .collect()
}

fn feed(datagrams: &[Vec<u8>]) -> Pipeline {
    let mut p = Pipeline::new(1, 200.0, 0.5, 0.25);
    let mut last: Option<f64> = None;
    for d in datagrams {
        p.datagram(
            d,
            |_| {},
            |t, s, c| {
                assert!(
                    t.is_finite() && s.iter().all(|v| v.is_finite()),
                    "{t} {s:?}"
                );
                if c == Continuity::Continuous
                    && let Some(l) = last
                {
                    assert!(t > l, "{t} after {l}");
                }
                last = Some(t);
            },
        );
    }
    p
}

proptest! {
    // Seeded like every other random draw in the project: the same cases on every run.
    #![proptest_config(ProptestConfig {
        cases: 2000,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261213),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn random_bytes_never_panic_and_are_all_counted(ds in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..600), 1..20)) {
        let p = feed(&ds);
        prop_assert_eq!(p.counters.datagrams, ds.len() as u64);
    }

    #[test]
    fn every_mutated_real_datagram_is_counted_as_bad(
        cuts in prop::collection::vec((0usize..200, 0usize..300), 0..10),
        flips in prop::collection::vec((0usize..200, 0usize..300, any::<u8>()), 1..40),
    ) {
        let orig = real_datagrams();
        let mut ds = orig.clone();
        let n = ds.len();
        for (i, at) in &cuts {
            let d = &mut ds[i % n];
            let k = at % (d.len() + 1);
            d.truncate(k);
        }
        let cut_only = ds.clone();
        for (i, at, x) in &flips {
            let d = &mut ds[i % n];
            if !d.is_empty() {
                let k = at % d.len();
                d[k] ^= x | 1;
            }
        }
        // Two flips of one byte can cancel: damaged means the bytes differ after the cuts.
        let flipped: Vec<bool> = ds.iter().zip(&cut_only).map(|(a, b)| a != b).collect();
        let mut p = Pipeline::new(1, 200.0, 0.5, 0.25);
        for (k, d) in ds.iter().enumerate() {
            let c0 = p.counters;
            p.datagram(d, |_| {}, |t, s, _| {
                // Commands not known are NaN; nothing else may be.
                assert!(t.is_finite() && damage_monitor::telemetry::kinematic_finite(s));
                assert!(s.iter().all(|v| !v.is_infinite()));
            });
            let c = p.counters;
            let bad = (c.garbage_bytes - c0.garbage_bytes) + (c.bad_crc - c0.bad_crc)
                + (c.truncated - c0.truncated) + (c.bad_native - c0.bad_native)
                + (c.wrong_system - c0.wrong_system) + (c.unknown_message - c0.unknown_message)
                + (c.parse_error - c0.parse_error) + (c.non_finite - c0.non_finite);
            prop_assert_eq!(c.datagrams, c0.datagrams + 1);
            if flipped[k] {
                prop_assert!(bad > 0, "datagram {} was damaged but nothing was counted", k);
            }
            if d == &orig[k] {
                prop_assert_eq!(bad, 0);
            }
        }
    }
}

/// A model that reads the autopilot's commands takes ATTITUDE at most 2 of its grid periods
/// apart, whatever `ingest.max_interpolated_periods` allows (4 by default): the stream a
/// kinematic model of the same grid accepts is refused for it, and the diagnosis says why.
#[test]
fn a_model_that_reads_the_commands_refuses_a_stream_a_kinematic_model_takes() {
    use damage_monitor::companion::{Link, frames_with_servos};
    use damage_monitor::config::Config;
    use damage_monitor::features::ChannelSet;
    let kinematic = damage_monitor::model::anytime_model().unwrap();
    assert_eq!(kinematic.sample_rate_hz, 200.0);
    let mut commands = kinematic.clone();
    commands.features.channels = ChannelSet::WithCommands;
    let run =
        sim::simulate(&FlightSpec::closed_loop(3, DamageCase::Nominal, 8.0, 8.0).unwrap()).unwrap();
    let config = Config::default();
    let samples = |model: &damage_monitor::model::Model, hz: f64| -> (usize, Pipeline) {
        let mut p = config.pipeline(model).unwrap();
        let mut n = 0;
        for (_, f) in frames_with_servos(&run, &Link::uniform(hz), 3).unwrap() {
            p.datagram(
                &f,
                |_| {},
                |_, _, c| n += usize::from(c == Continuity::Continuous),
            );
        }
        (n, p)
    };
    // 50 Hz: four grid periods apart.
    let (n, p) = samples(&kinematic, 50.0);
    assert!(n > 1000 && p.too_slow == 0, "{n} {}", p.too_slow);
    let (n, p) = samples(&commands, 50.0);
    assert!(n < 10 && p.too_slow > 300, "{n} {}", p.too_slow);
    let d = p.diagnosis().join("; ");
    assert!(
        d.contains("needs it at 100 Hz or more")
            && d.contains("2 grid periods apart at most for a model that reads the commands"),
        "{d}"
    );
    // 100 Hz: two periods, taken by both.
    let (n, p) = samples(&commands, 100.0);
    assert!(n > 1000 && p.too_slow == 0, "{n} {}", p.too_slow);
}
