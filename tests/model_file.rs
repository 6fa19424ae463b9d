//! The shipped model and the model file format: load, checksum, refusal of bad files, and the
//! model card's metrics reproduced by evaluating on its test seed.
#![cfg_attr(not(feature = "sim"), allow(unused_imports, dead_code))]

use std::path::PathBuf;

use damage_monitor::model::file::{FORMAT_VERSION_NO_ENVELOPE, HEADER_LEN, LoadError};
use damage_monitor::model::{Model, Scratch};
#[cfg(feature = "train")]
use damage_monitor::train::{dataset, evaluate, pipeline};

fn shipped(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(name)
}

fn load_shipped() -> (Vec<u8>, Model) {
    let path = shipped("gtm-bank45.bin");
    let bytes = std::fs::read(&path).expect("the shipped model exists");
    let model = Model::from_bytes(&bytes).expect("the shipped model loads");
    (bytes, model)
}

#[test]
fn shipped_model_loads_and_verifies_and_matches_its_card() {
    let (bytes, model) = load_shipped();
    assert_eq!(&bytes[..8], b"DMGMODEL");
    // No envelope: written as version 3, as before envelopes existed.
    assert_eq!(
        u16::from_le_bytes([bytes[8], bytes[9]]),
        FORMAT_VERSION_NO_ENVELOPE
    );
    let stored = u32::from_le_bytes(bytes[20..24].try_into().unwrap());
    assert_eq!(stored, crc32fast::hash(&bytes[HEADER_LEN..]));
    assert_eq!(model.sample_rate_hz, 200.0);
    assert_eq!(model.tick_period_s, 0.05);
    assert_eq!(model.window_samples(), 1001);
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped("gtm-bank45.json")).unwrap())
            .unwrap();
    assert_eq!(
        card["n_components"].as_u64().unwrap() as usize,
        model.projection.n_components()
    );
    assert_eq!(
        card["provenance"]["test_seed"].as_u64().unwrap(),
        model.provenance.test_seed
    );
    assert_eq!(
        card["rule"]["steps"].as_u64().unwrap() as u32,
        model.rule.steps
    );
}

/// Evaluate a shipped model on its card's test seed, with its training protocol.
#[cfg(feature = "train")]
fn reproduce_card(name: &str) {
    let model = Model::load(&shipped(&format!("{name}.bin"))).unwrap();
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped(&format!("{name}.json"))).unwrap())
            .unwrap();
    let ev = &card["evaluation"];
    let p = &model.provenance;
    let mut set = dataset::SetSpec::paper(
        p.test_seed,
        p.test_flights_per_class as usize,
        model.sample_rate_hz,
    );
    set.onset = if p.onset_min_s == p.onset_max_s {
        dataset::Onset::Fixed(p.onset_min_s)
    } else {
        dataset::Onset::Range(p.onset_min_s, p.onset_max_s)
    };
    set.duration_s = p.duration_s;
    set.turbulence = p.turbulence.parse().unwrap();
    set.sensor_noise = p.sensor_noise;
    let flights = dataset::simulate_set(&set).unwrap();
    let traces = evaluate::traces(&model, &flights, false);
    let m = evaluate::metrics(&model.rule, &flights, &traces, model.n_classes());
    assert_eq!(m.flights as u64, ev["flights"].as_u64().unwrap(), "{name}");
    assert_eq!(m.accuracy, ev["accuracy"].as_f64().unwrap(), "{name}");
    assert_eq!(
        m.false_alarms as u64,
        ev["false_alarms"].as_u64().unwrap(),
        "{name}"
    );
    assert_eq!(
        m.false_negatives as u64,
        ev["false_negatives"].as_u64().unwrap(),
        "{name}"
    );
    assert_eq!(
        serde_json::to_value(&m.confusion).unwrap(),
        ev["confusion"],
        "{name}"
    );
    assert_eq!(
        serde_json::to_value(&m.detection_time_s).unwrap(),
        ev["detection_time_s"],
        "{name}"
    );
    // The summary stored inside the model says the same.
    let s = model.evaluation.as_ref().unwrap();
    assert_eq!(s.accuracy, m.accuracy, "{name}");
}

#[test]
#[cfg(feature = "train")]
fn evaluating_the_shipped_model_on_its_test_seed_reproduces_the_card() {
    reproduce_card("gtm-bank45");
}

#[test]
#[cfg(feature = "train")]
fn evaluating_the_50hz_model_on_its_test_seed_reproduces_the_card() {
    reproduce_card("gtm-bank45-50hz");
}

#[test]
#[cfg(feature = "train")]
fn evaluating_the_anytime_model_on_its_test_seed_reproduces_the_card() {
    reproduce_card("gtm-bank45-anytime");
}

/// The flight model's card, reproduced as a user would: the `evaluate` command the card names
/// (`gate.evaluated_with`: the card's test seed, closed loop, W20 drawn in 0-30 kt across both
/// members' air, 1x sensor noise, every message at 50 Hz through the daemon's ingest with the
/// air data derived from ground velocity, attitude and wind, as both members were trained, the
/// autopilot's commands). Every figure of the card's evaluation but the tick's compute time
/// must come back (the horizon too, and how the two members shared the flights).
#[test]
#[cfg(feature = "train")]
fn evaluating_the_flight_model_on_its_test_seed_reproduces_the_card() {
    reproduce_gated_card("gtm-flight", 50);
}

/// The same for the 10 Hz flight model (`models/gtm-flight-10hz.bin`, a telemetry radio's
/// stream).
#[test]
#[cfg(feature = "train")]
fn evaluating_the_10hz_flight_model_on_its_test_seed_reproduces_the_card() {
    reproduce_gated_card("gtm-flight-10hz", 10);
}

#[cfg(feature = "train")]
fn reproduce_gated_card(name: &str, hz: u32) {
    use crate::util::{Dir, run, stderr};
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped(&format!("{name}.json"))).unwrap())
            .unwrap();
    let gate = &card["gate"];
    assert_eq!(
        card["provenance"]["turbulence"].as_str().unwrap(),
        format!(
            "closed loop, W20 0:20 kt, noise 1x, with commands, ATTITUDE {hz} Hz, derived air data"
        )
    );
    assert_eq!(
        gate["rough_provenance"]["turbulence"].as_str().unwrap(),
        format!(
            "closed loop, W20 8:30 kt, noise 1x, with commands, ATTITUDE {hz} Hz, derived air data"
        )
    );
    assert_eq!(gate["channel"], "elevator_cmd_pct");
    assert_eq!(card["sample_rate_hz"].as_f64(), Some(f64::from(hz)));
    let dir = Dir::new(&format!("{name}-card"));
    let model = shipped(&format!("{name}.bin"));
    let out = dir.join("ev");
    let cmd = gate["evaluated_with"].as_str().unwrap();
    assert!(cmd.contains(" --air-data-hz 0 "), "{cmd}");
    let mut words = cmd.split(' ');
    assert_eq!(
        (words.next(), words.next()),
        (Some("damage-monitor"), Some("evaluate"))
    );
    let mut args: Vec<String> = vec!["evaluate".into()];
    while let Some(w) = words.next() {
        args.push(w.into());
        match w {
            "--model" => {
                words.next();
                args.push(model.to_str().unwrap().into());
            }
            "--out" => {
                words.next();
                args.push(out.to_str().unwrap().into());
            }
            _ => {}
        }
    }
    assert!(args.iter().any(|a| a == "--seed") && args.iter().any(|a| a == "--out"));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = run(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let ev = &card["evaluation"];
    for key in [
        "horizon_s",
        "flights",
        "classes",
        "confusion",
        "accuracy",
        "false_negatives",
        "false_alarms",
        "detection_time_s",
        "thresholds",
        "out_of_envelope",
        "by_segment",
        "gate",
    ] {
        assert!(!ev[key].is_null(), "{key} missing from the card");
        assert_eq!(m[key], ev[key], "{key}");
    }
    // Both members scored part of the flights.
    let share = ev["gate"]["rough_ticks"].as_f64().unwrap();
    assert!(share > 0.2 && share < 0.9, "{share}");
    // The summary stored inside the model says the same, and the model is gated.
    let model = Model::load(&model).unwrap();
    assert_eq!(
        model.evaluation.as_ref().unwrap().accuracy,
        ev["accuracy"].as_f64().unwrap()
    );
    assert!(model.gated.is_some());
    // Its envelope holds the flight to the weights it was trained on (39-65 lb).
    let w = model.weight_check.as_ref().expect("a weight check");
    assert!(
        w.min_lb > 25.0 && w.min_lb < 39.0 && w.max_lb > 65.0 && w.max_lb < 75.0,
        "{w:?}"
    );
    assert_eq!(card["weight_check"]["max_lb"].as_f64(), Some(w.max_lb));
}

/// Item 4 of issue 15: an aircraft 20 % heavier than the design's heaviest is outside what the
/// flight models know. Its nominal flight in MIL light air, sent as ArduPilot sends it without
/// AOA_SSA, is held OUT_OF_ENVELOPE by the weight check (the windows' SPE and T^2 do not see
/// it) from one time constant after its first window, and raises no damage alert; the same
/// design point at its own weight is never flagged.
#[test]
#[cfg(feature = "train")]
fn an_aircraft_heavier_than_the_flight_models_know_is_out_of_their_envelope() {
    use damage_monitor::companion::Link;
    use damage_monitor::sim::turbulence::Intensity;
    use damage_monitor::telemetry::DamageCase;
    use std::sync::Arc;
    for (name, hz) in [("gtm-flight", 50.0), ("gtm-flight-10hz", 10.0)] {
        let model = Arc::new(Model::load(&shipped(&format!("{name}.bin"))).unwrap());
        let check = model.weight_check.clone().unwrap();
        for weight_lb in [None, Some(78.0)] {
            let mut link = Link::with_rates(hz, None, None, Some(0.0));
            link.servo_outputs = true;
            let spec = dataset::SetSpec {
                seed: 3_000_001,
                flights_per_class: 1,
                onset: dataset::Onset::Range(15.0, 55.0),
                duration_s: 60.0,
                rate_hz: model.sample_rate_hz,
                turbulence: Intensity::LIGHT,
                sensor_noise: true,
                noise_scale: 1.0,
                closed_loop: true,
                companion: Some(link),
                mix: None,
                weight_lb,
            };
            let flights = dataset::simulate_set(&spec).unwrap();
            let nominal = flights
                .iter()
                .find(|f| f.class == DamageCase::Nominal)
                .unwrap();
            let tr = evaluate::trace(&model, nominal, false);
            assert_eq!(tr.alert, None, "{name} {weight_lb:?}");
            let n = tr.t_s.len();
            assert_eq!(tr.implied_weight_lb.len(), n);
            // Ready one time constant after the first window.
            let first = tr
                .implied_weight_lb
                .iter()
                .position(|v| v.is_finite())
                .unwrap();
            let ready_s = tr.t_s[first] - tr.t_s[0];
            assert!((ready_s - check.time_constant_s).abs() < 0.2, "{ready_s}");
            let last = tr.implied_weight_lb[n - 1];
            match weight_lb {
                None => {
                    assert!(!check.exceeded(last), "{name}: {last} lb");
                    assert!(
                        tr.flagged.iter().all(|f| !f),
                        "{name}: flagged at its own weight"
                    );
                }
                Some(w) => {
                    assert!(
                        last > check.max_lb && (last / w - 1.0).abs() < 0.15,
                        "{name}: {last}"
                    );
                    // Every tick from 2 s after the average is ready.
                    let settled = first + (2.0 / model.tick_period_s) as usize;
                    assert!(tr.flagged[settled..].iter().all(|f| *f), "{name}");
                }
            }
        }
    }
}

/// `gate --envelope-seed`'s refit: each member's limits widened to the quantile and margin of
/// the statistics over the windows it scored on nominal flights, in the stratum of air that
/// needs them widest among those with enough of its windows, and never narrowed; a damaged
/// flight is refused.
#[test]
#[cfg(feature = "train")]
fn an_envelope_refit_widens_each_member_to_its_nominal_windows_and_never_narrows() {
    use damage_monitor::companion::Link;
    use damage_monitor::sim::turbulence::Intensity;
    use damage_monitor::train::envelope;
    let shipped_model = Model::load(&shipped("gtm-flight-10hz.bin")).unwrap();
    let mut link = Link::with_rates(10.0, None, None, Some(0.0));
    link.servo_outputs = true;
    // Still air, which the calm member scores, and rough air, which the rough one does.
    let spec = |seed: u64, w20_kt: (f64, f64)| dataset::SetSpec {
        seed,
        flights_per_class: 6,
        onset: dataset::Onset::Never,
        duration_s: 50.0,
        rate_hz: shipped_model.sample_rate_hz,
        turbulence: Intensity::LIGHT,
        sensor_noise: true,
        noise_scale: 1.0,
        closed_loop: true,
        companion: Some(link),
        mix: Some(dataset::Mix {
            w20_kt: Some(w20_kt),
            ..Default::default()
        }),
        weight_lb: None,
    };
    let strata = vec![
        dataset::simulate_set(&spec(1_300_001, (0.0, 0.1))).unwrap(),
        dataset::simulate_set(&spec(1_300_002, (25.0, 30.0))).unwrap(),
    ];
    let fit = pipeline::EnvelopeFit::default();
    // Limits far too tight: the refit sets its own, and few windows lie beyond them.
    let mut tight = shipped_model.clone();
    let squeeze = |e: &mut damage_monitor::model::envelope::Envelope| {
        e.spe_limit = 1e-6;
        e.t2_limit = 1e-6;
    };
    squeeze(tight.envelope.as_mut().unwrap());
    squeeze(
        tight
            .gated
            .as_mut()
            .unwrap()
            .rough
            .envelope
            .as_mut()
            .unwrap(),
    );
    let r = envelope::refit(&mut tight, &strata, &fit).unwrap();
    assert_eq!((r.flights, r.members.len()), (72, 2));
    for (m, f) in r.members.iter().enumerate() {
        let f = f.unwrap();
        // Each member's limits from the stratum of its own air.
        assert_eq!(f.from_stratum, [Some(m), Some(m)], "member {m}: {r:?}");
        assert!(r.stratum_windows[m][m] >= envelope::MIN_STRATUM_WINDOWS);
        assert!(r.stratum_windows[1 - m][m] < envelope::MIN_STRATUM_WINDOWS);
        assert_eq!(f.before, [1e-6, 1e-6], "member {m}");
        assert_eq!(f.after, f.fitted, "member {m}");
        assert!(f.beyond_before > 0.99, "member {m}: {f:?}");
        let e = tight.member(m as u8).envelope.as_ref().unwrap();
        assert_eq!([e.spe_limit, e.t2_limit], f.after, "member {m}");
        // The limit is the quantile and margin of the member's own windows in that stratum.
        let mut v: [Vec<f64>; 2] = [vec![], vec![]];
        for t in evaluate::traces(&shipped_model, &strata[m], false) {
            for (k, st) in t.envelope.iter().enumerate() {
                if t.member[k] as usize == m {
                    v[0].push(st[0]);
                    v[1].push(st[1]);
                }
            }
        }
        assert_eq!(v[0].len(), r.stratum_windows[m][m]);
        // Few of them beyond it (the 0.999 quantile, times 1.2).
        let beyond = v[0]
            .iter()
            .zip(&v[1])
            .filter(|&(&a, &b)| a > f64::from(f.after[0]) || b > f64::from(f.after[1]))
            .count();
        assert!(
            beyond as f64 <= 0.002 * v[0].len() as f64,
            "member {m}: {beyond}"
        );
        assert!(f.beyond_after < f.beyond_before, "member {m}: {f:?}");
        for (j, x) in v.iter_mut().enumerate() {
            x.sort_by(f64::total_cmp);
            assert_eq!(
                envelope::limit(x, &fit),
                f.fitted[j],
                "member {m}, statistic {j}"
            );
        }
    }
    // The same refit again gives the same limits; limits far too wide stay as they are.
    let again = envelope::refit(&mut tight.clone(), &strata, &fit).unwrap();
    for (a, b) in again.members.iter().zip(&r.members) {
        assert_eq!(a.unwrap().fitted, b.unwrap().fitted);
    }
    let mut wide = shipped_model.clone();
    wide.envelope.as_mut().unwrap().spe_limit = 1e30;
    let w = envelope::refit(&mut wide, &strata, &fit).unwrap();
    assert_eq!(w.members[0].unwrap().after[0], 1e30);
    // A damaged flight is not nominal.
    let damaged = dataset::simulate_set(&dataset::SetSpec {
        onset: dataset::Onset::Fixed(20.0),
        flights_per_class: 1,
        ..spec(1_300_003, (0.0, 30.0))
    })
    .unwrap();
    let e = envelope::refit(&mut shipped_model.clone(), &[damaged], &fit).unwrap_err();
    assert!(e.to_string().contains("nominal flights, and one is"), "{e}");
}

#[test]
fn bad_model_files_are_refused_with_the_reason() {
    let (bytes, _) = load_shipped();
    // Truncated: header and payload.
    assert!(matches!(
        Model::from_bytes(&bytes[..10]),
        Err(LoadError::Truncated { .. })
    ));
    assert!(matches!(
        Model::from_bytes(&bytes[..bytes.len() - 1]),
        Err(LoadError::Truncated { .. })
    ));
    assert!(matches!(
        Model::from_bytes(&[]),
        Err(LoadError::Truncated { .. })
    ));
    // Not a model.
    let mut b = bytes.clone();
    b[0] = b'X';
    assert!(matches!(
        Model::from_bytes(&b),
        Err(LoadError::BadMagic { .. })
    ));
    // Wrong version.
    let mut b = bytes.clone();
    b[8] = 99;
    let e = Model::from_bytes(&b).unwrap_err();
    assert!(
        matches!(e, LoadError::UnsupportedVersion { found: 99 }),
        "{e}"
    );
    // Corrupted payload, anywhere.
    for at in [
        HEADER_LEN,
        HEADER_LEN + 1000,
        bytes.len() / 2,
        bytes.len() - 1,
    ] {
        let mut b = bytes.clone();
        b[at] ^= 0x40;
        assert!(
            matches!(Model::from_bytes(&b), Err(LoadError::Checksum { .. })),
            "flip at {at}"
        );
    }
    // Trailing bytes.
    let mut b = bytes.clone();
    b.push(0);
    assert!(matches!(
        Model::from_bytes(&b),
        Err(LoadError::TrailingBytes(1))
    ));
}

#[test]
fn a_model_for_other_channels_is_refused() {
    let (_, mut model) = load_shipped();
    model.channels[3].name = "tas_kt".into();
    let e = Model::from_bytes(&model.to_bytes()).unwrap_err();
    assert!(matches!(e, LoadError::ChannelMismatch(_)), "{e}");
    assert!(e.to_string().contains("tas_kt"), "{e}");
    let (_, mut model) = load_shipped();
    model.channels.pop();
    assert!(matches!(
        Model::from_bytes(&model.to_bytes()),
        Err(LoadError::ChannelMismatch(_))
    ));
    let (_, mut model) = load_shipped();
    model.classes.swap(1, 2);
    assert!(matches!(
        Model::from_bytes(&model.to_bytes()),
        Err(LoadError::ClassMismatch { .. })
    ));
    let (_, mut model) = load_shipped();
    model.features.window_samples = 500;
    assert!(matches!(
        Model::from_bytes(&model.to_bytes()),
        Err(LoadError::Invalid(_))
    ));
}

#[test]
#[cfg(feature = "train")]
fn a_small_end_to_end_training_runs_and_round_trips() {
    let mut cfg = pipeline::TrainConfig::paper(7);
    cfg.flights_per_class = 4;
    cfg.validation_flights_per_class = 2;
    cfg.n_trees = 20;
    cfg.rate_hz = 50.0;
    let out = pipeline::train(&cfg).unwrap();
    let m = &out.model;
    assert_eq!(m.window_samples(), 251);
    // The paper's 7 windows per flight plus 4 early ones (0.1-0.4 s after onset).
    assert_eq!(m.provenance.train_windows, 4 * 6 * (7 + 4));
    assert_eq!(m.features.recent_samples, 26, "0.5 s at 50 Hz");
    assert_eq!(m.forest.n_trees(), 20);
    let back = Model::from_bytes(&m.to_bytes()).unwrap();
    assert_eq!(&back, m);
    // Same seed, same model, bit for bit, whatever the thread count.
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let again = pool.install(|| pipeline::train(&cfg)).unwrap();
        assert_eq!(again.model.to_bytes(), m.to_bytes(), "{threads} threads");
    }
    // It scores a window into a probability vector.
    let set = dataset::simulate_set(&cfg.set(2, 1)).unwrap();
    let mut scratch = Scratch::new(m);
    let f = &set[1].flight;
    m.score(&f.samples[f.samples.len() - 251..], &mut scratch);
    let sum: f32 = scratch.proba.iter().sum();
    assert!((sum - 1.0).abs() < 1e-5);
}

/// A model with the short-change block: its lags at the grid's rate, their values given to the
/// forest beside the scores, the file written as version 11 and read back the same.
#[test]
#[cfg(feature = "train")]
fn a_model_with_the_short_change_block_trains_and_round_trips() {
    let mut cfg = pipeline::TrainConfig::paper(7);
    cfg.flights_per_class = 3;
    cfg.validation_flights_per_class = 2;
    cfg.n_trees = 10;
    cfg.rate_hz = 50.0;
    cfg.short_lags = 2;
    cfg.short_step_s = 0.1;
    let out = pipeline::train(&cfg).unwrap();
    let m = &out.model;
    assert_eq!((m.features.short_rows, m.features.short_step), (2, 5));
    let direct = m.features.n_direct();
    assert_eq!(direct, 2 * m.features.n_channels());
    assert_eq!(m.forest.n_features(), m.projection.n_components() + direct);
    assert!(
        m.features.short_scales[..m.features.n_channels()]
            .iter()
            .all(|s| s.is_finite() && *s > 0.0 && *s != 1.0),
        "{:?}",
        m.features.short_scales
    );
    let bytes = m.to_bytes();
    assert_eq!(
        u16::from_le_bytes([bytes[8], bytes[9]]),
        damage_monitor::model::file::FORMAT_VERSION_SHORT
    );
    assert_eq!(&Model::from_bytes(&bytes).unwrap(), m);
    let set = dataset::simulate_set(&cfg.set(2, 1)).unwrap();
    let mut scratch = Scratch::new(m);
    let f = &set[1].flight;
    m.score(&f.samples[f.samples.len() - 251..], &mut scratch);
    assert_eq!(scratch.scores().len(), m.forest.n_features());
    let sum: f32 = scratch.proba.iter().sum();
    assert!((sum - 1.0).abs() < 1e-5);
}

/// With a false-alarm budget the rule is searched on nominal flights of their own seed, and
/// the model's rule gives no more false alarms there than the budget, as the scorer counts
/// them; the search is as deterministic as the rest of training.
#[test]
#[cfg(feature = "train")]
fn a_rule_searched_within_a_false_alarm_budget_keeps_to_it() {
    use damage_monitor::telemetry::DamageCase;
    let mut cfg = pipeline::TrainConfig::paper(11);
    cfg.closed_loop = true;
    cfg.turbulence = damage_monitor::sim::Intensity::LIGHT;
    cfg.sensor_noise = true;
    cfg.flights_per_class = 3;
    cfg.validation_flights_per_class = 3;
    cfg.n_trees = 10;
    cfg.rate_hz = 50.0;
    cfg.duration_s = 40.0;
    cfg.onset = dataset::Onset::Range(10.0, 35.0);
    cfg.rule_budget = Some(pipeline::RuleBudget {
        nominal_hours: 0.2,
        false_alarms: 0,
        per_class: true,
        sums: None,
        still_share: 0.0,
        top_share: 0.0,
        margin: evaluate::RuleMargin::Fixed(0.0),
    });
    let out = pipeline::train(&cfg).unwrap();
    let (found, hours) = out.rule_search.clone().unwrap();
    assert!((hours - 0.2).abs() < 1e-9, "6 flights of 120 s: {hours}");
    assert_eq!(out.model.rule, found.rule);
    assert_eq!(found.nominal_false_alarms, 0);
    // The nominal flights: all nominal, 120 s, on a seed none of the sets uses.
    let spec = cfg.rule_nominal_set(&cfg.rule_budget.unwrap()).unwrap();
    assert!(!cfg.seeds().contains(&spec.seed));
    let nominal = dataset::simulate_set(&spec).unwrap();
    assert_eq!(nominal.len(), 6);
    assert!(nominal.iter().all(|lf| lf.class == DamageCase::Nominal));
    let traces = evaluate::traces(&out.model, &nominal, false);
    for (lf, tr) in nominal.iter().zip(&traces) {
        assert_eq!(tr.t_s.last().copied(), Some(120.0));
        let o = evaluate::outcome(&out.model.rule, lf, tr, out.model.n_classes());
        assert_eq!(o.alert_s, None, "{}", out.model.rule);
    }
    let back = Model::from_bytes(&out.model.to_bytes()).unwrap();
    assert_eq!(back, out.model);
    let again = pipeline::train(&cfg).unwrap();
    assert_eq!(again.model.to_bytes(), out.model.to_bytes());
}
