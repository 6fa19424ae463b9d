//! How large each damage's signature is under the autopilot, in the kinematic channels and in
//! the autopilot's commands, against what gusts and sensor noise do to the same channels in the
//! same time: the physical limit of detecting damage within a fraction of a second.
//!
//! At each design point the autopilot flies the point's own mission ([`Mission::generate`]);
//! damage strikes at a drawn time in a steady stretch. The signature of a class at a lag `tau`
//! is the difference between the damaged flight and its undamaged twin (same mission, still
//! air, perfect sensors) `tau` after the onset: what the damage changed. The disturbance at a
//! level is what turbulence and 1x sensor noise change in the same channel over the same `tau`
//! in a nominal flight: `d(t + tau) - d(t)`, where `d` is that flight minus its still-air,
//! noise-free twin. The ratio of the median signature to the disturbance's standard deviation
//! is the signal-to-noise ratio a detector looking `tau` back has to work with.
//!
//! The commands' disturbance is what the gusts make the autopilot do. The simulated autopilot
//! flies on the true state, so sensor noise never reaches its commands: without turbulence their
//! disturbance is zero and their ratio infinite (`inf`), which a real autopilot flying on its
//! estimator's output would not give. The signature is measured in still air, so it shows what
//! the damage does to the trimmed flight, not what it does to the aircraft's answer to a gust
//! (the rudder's loss, on a mission that needs no rudder, changes almost nothing but that).

use std::fmt;

use super::mission::Mission;
use super::{
    DamageCase, FlightSpec, Intensity, SimError, latin_hypercube, min_level_tas_kt, simulate,
};
use crate::stats::quantile;
use crate::telemetry::{Channel, Flight};

/// The channels compared: five kinematic ones, then the autopilot's three surface commands
/// (SERVO_OUTPUT_RAW, percent of throw), which answer the damage rather than the gust.
pub const CHANNELS: [Channel; 8] = [
    Channel::Alpha,
    Channel::Beta,
    Channel::P,
    Channel::Q,
    Channel::R,
    Channel::AileronCommand,
    Channel::ElevatorCommand,
    Channel::RudderCommand,
];

/// How many of [`CHANNELS`] are kinematic (the rest are commands).
pub const N_KINEMATIC: usize = 5;

/// The lags, s.
pub const LAGS_S: [f64; 4] = [0.2, 0.5, 1.0, 2.0];

/// One value per lag and channel.
pub type PerLag = [[f64; CHANNELS.len()]; LAGS_S.len()];

/// The disturbance levels, with 1x sensor noise each.
pub const LEVELS: [(&str, Intensity); 3] = [
    ("noise only", Intensity::None),
    ("MIL light", Intensity::LIGHT),
    ("MIL moderate", Intensity::MODERATE),
];

/// The measurement.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Signatures {
    /// Design points flown.
    pub points: usize,
    /// Per damaged class, per lag: the median |signature| of each channel (deg, deg/s, %).
    pub signature: Vec<(DamageCase, PerLag)>,
    /// Per level, per lag: the standard deviation of each channel's disturbance.
    pub disturbance: Vec<(&'static str, PerLag)>,
}

impl Signatures {
    /// The best signal-to-noise ratio of `class` at lag `k` against level `l` over the
    /// kinematic channels, or over all of them (`commands`).
    pub fn snr(&self, class: usize, k: usize, l: usize, commands: bool) -> (f64, Channel) {
        let s = &self.signature[class].1[k];
        let d = &self.disturbance[l].1[k];
        let n = if commands {
            CHANNELS.len()
        } else {
            N_KINEMATIC
        };
        (0..n)
            .map(|c| {
                let r = if d[c] > 0.0 {
                    s[c] / d[c]
                } else if s[c] > 0.0 {
                    f64::INFINITY
                } else {
                    0.0
                };
                (r, CHANNELS[c])
            })
            .fold((0.0, Channel::Alpha), |a, b| if b.0 > a.0 { b } else { a })
    }
}

fn at(f: &Flight, t: f64, c: Channel) -> f64 {
    let i = ((t - f.t0_s) * f.rate_hz).round().max(0.0) as usize;
    f.samples[i.min(f.samples.len() - 1)][c.index()]
}

/// Fly `points` design points of the Latin hypercube `seed` and measure the signatures and the
/// disturbances.
///
/// # Errors
/// [`SimError`] if a design point does not trim.
pub fn measure(points: usize, seed: u64) -> Result<Signatures, SimError> {
    let design = latin_hypercube(points, seed);
    let damaged = &DamageCase::ALL[1..];
    type Draws = [[Vec<f64>; CHANNELS.len()]; LAGS_S.len()];
    let mut sig: Vec<Draws> = damaged.iter().map(|_| Default::default()).collect();
    let mut dist: Vec<Draws> = LEVELS.iter().map(|_| Default::default()).collect();
    for (i, d) in design.iter().enumerate() {
        let s = seed
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add(i as u64);
        // Onset 20-40 s, drawn from the point's seed; the longest lag of flight after it.
        let onset = 20.0 + ((s >> 11) % 4001) as f64 * 0.005;
        let duration = onset + LAGS_S[LAGS_S.len() - 1] + 0.05;
        let mission = Mission::generate(
            s,
            duration,
            d.altitude_ft,
            d.airspeed_kt,
            min_level_tas_kt(d)?,
        );
        let spec = |case: DamageCase, turb: Intensity, noise: bool| {
            let mut f = FlightSpec::paper(*d, case);
            f.mission = Some(mission.clone());
            f.duration_s = duration;
            f.onset_s = onset;
            f.turbulence = turb;
            f.sensor_noise = noise;
            f.noise_seed = s;
            f
        };
        let twin = simulate(&spec(DamageCase::Nominal, Intensity::None, false))?.flight;
        for (k, case) in damaged.iter().enumerate() {
            let f = simulate(&spec(*case, Intensity::None, false))?.flight;
            for (j, tau) in LAGS_S.iter().enumerate() {
                for (c, ch) in CHANNELS.iter().enumerate() {
                    sig[k][j][c]
                        .push((at(&f, onset + tau, *ch) - at(&twin, onset + tau, *ch)).abs());
                }
            }
        }
        for (l, (_, turb)) in LEVELS.iter().enumerate() {
            let f = simulate(&spec(DamageCase::Nominal, *turb, true))?.flight;
            let dd = |t: f64, ch: Channel| at(&f, t, ch) - at(&twin, t, ch);
            for (j, tau) in LAGS_S.iter().enumerate() {
                let mut t = 5.0;
                while t + tau < duration {
                    for (c, ch) in CHANNELS.iter().enumerate() {
                        dist[l][j][c].push(dd(t + tau, *ch) - dd(t, *ch));
                    }
                    t += 0.25;
                }
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        quantile(v, 0.5)
    };
    let sd = |v: &Vec<f64>| {
        let n = v.len().max(1) as f64;
        let m = v.iter().sum::<f64>() / n;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt()
    };
    Ok(Signatures {
        points,
        signature: damaged
            .iter()
            .zip(sig.iter_mut())
            .map(|(c, s)| {
                (
                    *c,
                    std::array::from_fn(|j| std::array::from_fn(|k| median(&mut s[j][k]))),
                )
            })
            .collect(),
        disturbance: LEVELS
            .iter()
            .zip(&dist)
            .map(|((n, _), s)| {
                (
                    *n,
                    std::array::from_fn(|j| std::array::from_fn(|k| sd(&s[j][k]))),
                )
            })
            .collect(),
    })
}

impl fmt::Display for Signatures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "damage signatures under the autopilot, {} design points (median |damaged - undamaged twin|), against the disturbance (sd of the change turbulence and 1x noise make over the same lag)",
            self.points
        )?;
        let names: Vec<&str> = CHANNELS.iter().map(|c| c.name()).collect();
        for (j, tau) in LAGS_S.iter().enumerate() {
            writeln!(
                f,
                "{tau} s after onset          {}",
                names.iter().map(|n| format!("{n:>17}")).collect::<String>()
            )?;
            for (case, s) in &self.signature {
                write!(f, "  {:<22}", case.name())?;
                for v in s[j] {
                    write!(f, "{v:>17.3}")?;
                }
                writeln!(f)?;
            }
            for (name, d) in &self.disturbance {
                write!(f, "  sd, {:<18}", name)?;
                for v in d[j] {
                    write!(f, "{v:>17.3}")?;
                }
                writeln!(f)?;
            }
        }
        let lags: Vec<String> = LAGS_S.iter().map(|t| format!("{t}")).collect();
        for (commands, what) in [
            (false, "the kinematic channels"),
            (true, "with the commands"),
        ] {
            writeln!(
                f,
                "best signal-to-noise ratio (channel), {what}, at {} s:",
                lags.join(" / ")
            )?;
            for (k, (case, _)) in self.signature.iter().enumerate() {
                write!(f, "  {:<11}", case.name())?;
                for (l, (name, _)) in self.disturbance.iter().enumerate() {
                    let v: Vec<String> = (0..LAGS_S.len())
                        .map(|j| {
                            let (r, c) = self.snr(k, j, l, commands);
                            if r.is_finite() {
                                format!("{r:.1} ({})", c.name())
                            } else {
                                format!("inf ({})", c.name())
                            }
                        })
                        .collect();
                    write!(f, "  {name}: {}", v.join(" / "))?;
                }
                writeln!(f)?;
            }
        }
        Ok(())
    }
}
