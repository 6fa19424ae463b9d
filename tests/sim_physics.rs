//! Each test names the figure it checks against: shared `gtm/FACTS.md` sections 2.4 (trim and
//! modes), 3.5 (NASA's example-6 damage signatures) and 8 (distances from the nominal path).

use damage_monitor::sim::airframe::{G, MassProperties};
use damage_monitor::sim::dynamics::ix;
use damage_monitor::sim::{
    self, DamageCase, DesignPoint, FlightSpec, Intensity, Simulator, closed_loop, latin_hypercube,
    mission, trim,
};
use damage_monitor::telemetry::end_distance_m;
use damage_monitor::telemetry::{Channel, Flight};

fn fly(d: DesignPoint, c: DamageCase) -> Flight {
    sim::simulate(&FlightSpec::paper(d, c)).unwrap().flight
}

fn col(f: &Flight, c: Channel, t0: f64, t1: f64) -> Vec<f64> {
    f.samples
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            let t = f.time_s(*i);
            t >= t0 - 1e-9 && t <= t1 + 1e-9
        })
        .map(|(_, s)| s[c.index()])
        .collect()
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// NASA's example-6 aircraft: v1308 weight and inertia, 97 kt TAS (95 kt EAS at 800 ft).
fn example6() -> DesignPoint {
    let mut d = DesignPoint::nominal();
    d.wind_speed_kt = 0.0;
    d.airspeed_kt = 97.0;
    d.weight_lb = 57.75;
    d.ixx = 1.221;
    d.iyy = 4.655;
    d.izz = 5.587;
    d.ixz = 0.274;
    d.iyz = 0.0;
    d.ixy = 0.006;
    d
}

#[test]
fn every_design_point_trims_with_residuals_below_1e_6_and_none_is_dropped() {
    let pts = latin_hypercube(600, 2024);
    let mut raised = 0;
    for (k, d) in pts.iter().enumerate() {
        let sim = Simulator::new(&FlightSpec::paper(*d, DamageCase::Nominal))
            .unwrap_or_else(|e| panic!("design point {k} dropped: {e}"));
        let t = sim.trim_report();
        assert!(
            t.residual_max < 1e-6,
            "point {k}: residual {}",
            t.residual_max
        );
        assert!(t.alpha_deg <= trim::ALPHA_TRIM_MAX_DEG + 1e-9);
        assert!(t.tas_kt >= t.design_tas_kt - 1e-9);
        if t.tas_kt > t.design_tas_kt + 1e-6 {
            raised += 1;
            // Raised points fly at the alpha limit, no faster than needed.
            assert!((t.alpha_deg - trim::ALPHA_TRIM_MAX_DEG).abs() < 1e-6);
        }
    }
    // The slow, heavy corner cannot be trimmed at its own airspeed (FACTS.md 2.4); most of the
    // design can.
    assert!(raised > 30 && raised < 300, "{raised} of 600 raised");
}

#[test]
fn nominal_flights_hold_45_degrees_of_bank_for_8_seconds() {
    for (k, d) in latin_hypercube(100, 5).into_iter().enumerate() {
        let f = fly(d, DamageCase::Nominal);
        assert_eq!(f.samples.len(), 1601);
        let roll = col(&f, Channel::Roll, 0.0, 8.0);
        let worst = roll.iter().fold(0.0f64, |m, r| m.max((r - 45.0).abs()));
        assert!(
            worst <= 3.0,
            "point {k}: bank strays {worst:.2} deg from 45"
        );
    }
}

/// Turn rate and load factor of the simulator's own state.
fn turn_errors(sim: &Simulator) -> (f64, f64) {
    let x = sim.state();
    let ac = sim.aircraft();
    let e = ac.eval(x);
    let [phi, theta, _] = sim::dynamics::euler(x);
    let psi_dot = (x[ix::Q] * phi.sin() + x[ix::R] * phi.cos()) / theta.cos();
    let want = G * phi.tan() / e.tas;
    let n = e.force.norm() / (ac.mass.mass * G);
    ((psi_dot / want - 1.0).abs(), (n * phi.cos() - 1.0).abs())
}

#[test]
fn nominal_flights_obey_the_steady_turn_relations_within_3_percent() {
    for (k, mut d) in latin_hypercube(60, 6).into_iter().enumerate() {
        // At the trim alpha (no initial offset) the whole flight is a steady turn.
        d.alpha_deg = 3.0;
        let mut sim = Simulator::new(&FlightSpec::paper(d, DamageCase::Nominal)).unwrap();
        let mut worst = (0.0f64, 0.0f64);
        while sim.next_sample().is_some() {
            let (a, b) = turn_errors(&sim);
            worst = (worst.0.max(a), worst.1.max(b));
        }
        assert!(
            worst.0 < 0.03,
            "point {k}: yaw rate off g tan(phi)/V by {:.2} %",
            100.0 * worst.0
        );
        assert!(
            worst.1 < 0.03,
            "point {k}: load factor off 1/cos(phi) by {:.2} %",
            100.0 * worst.1
        );
    }
    // With the design's alpha offset the initial pitch transient has died out after 2 s.
    for (k, d) in latin_hypercube(60, 7).into_iter().enumerate() {
        let mut sim = Simulator::new(&FlightSpec::paper(d, DamageCase::Nominal)).unwrap();
        let mut worst = 0.0f64;
        while let Some((t, _)) = sim.next_sample() {
            if t >= 2.0 {
                worst = worst.max(turn_errors(&sim).0);
            }
        }
        assert!(
            worst < 0.03,
            "point {k}: yaw rate off by {:.2} % after 2 s",
            100.0 * worst
        );
    }
}

#[test]
fn short_period_and_phugoid_match_nasa_within_20_percent() {
    // NASA example 3 (FACTS.md 2.4), v1308 aircraft at a level trim: short period 1.58 Hz
    // (alpha 2 deg) and 1.23 Hz (4 deg); phugoid 0.030 Hz and 0.042 Hz.
    let mut ac = sim::aircraft_for(&DesignPoint::nominal()).unwrap();
    ac.mass = MassProperties::new(
        57.75,
        [-4.7475, -0.0118, -0.9761],
        [1.221, 4.655, 5.587, 0.274, 0.0, 0.006],
    )
    .unwrap();
    for (alpha, sp_hz, ph_hz) in [(2.0f64, 1.58, 0.030), (4.0, 1.23, 0.042)] {
        let t = trim::trim(
            &ac,
            &trim::TrimTarget {
                altitude_ft: 800.0,
                bank: 0.0,
                gamma: 0.0,
                heading: 0.0,
                hold: trim::Hold::Alpha(alpha.to_radians()),
            },
        )
        .unwrap();
        let (sp, ph) = trim::longitudinal_modes(&ac, &t);
        assert!(
            (sp.freq_hz / sp_hz - 1.0).abs() < 0.2,
            "alpha {alpha}: short period {sp:?}"
        );
        assert!(
            (ph.freq_hz / ph_hz - 1.0).abs() < 0.2,
            "alpha {alpha}: phugoid {ph:?}"
        );
        assert!(sp.zeta > 0.3 && sp.zeta < 0.6, "{sp:?}");
    }
}

#[test]
fn example6_trim_matches_nasa() {
    // NASA example 6: alpha about 4.6 deg, q and r about +8 deg/s, heading rising ~11 deg/s.
    let sim = Simulator::new(&FlightSpec::paper(example6(), DamageCase::Nominal)).unwrap();
    let t = sim.trim_report();
    assert!((t.alpha_deg - 4.6).abs() < 0.5, "{t:?}");
    assert!((t.turn_rate_dps - 11.0).abs() < 1.5, "{t:?}");
    let q = sim.state()[ix::Q].to_degrees();
    assert!((q - 8.0).abs() < 1.0, "q {q}");
}

/// A set of design points: NASA's example-6 aircraft and a Latin hypercube.
fn signature_points() -> Vec<DesignPoint> {
    let mut v = vec![example6()];
    v.extend(latin_hypercube(30, 8));
    v
}

#[test]
fn wing_damage_rolls_left_hard_within_one_second() {
    for (k, d) in signature_points().into_iter().enumerate() {
        let f = fly(d, DamageCase::Wing);
        let p = col(&f, Channel::P, 5.0, 6.0);
        assert!(
            min(&p) < -60.0,
            "point {k}: p only reaches {:.1} deg/s",
            min(&p)
        );
        let roll = col(&f, Channel::Roll, 5.0, 6.0);
        assert!(
            min(&roll) < 0.0,
            "point {k}: bank still {:.1} deg after 1 s",
            min(&roll)
        );
    }
}

#[test]
fn stabilizer_damage_pitches_nose_down() {
    for (k, d) in signature_points().into_iter().enumerate() {
        let nom = fly(d, DamageCase::Nominal);
        let f = fly(d, DamageCase::Stabilizer);
        let q = col(&f, Channel::Q, 5.0, 6.0);
        let q_nom = col(&nom, Channel::Q, 5.0, 6.0);
        assert!(
            min(&q) < min(&q_nom) - 5.0,
            "point {k}: q {:.1} vs {:.1}",
            min(&q),
            min(&q_nom)
        );
        let a = col(&f, Channel::Alpha, 6.0, 6.0)[0];
        let a0 = col(&f, Channel::Alpha, 5.0, 5.0)[0];
        assert!(a < a0 - 1.5, "point {k}: alpha {a0:.2} -> {a:.2}");
        let g = col(&f, Channel::Gamma, 8.0, 8.0)[0];
        assert!(g < -5.0, "point {k}: flight path {g:.1} deg at 8 s");
    }
}

#[test]
fn tail_damage_departs_in_sideslip() {
    // NASA's example 6 (95 kt) departs about 1.5 s after onset; slower aircraft take longer,
    // so the flights run to 10 s here.
    let mut times = Vec::new();
    for (k, d) in signature_points().into_iter().enumerate() {
        let mut spec = FlightSpec::paper(d, DamageCase::Tail);
        spec.duration_s = 10.0;
        let f = sim::simulate(&spec).unwrap().flight;
        let before = max_abs(&col(&f, Channel::Beta, 0.0, 5.0));
        assert!(before < 0.1, "point {k}: |beta| {before:.2} before onset");
        let beta = col(&f, Channel::Beta, 5.0, 10.0);
        let i = beta.iter().position(|b| b.abs() > 10.0).unwrap_or_else(|| {
            panic!(
                "point {k}: |beta| stays below 10 deg, max {:.1}",
                max_abs(&beta)
            )
        });
        times.push(i as f64 / f.rate_hz);
    }
    let example6 = times[0];
    assert!(
        example6 < 2.5,
        "example 6 departs {example6:.2} s after onset"
    );
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    assert!(
        median < 3.0,
        "median departure {median:.2} s after onset: {times:?}"
    );
}

#[test]
fn elevator_and_rudder_damage_are_mild_and_rudder_deviates_least() {
    let mut mean = [0.0f64; 6];
    let pts = signature_points();
    for (k, d) in pts.iter().enumerate() {
        let nom = fly(*d, DamageCase::Nominal);
        let mut dev = [0.0f64; 6];
        for c in DamageCase::DAMAGED {
            let f = fly(*d, c);
            dev[c.index()] = end_distance_m(&nom, &f);
            mean[c.index()] += dev[c.index()] / pts.len() as f64;
            if matches!(c, DamageCase::Elevator | DamageCase::Rudder) {
                let p = max_abs(&col(&f, Channel::P, 5.0, 8.0));
                let b = max_abs(&col(&f, Channel::Beta, 5.0, 8.0));
                assert!(
                    p < 30.0 && b < 2.0,
                    "point {k} {c}: |p| {p:.1} deg/s, |beta| {b:.2} deg"
                );
            }
        }
        let least = DamageCase::DAMAGED
            .into_iter()
            .min_by(|a, b| dev[a.index()].total_cmp(&dev[b.index()]))
            .unwrap();
        assert_eq!(least, DamageCase::Rudder, "point {k}: deviations {dev:?}");
    }
    // The rudder case is also the least on average, and well below the others (FACTS.md 8).
    let r = mean[DamageCase::Rudder.index()];
    for c in [
        DamageCase::Wing,
        DamageCase::Elevator,
        DamageCase::Stabilizer,
        DamageCase::Tail,
    ] {
        assert!(
            mean[c.index()] > 1.5 * r,
            "{c}: {:.1} m vs rudder {r:.1} m",
            mean[c.index()]
        );
    }
}

#[test]
fn same_seed_same_flight_bit_for_bit_and_classes_share_the_design_point() {
    let d = DesignPoint::from_seed(77);
    assert_eq!(d, DesignPoint::from_seed(77));
    let mut spec = FlightSpec::paper(d, DamageCase::Elevator);
    spec.turbulence = Intensity::NasaModerate;
    spec.sensor_noise = true;
    spec.noise_seed = 77;
    let a = sim::simulate(&spec).unwrap().flight;
    let b = sim::simulate(&spec).unwrap().flight;
    assert_eq!(a, b);
    // Before onset the damaged and nominal flights are the same flight.
    let nom = fly(d, DamageCase::Nominal);
    let wing = fly(d, DamageCase::Wing);
    assert_eq!(nom.samples[..1000], wing.samples[..1000]);
    assert_ne!(nom.samples[1100], wing.samples[1100]);
    // Turbulence and noise change the flight, and another seed changes them.
    let mut other = spec.clone();
    other.noise_seed = 78;
    assert_ne!(sim::simulate(&other).unwrap().flight, a);
}

#[test]
fn every_input_measurably_changes_the_trajectory() {
    let base = DesignPoint::nominal();
    let f0 = fly(base, DamageCase::Nominal);
    for (k, inp) in sim::design::INPUTS.iter().enumerate() {
        let mut a = base.to_array();
        a[k] += 0.1 * (inp.hi - inp.lo);
        let f = fly(DesignPoint::from_array(&a), DamageCase::Nominal);
        // Largest change of any channel, relative to that channel's spread in the base flight.
        let mut worst = 0.0f64;
        for c in damage_monitor::telemetry::Channel::KINEMATIC {
            let (x, y) = (f0.column(c), f.column(c));
            let spread = x
                .iter()
                .fold(0.0f64, |m, v| m.max((v - x[0]).abs()))
                .max(1e-9);
            let d = x
                .iter()
                .zip(&y)
                .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
            worst = worst.max(d / spread);
        }
        assert!(
            worst > 1e-3,
            "{}: the trajectory changes by only {worst:.2e}",
            inp.name
        );
    }
}

#[test]
fn output_rate_decimates_the_integration_grid() {
    let d = DesignPoint::from_seed(4);
    let full = fly(d, DamageCase::Rudder);
    let mut spec = FlightSpec::paper(d, DamageCase::Rudder);
    spec.rate_hz = 50.0;
    let low = sim::simulate(&spec).unwrap().flight;
    assert_eq!(low.samples.len(), 401);
    for (i, s) in low.samples.iter().enumerate() {
        assert_eq!(*s, full.samples[4 * i]);
    }
}

// === The autopilot (closed loop) ===

/// The step mission flown at a design point's airspeed, raised to the mission floor for a
/// 30 deg turn and capped so that its +10 kt step stays under the mission ceiling.
fn step_speed(d: &DesignPoint) -> f64 {
    let vmin = sim::min_level_tas_kt(d).unwrap();
    d.airspeed_kt
        .max(mission::min_tas_kt(vmin, 30.0))
        .min(mission::TAS_MAX_KT - 10.0)
}

/// In still air, in steady segments (15 s after each change), the autopilot holds the
/// demanded bank within 2 deg, altitude within 15 ft and airspeed within 2 kt, and a bank
/// change overshoots by at most 20 %: at 40 design points (light and heavy, slow and fast),
/// through 30 and 20 deg turns both ways, a 4 deg climb and descent and a 10 kt speed step.
#[test]
fn the_autopilot_holds_bank_altitude_and_airspeed_and_overshoots_a_bank_change_little() {
    for seed in 1..=40 {
        let d = DesignPoint::from_seed(seed);
        let v = step_speed(&d);
        let r = closed_loop::fly(
            d,
            closed_loop::step_mission(v),
            230.0,
            Intensity::None,
            DamageCase::Nominal,
            0.0,
            seed,
        )
        .unwrap();
        let h = r.holds;
        assert_eq!(r.segments_flown, 8, "seed {seed}");
        assert!(h.bank_deg <= 2.0, "seed {seed}: {h:?}");
        assert!(h.altitude_ft <= 15.0, "seed {seed}: {h:?}");
        assert!(h.airspeed_kt <= 2.0, "seed {seed}: {h:?}");
        assert!(h.bank_overshoot_pct <= 20.0, "seed {seed}: {h:?}");
        assert!(!r.envelope.departed(), "seed {seed}: {:?}", r.envelope);
        // The turns were flown: 30 deg of bank reached.
        assert!(
            r.envelope.bank_max_deg > 29.0,
            "seed {seed}: {:?}",
            r.envelope
        );
    }
}

/// A 30-minute mission (turns both ways, climbs and descents, speed changes) stays inside the
/// envelope in still air and in moderate turbulence: no departure, every segment flown. Still
/// air: the holds above and alpha under 12 deg. NASA's moderate preset: within 40 ft, 8 kt and
/// alpha 12 deg. MIL-F-8785C moderate (W20 30 kt, rotary gusts; measured 46 ft, 6.4 kt, alpha
/// 12.1 deg at this seed): within 60 ft, 10 kt and alpha 14 deg.
#[test]
fn a_half_hour_mission_stays_in_the_envelope_in_still_air_and_moderate_turbulence() {
    for (turbulence, seed, alt_max, spd_max, alpha_max) in [
        (Intensity::None, 3, 15.0, 2.0, 12.0),
        (Intensity::NasaModerate, 4, 40.0, 8.0, 12.0),
        (Intensity::MODERATE, 4, 60.0, 10.0, 14.0),
    ] {
        let d = DesignPoint::from_seed(seed);
        let vmin = sim::min_level_tas_kt(&d).unwrap();
        let m = mission::Mission::generate(seed, 1800.0, d.altitude_ft, d.airspeed_kt, vmin);
        let kinds = |f: fn(&mission::Maneuver) -> bool| {
            m.segments.iter().filter(|s| f(&s.maneuver)).count()
        };
        use mission::Maneuver::{Climb, Turn};
        assert!(kinds(|k| matches!(k, Turn { bank_deg } if *bank_deg > 0.0)) > 0);
        assert!(kinds(|k| matches!(k, Turn { bank_deg } if *bank_deg < 0.0)) > 0);
        assert!(kinds(|k| matches!(k, Climb { gamma_deg } if *gamma_deg > 0.0)) > 0);
        assert!(kinds(|k| matches!(k, Climb { gamma_deg } if *gamma_deg < 0.0)) > 0);
        let r = closed_loop::fly(
            d,
            m.clone(),
            1800.0,
            turbulence,
            DamageCase::Nominal,
            0.0,
            seed,
        )
        .unwrap();
        let (h, e) = (r.holds, r.envelope);
        assert_eq!(r.segments_flown, m.segments.len(), "{turbulence:?}");
        assert!(!e.departed(), "{turbulence:?}: {e:?}");
        assert!(e.alpha_max_deg < alpha_max, "{turbulence:?}: {e:?}");
        assert!(
            h.altitude_ft <= alt_max && h.airspeed_kt <= spd_max,
            "{turbulence:?}: {h:?}"
        );
    }
}

/// What each damage does under the autopilot, at three design points (light and slow, middle,
/// heavy and fast), damage 40 s into the step mission, which then turns 20 deg left, climbs,
/// speeds up and descends: the autopilot flies on with the surfaces that remain. The table is
/// what was measured (docs/simulator.md); the test keeps it from changing unnoticed.
#[test]
fn damage_under_the_autopilot_is_held_saturated_or_departs_as_documented() {
    let documented = DOCUMENTED_DAMAGE_OUTCOMES;
    let mut seen = Vec::new();
    for (seed, row) in documented {
        let d = DesignPoint::from_seed(seed);
        let v = step_speed(&d);
        for (case, want) in DamageCase::DAMAGED.into_iter().zip(row) {
            let r = closed_loop::fly(
                d,
                closed_loop::step_mission(v),
                230.0,
                Intensity::None,
                case,
                40.0,
                seed,
            )
            .unwrap();
            seen.push(format!(
                "seed {seed} {case}: {:?} (surfaces at a limit {:.2}, throttle {:.2}, alpha max {:.1}, bank max {:.1})",
                r.outcome(),
                r.envelope.surface_saturated,
                r.envelope.throttle_saturated,
                r.envelope.alpha_max_deg,
                r.envelope.bank_max_deg
            ));
            if r.outcome() != want {
                seen.push(format!("  ^ documented {want:?}"));
            }
        }
    }
    let report = seen.join("\n");
    assert!(!report.contains("documented"), "{report}");
}

/// The paper protocol's flights are what they were before the autopilot: the open-loop turn's
/// samples, pinned by their checksum for three flights.
#[test]
fn the_paper_protocol_flights_are_unchanged_by_the_closed_loop_scenario() {
    let sum = |seed: u64, case: DamageCase| {
        let f = fly(DesignPoint::from_seed(seed), case);
        let mut h = crc32fast::Hasher::new();
        // The kinematic channels (the commands beside them came later).
        for s in &f.samples {
            for v in &s[..damage_monitor::telemetry::N_KINEMATIC] {
                h.update(&v.to_le_bytes());
            }
        }
        h.finalize()
    };
    assert_eq!(
        [
            sum(3, DamageCase::Wing),
            sum(8, DamageCase::Nominal),
            sum(41, DamageCase::Tail)
        ],
        PAPER_FLIGHT_CRC32
    );
}

/// The measured outcome of each damage (wing, elevator, stabilizer, rudder, tail) under the
/// autopilot at three design points. Wing: held wings level on the one aileron left, then
/// departs rolling left in the mission's left turn (the right aileron at its limit). Tail:
/// without the fin the aircraft is directionally unstable and departs in sideslip (as open
/// loop). Elevator, stabilizer, rudder: held, no command at its limit.
const DOCUMENTED_DAMAGE_OUTCOMES: [(u64, [closed_loop::Outcome; 5]); 3] = {
    use closed_loop::Outcome::{Departed, Held};
    [
        (9, [Departed, Held, Held, Held, Departed]),
        (1, [Departed, Held, Held, Held, Departed]),
        (2, [Departed, Held, Held, Held, Departed]),
    ]
};

/// The checksums of the paper flights above, as the simulator gave them before the closed-loop
/// scenario existed (their CSVs compared byte for byte against that build's `sim --out`).
const PAPER_FLIGHT_CRC32: [u32; 3] = [0x1b3f_8204, 0x4670_67f9, 0x4ecb_7972];

/// Under the autopilot, damage's kinematic signature against what MIL-F-8785C turbulence and
/// sensor noise do in the same fraction of a second (`survey --scenario closed-loop
/// --signatures`): the wing's roll-rate step stands far above light turbulence, while the
/// rudder's and the vertical tail's first half-second sink below it, and only sensor noise
/// leaves the stabilizer's pitch-down clear. The physical limit behind the closed-loop models'
/// misses (docs/validation.md).
#[test]
fn under_the_autopilot_light_turbulence_buries_all_but_the_wing_within_half_a_second() {
    use damage_monitor::sim::signatures::measure;
    let s = measure(6, 1).unwrap();
    let class = |c: DamageCase| s.signature.iter().position(|(d, _)| *d == c).unwrap();
    let (noise, light) = (0, 1);
    let best = |c, l| {
        (0..2)
            .map(|k| s.snr(class(c), k, l, false).0)
            .fold(0.0, f64::max)
    };
    assert!(best(DamageCase::Wing, light) > 4.0, "{s}");
    assert!(best(DamageCase::Stabilizer, noise) > 5.0, "{s}");
    assert!(best(DamageCase::Stabilizer, light) < 2.0, "{s}");
    assert!(best(DamageCase::Rudder, light) < 0.5, "{s}");
    assert!(best(DamageCase::Tail, light) < 0.5, "{s}");
    // Turbulence, not noise, is the disturbance: light's pitch-rate spread is many times noise's.
    let q = 3;
    assert!(
        s.disturbance[light].1[0][q] > 5.0 * s.disturbance[noise].1[0][q],
        "{s}"
    );
}

/// Under the autopilot in the standard's light turbulence, each surface's fitted effectiveness
/// (the response block's `a`, `survey --responses`) barely leaves its nominal range within half
/// a second of the rudder's or the elevator's loss, while the vertical tail's loss moves it in
/// most flights within two seconds, and the elevator's in more as the fit grows: the physical
/// limit behind those classes' detection times (docs/validation.md). With the airflow angles in
/// the fit (`--response-airflow`) the gust's own moment leaves `a`, and the rudder's loss shows
/// within two seconds too, though still not within half a second; not with sideslip derived
/// from ground velocity and wind (`--derived-air-data`), which does not carry the gusts. The
/// accelerometer's side force carries them (`--accelerometer 0`), but not through 0.3 m/s^2
/// of noise.
#[test]
#[cfg(feature = "train")]
fn the_response_fit_finds_the_fin_within_two_seconds_and_with_the_airflow_the_rudder_too() {
    use damage_monitor::train::separability::{Angles, FitInputs, measure};
    let s = measure(8, 1, FitInputs::default()).unwrap();
    let (level, light) = &s.separated[1];
    assert_eq!(*level, "MIL light");
    let any = |c: DamageCase, j: usize| light.iter().find(|(d, _)| *d == c).unwrap().1[j][3];
    assert!(any(DamageCase::Rudder, 0) < 0.3, "{s}");
    assert!(any(DamageCase::Elevator, 0) < 0.3, "{s}");
    assert!(any(DamageCase::Tail, 2) > 0.7, "{s}");
    assert!(
        any(DamageCase::Elevator, 3) > any(DamageCase::Elevator, 0) + 0.3,
        "{s}"
    );
    let airflow = FitInputs {
        airflow: true,
        ..FitInputs::default()
    };
    let a = measure(8, 1, airflow).unwrap();
    let (_, air) = &a.separated[1];
    let with = |c: DamageCase, j: usize| air.iter().find(|(d, _)| *d == c).unwrap().1[j][3];
    assert!(with(DamageCase::Rudder, 0) < 0.3, "{a}");
    assert!(with(DamageCase::Rudder, 2) > 0.7, "{a}");
    assert!(
        with(DamageCase::Rudder, 2) > any(DamageCase::Rudder, 2) + 0.4,
        "{a}\n{s}"
    );
    // With sideslip derived from ground velocity and the steady wind, as every stock autopilot
    // gives it, the gusts are not in the angle and the rudder's loss stays hidden at 2 s, while
    // the elevator's still shows with derived angle of attack.
    let d = measure(
        8,
        1,
        FitInputs {
            airflow: true,
            angles: Angles::Derived,
        },
    )
    .unwrap();
    let (_, der) = &d.separated[1];
    let derived = |c: DamageCase, j: usize| der.iter().find(|(x, _)| *x == c).unwrap().1[j][3];
    assert!(derived(DamageCase::Rudder, 2) < 0.4, "{d}");
    assert!(
        derived(DamageCase::Rudder, 2) + 0.4 < with(DamageCase::Rudder, 2),
        "{d}\n{a}"
    );
    assert!(
        derived(DamageCase::Elevator, 2) > any(DamageCase::Elevator, 2),
        "{d}\n{s}"
    );
    // The accelerometer's side force carries the gust's sideslip: in the angle's place,
    // noise-free, it tells the rudder's loss at 4 s where the derived angle does not. With
    // 0.3 m/s^2 of noise on each sample it no longer does.
    let acc = |noise_mps2: f64| {
        let m = measure(
            8,
            1,
            FitInputs {
                airflow: true,
                angles: Angles::Accelerometer {
                    noise_mps2,
                    lowpass_hz: 0.0,
                },
            },
        )
        .unwrap();
        let rudder = m.separated[1]
            .1
            .iter()
            .find(|(x, _)| *x == DamageCase::Rudder)
            .unwrap()
            .1[3][3];
        (rudder, m)
    };
    let (clean, c) = acc(0.0);
    assert!(clean > derived(DamageCase::Rudder, 3) + 0.5, "{c}\n{d}");
    let (noisy, n) = acc(0.3);
    assert!(noisy + 0.5 < clean, "{n}\n{c}");
}
