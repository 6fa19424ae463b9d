//! How soon the response block can tell each damage from nominal flight under the autopilot:
//! the physical side of the detection-time curves.
//!
//! The signature survey ([`crate::sim::signatures`]) compares a damaged flight with its
//! still-air twin, so it sees what the damage does to the trimmed flight, not what it does to
//! the aircraft's answer to a gust. A surface's loss often changes little but that: on a mission
//! that needs no rudder, the rudder's loss shows only in how the yaw rate answers the yaw
//! damper's commands. This measures that answer directly, with the response block's own fit
//! ([`crate::features::response_fit`]): per axis of [`RESPONSE_AXES`], the least-squares
//! effectiveness `a` of `rate' = a command + b rate + c` over the last `T` seconds at 50 Hz, or
//! with `airflow` of `rate' = a command + b rate + d angle + c`, the axis's airflow angle
//! ([`crate::features::RESPONSE_AIRFLOW`]) taking the gust's own moment out of `a`.
//!
//! At each design point the autopilot flies the point's own mission, with turbulence and 1x
//! sensor noise; damage strikes at a drawn time in 20-40 s. A damaged flight's fit over
//! `[onset, onset + T]` is what a detector with a `T`-long response window sees `T` after the
//! onset. Its undamaged twin (same mission, same gusts and noise) gives the nominal fits, every
//! 0.5 s from 5 s on. A damaged fit counts as separated when its `a` on some axis lies outside
//! the nominal fits' central 99 % (0.5-99.5 % quantiles) of the same length and level: the
//! share of separated fits is the detection rate such a one-feature test would reach at 1 %
//! false positives per fit.

use std::fmt;

use crate::features::{N_RESPONSE, RESPONSE_AXES, response_fit};
use crate::sim::atmosphere::M_PER_FT;
use crate::sim::mission::Mission;
use crate::sim::{
    DamageCase, FlightSpec, Intensity, SimError, latin_hypercube, min_level_tas_kt, simulate,
};
use crate::stats::quantile;
use crate::telemetry::Flight;

/// The fit lengths, s.
pub const FIT_S: [f64; 4] = [0.5, 1.0, 2.0, 4.0];

/// The turbulence levels, each with 1x sensor noise.
pub const LEVELS: [(&str, Intensity); 3] = [
    ("noise only", Intensity::None),
    ("MIL light", Intensity::LIGHT),
    ("MIL moderate", Intensity::MODERATE),
];

/// The fit's grid rate, Hz (the closed-loop models').
pub const RATE_HZ: f64 = 50.0;

/// Per fit length: the share of damaged fits separated on each axis of [`RESPONSE_AXES`], and
/// on any of them (last).
pub type Shares = [[f64; 4]; FIT_S.len()];

/// The measurement.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Separability {
    /// Design points flown.
    pub points: usize,
    /// Per level, per damaged class: its [`Shares`].
    pub separated: Vec<(&'static str, Vec<(DamageCase, Shares)>)>,
    /// Per level, per fit length, per axis: the nominal fits' median `a`.
    pub nominal_median: Vec<[[f64; 3]; FIT_S.len()]>,
    /// Nominal fits per level and length.
    pub nominal_fits: usize,
    /// Whether the fits take the airflow angles.
    pub airflow: bool,
    /// Where the angles come from ([`Angles::describe`]).
    pub angles: String,
}

/// What the fits are made of: the airflow angles in them, and where those come from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FitInputs {
    /// Fit each axis with its airflow angle too.
    pub airflow: bool,
    /// Where the angles come from.
    pub angles: Angles,
}

/// Where the airflow angles of a fit come from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Angles {
    /// The true air-relative angles, gusts and all, as vanes would measure them (the
    /// simulator's AOA_SSA).
    #[default]
    Vanes,
    /// Derived from ground velocity, attitude and the steady wind
    /// ([`crate::ingest::air_data_of`]; the gusts are not in them), as the daemon derives them
    /// without AOA_SSA and ArduPlane computes its own AOA_SSA.
    Derived,
    /// In their place, what an accelerometer at the CG measures of the force the airflow makes:
    /// the lateral specific force for the roll and yaw axes (the side force, which sideslip
    /// makes) and the upward one for pitch (the lift, which angle of attack makes), in m/s^2,
    /// with white noise of `noise_mps2` (1 sigma) on each sample. The fit is affine in the
    /// angle, so a force proportional to it over the fit serves as well; the gusts are in it.
    Accelerometer {
        /// Noise on each sample, m/s^2.
        noise_mps2: f64,
        /// A first-order low-pass on the noisy force, Hz (0: none), as a companion would
        /// filter it.
        lowpass_hz: f64,
    },
}

impl Angles {
    /// What the report calls them.
    pub fn describe(&self) -> String {
        match self {
            Angles::Vanes => "the true airflow angles".into(),
            Angles::Derived => {
                "the airflow angles derived from ground velocity, attitude and the steady wind"
                    .into()
            }
            Angles::Accelerometer {
                noise_mps2,
                lowpass_hz,
            } => format!(
                "the accelerometer's lateral and upward specific force for the airflow angles ({noise_mps2} m/s^2 noise{})",
                if *lowpass_hz > 0.0 {
                    format!(", low-passed at {lowpass_hz} Hz")
                } else {
                    String::new()
                }
            ),
        }
    }
}

/// The flight of `run` with its sideslip channel replaced by the lateral specific force and
/// its angle-of-attack channel by the upward one, m/s^2, each sample with white noise of
/// `noise_mps2` drawn from `seed`, then through a first-order low-pass at `lowpass_hz` (0:
/// none) ([`Angles::Accelerometer`]).
fn with_accelerometer(
    run: crate::sim::SimRun,
    noise_mps2: f64,
    lowpass_hz: f64,
    seed: u64,
) -> Flight {
    use crate::telemetry::Channel;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut f = run.flight;
    // The first-order low-pass's gain per sample (1: none).
    let gain = if lowpass_hz > 0.0 {
        let dt = 1.0 / f.rate_hz;
        dt / (1.0 / (std::f64::consts::TAU * lowpass_hz) + dt)
    } else {
        1.0
    };
    let mut held: Option<[f64; 2]> = None;
    for (s, k) in f.samples.iter_mut().zip(&run.kinematics) {
        let [_, fy, fz] = k.specific_force_fps2.map(|v| v * M_PER_FT);
        let mut noise = || noise_mps2 * Distribution::<f64>::sample(&StandardNormal, &mut rng);
        let raw = [fy + noise(), -fz + noise()];
        let y = held.map_or(raw, |h| {
            std::array::from_fn(|i| h[i] + gain * (raw[i] - h[i]))
        });
        held = Some(y);
        s[Channel::Beta.index()] = y[0];
        s[Channel::Alpha.index()] = y[1];
    }
    f
}

/// The flight of `run` with its angle of attack and sideslip replaced by those derived from
/// its ground velocity, its (noisy) attitude channels and the steady wind, as a companion
/// computer derives them with a perfect wind estimate.
fn with_derived_air_data(run: crate::sim::SimRun) -> Flight {
    use crate::telemetry::Channel;
    let mut f = run.flight;
    for (s, k) in f.samples.iter_mut().zip(&run.kinematics) {
        let angles = [Channel::Roll, Channel::Pitch, Channel::Yaw].map(|c| s[c.index()]);
        let air = std::array::from_fn(|i| (k.v_ned_fps[i] - k.wind_ned_fps[i]) * M_PER_FT);
        if let Some([alpha, beta]) = crate::ingest::air_data_of(angles, air) {
            s[Channel::Alpha.index()] = alpha;
            s[Channel::Beta.index()] = beta;
        }
    }
    f
}

/// The effectiveness of each axis fitted over `[t0, t0 + len]` of `f` (on its own grid).
fn fit(f: &Flight, t0: f64, len: f64, airflow: bool) -> Option<[f64; 3]> {
    let i0 = ((t0 - f.t0_s) * f.rate_hz).round();
    let n = (len * f.rate_hz).round() as usize + 1;
    if i0 < 0.0 || i0 as usize + n > f.samples.len() {
        return None;
    }
    let i0 = i0 as usize;
    let r = response_fit(n, airflow, |j| f.samples[i0 + j]);
    // With the angles the block holds each axis's `a` without them, then with them.
    let a: [f64; N_RESPONSE / 2] = std::array::from_fn(|k| r[2 * k + usize::from(airflow)]);
    Some(a)
}

/// Fly `points` design points of the Latin hypercube `seed` and measure the separability of
/// fits made of `inputs`.
///
/// # Errors
/// [`SimError`] if a design point does not trim.
pub fn measure(points: usize, seed: u64, inputs: FitInputs) -> Result<Separability, SimError> {
    let FitInputs { airflow, angles } = inputs;
    let fly = |spec: &FlightSpec| -> Result<Flight, SimError> {
        let run = simulate(spec)?;
        Ok(match angles {
            Angles::Vanes => run.flight,
            Angles::Derived => with_derived_air_data(run),
            Angles::Accelerometer {
                noise_mps2,
                lowpass_hz,
            } => {
                // Each flight its own noise, drawn like the sensor noise from the flight's
                // noise seed (the same at every level), here with the class.
                let class = spec.damage.index() as u64 + 1;
                let seed = spec.noise_seed ^ class.wrapping_mul(0x2545_f491_4f6c_dd1d);
                with_accelerometer(run, noise_mps2, lowpass_hz, seed)
            }
        })
    };
    use rayon::prelude::*;
    let design = latin_hypercube(points, seed);
    let damaged = &DamageCase::ALL[1..];
    let longest = FIT_S[FIT_S.len() - 1];
    // Per point: per level, (nominal fits per length, damaged fits per class per length).
    type PerPoint = Vec<(Vec<Vec<[f64; 3]>>, Vec<Vec<Option<[f64; 3]>>>)>;
    let per: Vec<PerPoint> = design
        .par_iter()
        .enumerate()
        .map(|(i, d)| -> Result<PerPoint, SimError> {
            let s = seed
                .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                .wrapping_add(i as u64);
            let onset = 20.0 + ((s >> 11) % 4001) as f64 * 0.005;
            let duration = onset + longest + 0.1;
            let mission = Mission::generate(
                s,
                duration,
                d.altitude_ft,
                d.airspeed_kt,
                min_level_tas_kt(d)?,
            );
            LEVELS
                .iter()
                .map(|(_, turb)| {
                    let spec = |case: DamageCase| {
                        let mut f = FlightSpec::paper(*d, case);
                        f.mission = Some(mission.clone());
                        f.duration_s = duration;
                        f.onset_s = onset;
                        f.rate_hz = RATE_HZ;
                        f.turbulence = *turb;
                        f.sensor_noise = true;
                        f.noise_seed = s;
                        f
                    };
                    let twin = fly(&spec(DamageCase::Nominal))?;
                    let nominal = FIT_S
                        .iter()
                        .map(|&len| {
                            let mut out = Vec::new();
                            let mut t = 5.0;
                            while t + len <= duration - 0.05 {
                                out.extend(fit(&twin, t, len, airflow));
                                t += 0.5;
                            }
                            out
                        })
                        .collect();
                    let hit = damaged
                        .iter()
                        .map(|case| {
                            let f = fly(&spec(*case))?;
                            Ok(FIT_S
                                .iter()
                                .map(|&len| fit(&f, onset, len, airflow))
                                .collect())
                        })
                        .collect::<Result<_, SimError>>()?;
                    Ok((nominal, hit))
                })
                .collect()
        })
        .collect::<Result<_, _>>()?;
    let mut separated = Vec::new();
    let mut nominal_median = Vec::new();
    let mut nominal_fits = 0;
    for (l, (name, _)) in LEVELS.iter().enumerate() {
        // The nominal range of each length and axis.
        let mut range = [[(0.0, 0.0); 3]; FIT_S.len()];
        let mut med = [[0.0; 3]; FIT_S.len()];
        for (j, _) in FIT_S.iter().enumerate() {
            for k in 0..3 {
                let mut v: Vec<f64> = per
                    .iter()
                    .flat_map(|p| p[l].0[j].iter().map(|a| a[k]))
                    .collect();
                v.sort_by(f64::total_cmp);
                nominal_fits = v.len();
                range[j][k] = (quantile(&v, 0.005), quantile(&v, 0.995));
                med[j][k] = quantile(&v, 0.5);
            }
        }
        let classes = damaged
            .iter()
            .enumerate()
            .map(|(c, case)| {
                let share: Shares = std::array::from_fn(|j| {
                    let fits: Vec<[f64; 3]> = per.iter().filter_map(|p| p[l].1[c][j]).collect();
                    let n = fits.len().max(1) as f64;
                    let out = |a: &[f64; 3], k: usize| a[k] < range[j][k].0 || a[k] > range[j][k].1;
                    let mut s = [0.0; 4];
                    for a in &fits {
                        for (k, v) in s.iter_mut().take(3).enumerate() {
                            *v += f64::from(u8::from(out(a, k)));
                        }
                        s[3] += f64::from(u8::from((0..3).any(|k| out(a, k))));
                    }
                    s.map(|v| v / n)
                });
                (*case, share)
            })
            .collect();
        separated.push((*name, classes));
        nominal_median.push(med);
    }
    Ok(Separability {
        points,
        separated,
        nominal_median,
        nominal_fits,
        airflow,
        angles: angles.describe(),
    })
}

impl fmt::Display for Separability {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "response separability under the autopilot, {} design points: share of damaged fits (over [onset, onset + T] at {RATE_HZ} Hz{}) whose surface effectiveness lies outside the central 99 % of {} nominal fits of the same length, by axis and on any",
            self.points,
            if self.airflow {
                format!(", with {}", self.angles)
            } else {
                String::new()
            },
            self.nominal_fits
        )?;
        let axes: Vec<&str> = RESPONSE_AXES.iter().map(|(c, _)| c.name()).collect();
        for (l, (level, classes)) in self.separated.iter().enumerate() {
            writeln!(f, "{level} (1x sensor noise)")?;
            write!(f, "  {:<12}", "T (s)")?;
            for t in FIT_S {
                write!(f, "{:>28}", format!("{t}: ail / ele / rud / any"))?;
            }
            writeln!(f)?;
            for (case, share) in classes {
                write!(f, "  {:<12}", case.name())?;
                for s in share {
                    write!(
                        f,
                        "{:>28}",
                        format!("{:.2} / {:.2} / {:.2} / {:.2}", s[0], s[1], s[2], s[3])
                    )?;
                }
                writeln!(f)?;
            }
            write!(f, "  {:<12}", "nominal a")?;
            for m in &self.nominal_median[l] {
                write!(
                    f,
                    "{:>28}",
                    format!("{:.4} / {:.4} / {:.4}", m[0], m[1], m[2])
                )?;
            }
            writeln!(f, "  (median; {})", axes.join(", "))?;
        }
        Ok(())
    }
}
