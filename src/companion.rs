//! Flights as a companion computer receives them: a simulated flight's 200 Hz record sent as
//! an autopilot sends it, each message at its own rate, with scheduling jitter and estimator
//! latency, and a 1 Hz HEARTBEAT, then received through the daemon's own [`Pipeline`] onto
//! the model's grid, exactly as `serve` and `score` resample it. Training and test sets built
//! this way see what the daemon sees.
//!
//! The message sets ([`Autopilot`]):
//! - ArduPilot: ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD, AOA_SSA (left out at
//!   `air_data_hz` 0) and WIND;
//! - PX4: ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, VFR_HUD, ALTITUDE and
//!   WIND_COV (PX4 has no AOA_SSA).
//!
//! GLOBAL_POSITION_INT and LOCAL_POSITION_NED carry the simulated ground velocity, WIND and
//! WIND_COV the steady wind at the aircraft (an estimator that has converged; the gusts are
//! not in it), so that air data derived from them ([`crate::ingest::air_data_of`]) err as a
//! real autopilot's do.
//!
//! The timing model, per message: nominal send times at a random phase and the message's
//! period; each delayed by a uniform draw in `[0, jitter_ms]` (the autopilot's scheduler and
//! its link's queue) and sent at the next autopilot loop tick (the simulator's 5 ms step); it
//! carries the state `latency_ms` older than its send time (the estimator's lag) and the send
//! time as `time_boot_ms`. A message whose jittered time does not fall after the previous one
//! of its kind is not sent, as a busy autopilot skips one. Every draw is seeded.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::IngestConfig;
use crate::ingest::{Continuity, Pipeline, air_data_of};
pub use crate::replay::Autopilot;
use crate::replay::AutopilotEncoder;
use crate::sim::dynamics::Controls;
use crate::sim::{SIM_RATE_HZ, SimError, SimRun};
use crate::telemetry::{Channel, Flight, ServoOutput};

/// The message rates and timing of a companion computer's stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Link {
    /// Whose message set the stream is made of.
    pub autopilot: Autopilot,
    /// ATTITUDE (PX4: ATTITUDE_QUATERNION), Hz (it carries the time and completes each
    /// sample).
    pub attitude_hz: f64,
    /// GLOBAL_POSITION_INT (and PX4's LOCAL_POSITION_NED), Hz.
    pub position_hz: f64,
    /// VFR_HUD (and PX4's ALTITUDE), Hz.
    pub airspeed_hz: f64,
    /// AOA_SSA, Hz; 0: not sent (PX4 never sends it).
    pub air_data_hz: f64,
    /// Whether AOA_SSA carries the angles as ArduPlane computes them (`AP_AHRS::update_AOA_SSA`:
    /// the estimated ground velocity less the wind estimate, turned into body axes; the gusts
    /// are not in it) rather than the true air-relative angles, gusts and all, that vanes
    /// would measure.
    pub air_data_estimated: bool,
    /// WIND (PX4: WIND_COV), Hz.
    pub wind_hz: f64,
    /// Largest scheduling delay of a message after its nominal time, ms (uniform).
    pub jitter_ms: f64,
    /// Age of the state a message carries at its send time, ms (the estimator's lag).
    pub latency_ms: f64,
    /// SERVO_OUTPUT_RAW, Hz, when the flight's commands are sent too ([`frames_with_servos`]).
    pub servo_hz: f64,
    /// Whether [`through`] sends the commands too (for a model that reads them).
    pub servo_outputs: bool,
}

/// Default scheduling jitter, ms: up to one 400 Hz ArduPlane loop and a queued frame.
pub const DEFAULT_JITTER_MS: f64 = 4.0;

/// Default rate of the wind estimate, Hz (ArduPilot's EXTRA3 stream at its usual 2 Hz; what
/// `ingest.request_message_rate_hz` asks for).
pub const DEFAULT_WIND_HZ: f64 = crate::alert::WIND_REQUEST_HZ;

/// One kind of message in a stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Msg {
    Position,
    LocalPosition,
    Hud,
    Altitude,
    AirData,
    Wind,
    Attitude,
    Servo,
}

impl Link {
    /// Every message at `hz` (the wind at [`DEFAULT_WIND_HZ`]), ArduPilot's set, with the
    /// default jitter and no latency.
    pub fn uniform(hz: f64) -> Link {
        Link::with_rates(hz, None, None, None)
    }

    /// ATTITUDE at `attitude_hz` and each other message at its own rate or, when `None`, at
    /// ATTITUDE's (SERVO_OUTPUT_RAW at ATTITUDE's, the wind at [`DEFAULT_WIND_HZ`]);
    /// ArduPilot's set, the default jitter, no latency.
    pub fn with_rates(
        attitude_hz: f64,
        position_hz: Option<f64>,
        airspeed_hz: Option<f64>,
        air_data_hz: Option<f64>,
    ) -> Link {
        Link {
            autopilot: Autopilot::ArduPilot,
            attitude_hz,
            position_hz: position_hz.unwrap_or(attitude_hz),
            airspeed_hz: airspeed_hz.unwrap_or(attitude_hz),
            air_data_hz: air_data_hz.unwrap_or(attitude_hz),
            air_data_estimated: false,
            wind_hz: DEFAULT_WIND_HZ.min(attitude_hz),
            jitter_ms: DEFAULT_JITTER_MS,
            latency_ms: 0.0,
            servo_hz: attitude_hz,
            servo_outputs: false,
        }
    }

    /// The messages and their rates in the order the frames of one instant are sent (the
    /// attitude last, so that it completes the sample at the receiver), with their names.
    fn messages(&self) -> Vec<(Msg, &'static str, f64)> {
        let mut m = vec![(Msg::Position, "GLOBAL_POSITION_INT", self.position_hz)];
        match self.autopilot {
            Autopilot::ArduPilot => {
                m.push((Msg::Hud, "VFR_HUD", self.airspeed_hz));
                if self.air_data_hz != 0.0 {
                    m.push((Msg::AirData, "AOA_SSA", self.air_data_hz));
                }
                m.push((Msg::Wind, "WIND", self.wind_hz));
                m.push((Msg::Attitude, "ATTITUDE", self.attitude_hz));
            }
            Autopilot::Px4 => {
                m.push((Msg::LocalPosition, "LOCAL_POSITION_NED", self.position_hz));
                m.push((Msg::Hud, "VFR_HUD", self.airspeed_hz));
                m.push((Msg::Altitude, "ALTITUDE", self.airspeed_hz));
                m.push((Msg::Wind, "WIND_COV", self.wind_hz));
                m.push((Msg::Attitude, "ATTITUDE_QUATERNION", self.attitude_hz));
            }
        }
        m
    }

    /// Every problem with the link, one sentence each.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        let rate_ok = |hz: f64| (0.5..=SIM_RATE_HZ).contains(&hz);
        for (m, name, hz) in self.messages() {
            if m != Msg::AirData && !rate_ok(hz) {
                out.push(format!(
                    "{name} rate {hz} Hz must be 0.5 to {SIM_RATE_HZ} Hz"
                ));
            }
        }
        if !(self.air_data_hz == 0.0 || rate_ok(self.air_data_hz)) {
            out.push(format!(
                "AOA_SSA rate {} Hz must be 0 (not sent) or 0.5 to {SIM_RATE_HZ} Hz",
                self.air_data_hz
            ));
        }
        if self.air_data_estimated
            && (self.air_data_hz == 0.0 || self.autopilot != Autopilot::ArduPilot)
        {
            out.push(
                "an estimated AOA_SSA is ArduPilot's and needs AOA_SSA sent (an AOA_SSA rate above 0)"
                    .into(),
            );
        }
        if !(self.jitter_ms.is_finite() && (0.0..=100.0).contains(&self.jitter_ms)) {
            out.push(format!("jitter {} ms must be 0 to 100 ms", self.jitter_ms));
        }
        if !(self.latency_ms.is_finite() && (0.0..=500.0).contains(&self.latency_ms)) {
            out.push(format!(
                "latency {} ms must be 0 to 500 ms",
                self.latency_ms
            ));
        }
        out
    }
}

/// The frames a companion computer receives for `run` (the simulator's 200 Hz record, times
/// from 0), each with its send time, in send order.
///
/// # Errors
/// [`SimError::Invalid`] for a flight not at 200 Hz or a link with [`Link::problems`].
pub fn frames(run: &SimRun, link: &Link, seed: u64) -> Result<Vec<(f64, Vec<u8>)>, SimError> {
    stream(run, false, link, seed)
}

/// [`frames`], and the autopilot's surface and throttle commands
/// ([`crate::sim::SimRun::commands`]) beside them as SERVO_OUTPUT_RAW at `link.servo_hz` (as
/// an autopilot sends them; [`pwm`]).
///
/// # Errors
/// As [`frames`], and for commands that are not one per sample.
pub fn frames_with_servos(
    run: &SimRun,
    link: &Link,
    seed: u64,
) -> Result<Vec<(f64, Vec<u8>)>, SimError> {
    if run.commands.len() != run.flight.samples.len() {
        return Err(SimError::Invalid(format!(
            "{} commands for {} samples",
            run.commands.len(),
            run.flight.samples.len()
        )));
    }
    if !(0.5..=SIM_RATE_HZ).contains(&link.servo_hz) {
        return Err(SimError::Invalid(format!(
            "SERVO_OUTPUT_RAW rate {} Hz must be 0.5 to {SIM_RATE_HZ} Hz",
            link.servo_hz
        )));
    }
    stream(run, true, link, seed)
}

/// SERVO_OUTPUT_RAW's first four outputs, microseconds, as ArduPlane drives them by default
/// ([`Controls::output_pwm_us`] on [`ServoOutput::ARDUPLANE`]'s outputs: aileron, elevator,
/// throttle, rudder; 1100-1900 us, above trim rolls right, pitches up, yaws right).
pub fn pwm(c: &Controls) -> [u16; 4] {
    let by_channel = c.output_pwm_us();
    let mut out = [0u16; 4];
    for (o, pwm) in ServoOutput::ARDUPLANE.iter().zip(by_channel) {
        out[usize::from(o.output) - 1] = pwm;
    }
    out
}

const FPS_TO_MPS: f64 = 0.3048;

fn stream(
    run: &SimRun,
    servos: bool,
    link: &Link,
    seed: u64,
) -> Result<Vec<(f64, Vec<u8>)>, SimError> {
    let flight = &run.flight;
    let problems = link.problems();
    if !problems.is_empty() {
        return Err(SimError::Invalid(problems.join("; ")));
    }
    if (flight.rate_hz - SIM_RATE_HZ).abs() > 1e-9 {
        return Err(SimError::Invalid(format!(
            "a companion stream is made from the simulator's {SIM_RATE_HZ} Hz record, not {} Hz",
            flight.rate_hz
        )));
    }
    let n = flight.samples.len();
    if n == 0 {
        return Err(SimError::Invalid("the flight has no samples".into()));
    }
    if run.kinematics.len() != n {
        return Err(SimError::Invalid(format!(
            "{} kinematic states for {n} samples",
            run.kinematics.len()
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x636f_6d70_616e_696f);
    let latency = (link.latency_ms * 1e-3 * SIM_RATE_HZ).round() as usize;
    // Send ticks of each message, in telemetry-sample indices.
    let mut sends: Vec<(usize, usize)> = Vec::new();
    let mut messages = link.messages();
    if servos {
        messages.push((Msg::Servo, "SERVO_OUTPUT_RAW", link.servo_hz));
    }
    for (m, (_, _, hz)) in messages.iter().enumerate() {
        let period = SIM_RATE_HZ / hz;
        let phase = period * rng.random::<f64>();
        let mut last: Option<usize> = None;
        for k in 0.. {
            let nominal = phase + k as f64 * period;
            if nominal > (n - 1) as f64 {
                break;
            }
            let delay = link.jitter_ms * 1e-3 * SIM_RATE_HZ * rng.random::<f64>();
            let j = (nominal + delay - 1e-9).ceil().max(0.0) as usize;
            if j >= n || last.is_some_and(|l| j <= l) {
                continue;
            }
            last = Some(j);
            sends.push((j, m));
        }
    }
    sends.sort_unstable();
    let per_second = SIM_RATE_HZ.round() as usize;
    let mut enc = AutopilotEncoder::of(1, link.autopilot);
    let first = &flight.samples[0];
    let origin = [
        first[Channel::Latitude.index()],
        first[Channel::Longitude.index()],
        first[Channel::Altitude.index()],
    ];
    let mut out = Vec::with_capacity(sends.len() + n / per_second + 1);
    let mut beat = 0;
    for (j, m) in sends {
        while beat <= j {
            let mut b = Vec::with_capacity(32);
            enc.heartbeat(&mut b);
            out.push((flight.time_s(beat), b));
            beat += per_second;
        }
        let t = flight.time_s(j);
        let k = j.saturating_sub(latency);
        let s = &flight.samples[k];
        let kin = &run.kinematics[k];
        let v = kin.v_ned_fps.map(|x| x * FPS_TO_MPS);
        let mut b = Vec::with_capacity(64);
        match messages[m].0 {
            Msg::Position => enc.global_position(t, s, v, &mut b),
            Msg::LocalPosition => enc.local_position(t, s, origin, v, &mut b),
            Msg::Hud => enc.vfr_hud(s, v[0].hypot(v[1]), &mut b),
            Msg::Altitude => enc.altitude(t, s, &mut b),
            Msg::AirData if link.air_data_estimated => {
                // ArduPlane's way: the velocity it sends less the wind estimate it sends.
                let w = kin.wind_ned_fps.map(|x| x * FPS_TO_MPS);
                let angles = [Channel::Roll, Channel::Pitch, Channel::Yaw].map(|c| s[c.index()]);
                let [alpha, beta] = air_data_of(angles, [v[0] - w[0], v[1] - w[1], v[2] - w[2]])
                    .unwrap_or([0.0; 2]);
                enc.aoa_ssa_angles(t, alpha, beta, &mut b);
            }
            Msg::AirData => enc.aoa_ssa(t, s, &mut b),
            Msg::Wind => enc.wind(t, kin.wind_ned_fps.map(|x| x * FPS_TO_MPS), &mut b),
            Msg::Attitude => enc.attitude(t, s, &mut b),
            Msg::Servo => enc.servo_outputs(t, pwm(&run.commands[k].controls), &mut b),
        }
        out.push((t, b));
    }
    Ok(out)
}

/// What the daemon's ingest made of a stream, besides the flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reception {
    /// ATTITUDE messages that made no sample (a message group not yet heard, or stale).
    pub unusable: u64,
}

/// Receive `frames` through the daemon's own [`Pipeline`] (the default `[ingest]` limits)
/// onto a grid of `grid_hz`: the contiguous flight from the first whole sample. With
/// `require_commands` (for a model that reads them, as the daemon sets it), a sample is whole
/// only with the commands too, so the flight starts once the first SERVO_OUTPUT_RAW is in:
/// the scorer never holds a sample without them, and neither do training and test windows.
///
/// # Errors
/// [`SimError::Invalid`] if the stream made no sample, or broke (a gap longer than
/// `ingest.max_gap_s`, a sample that could not be made, or a rejected frame) once it had begun.
pub fn receive(
    frames: &[(f64, Vec<u8>)],
    grid_hz: f64,
    require_commands: bool,
) -> Result<(Flight, Reception), SimError> {
    let ic = IngestConfig::default();
    let mut p =
        Pipeline::new(1, grid_hz, ic.stale_s, ic.max_gap_s).require_commands(require_commands);
    let mut samples = Vec::new();
    let mut t0: Option<f64> = None;
    let mut broke: Option<(f64, Continuity)> = None;
    let mut unusable = 0u64;
    for (_, f) in frames {
        p.datagram(
            f,
            |_| {},
            |t, s, c| match c {
                Continuity::Unusable if t0.is_none() => unusable += 1,
                _ if t0.is_none() => {
                    t0 = Some(t);
                    samples.push(*s);
                }
                Continuity::Continuous => samples.push(*s),
                other => {
                    if broke.is_none() {
                        broke = Some((t, other));
                    }
                }
            },
        );
    }
    let rejected = p.counters.total_rejected();
    if let Some((t, c)) = broke {
        return Err(SimError::Invalid(format!(
            "the companion stream broke at {t:.3} s ({c:?}): {}",
            p.diagnosis().join("; ")
        )));
    }
    if rejected > 0 {
        return Err(SimError::Invalid(format!(
            "the daemon's ingest rejected {rejected} frames of a simulated stream"
        )));
    }
    let Some(t0_s) = t0 else {
        return Err(SimError::Invalid(format!(
            "the companion stream made no sample: {}",
            p.diagnosis().join("; ")
        )));
    };
    Ok((
        Flight {
            rate_hz: grid_hz,
            t0_s,
            samples,
        },
        Reception { unusable },
    ))
}

/// `run`'s flight (200 Hz) as the daemon would hold it on a `grid_hz` grid after receiving it
/// over `link` (with the commands when `link.servo_outputs`; else they are not known).
///
/// # Errors
/// As [`frames`] (or [`frames_with_servos`]) and [`receive`].
pub fn through(run: &SimRun, link: &Link, seed: u64, grid_hz: f64) -> Result<Flight, SimError> {
    let frames = if link.servo_outputs {
        frames_with_servos(run, link, seed)?
    } else {
        frames(run, link, seed)?
    };
    receive(&frames, grid_hz, link.servo_outputs).map(|(f, _)| f)
}

/// The air a derived-air-data measurement flies in: still air and the standard's light and
/// moderate turbulence (MIL-F-8785C, rotary gusts), each with the design point's steady wind.
pub const AIR_DATA_LEVELS: [(&str, crate::sim::Intensity); 3] = [
    ("still air", crate::sim::Intensity::None),
    ("MIL light", crate::sim::Intensity::LIGHT),
    ("MIL moderate", crate::sim::Intensity::MODERATE),
];

/// One error distribution, deg.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    /// Mean error (derived - true).
    pub bias: f64,
    /// Standard deviation of the error.
    pub sd: f64,
    /// 99th percentile of |error|.
    pub p99_abs: f64,
}

impl ErrorStats {
    fn of(mut e: Vec<f64>) -> ErrorStats {
        let n = e.len().max(1) as f64;
        let bias = e.iter().sum::<f64>() / n;
        let sd = (e.iter().map(|x| (x - bias).powi(2)).sum::<f64>() / n).sqrt();
        for x in &mut e {
            *x = x.abs();
        }
        e.sort_by(f64::total_cmp);
        ErrorStats {
            bias,
            sd,
            p99_abs: crate::stats::quantile(&e, 0.99),
        }
    }
}

/// How far air data derived from ground velocity, attitude and wind
/// ([`crate::ingest::air_data_of`]) fall from the true angle of attack and sideslip.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AirDataErrors {
    /// Design points flown (one closed-loop nominal mission each, per level).
    pub points: usize,
    /// Flight length, s.
    pub duration_s: f64,
    /// Per level of [`AIR_DATA_LEVELS`]: alpha and beta errors with the autopilot's wind
    /// estimate (the steady wind), and assuming still air (no wind message).
    pub levels: Vec<(&'static str, [ErrorStats; 2], [ErrorStats; 2])>,
}

/// Fly `points` design points of the Latin hypercube `seed` (each with its steady wind of
/// 0-60 kt from any direction) closed loop for `duration_s` at each level of
/// [`AIR_DATA_LEVELS`], perfect sensors, and compare, sample by sample at 200 Hz after the
/// first 5 s, the air data derived from the estimator's ground velocity and attitude with the
/// true aerodynamic angles.
///
/// # Errors
/// [`SimError`] if a design point does not trim.
pub fn air_data_errors(
    points: usize,
    seed: u64,
    duration_s: f64,
) -> Result<AirDataErrors, SimError> {
    use crate::ingest::air_data_of;
    use crate::sim::{DamageCase, FlightSpec, latin_hypercube, min_level_tas_kt, simulate};
    const FPS_TO_MPS: f64 = 0.3048;
    let design = latin_hypercube(points, seed);
    let mut levels = Vec::new();
    for (name, turb) in AIR_DATA_LEVELS {
        // [known wind, still air] x [alpha, beta].
        let mut err: [[Vec<f64>; 2]; 2] = Default::default();
        for (i, d) in design.iter().enumerate() {
            let s = seed
                .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                .wrapping_add(i as u64);
            let mut f = FlightSpec::paper(*d, DamageCase::Nominal);
            f.duration_s = duration_s;
            f.turbulence = turb;
            f.noise_seed = s;
            f.mission = Some(crate::sim::mission::Mission::generate(
                s,
                duration_s,
                d.altitude_ft,
                d.airspeed_kt,
                min_level_tas_kt(d)?,
            ));
            let run = simulate(&f)?;
            let skip = (5.0 * run.flight.rate_hz) as usize;
            for (x, k) in run.flight.samples.iter().zip(&run.kinematics).skip(skip) {
                let angles = [Channel::Roll, Channel::Pitch, Channel::Yaw].map(|c| x[c.index()]);
                let truth = [x[Channel::Alpha.index()], x[Channel::Beta.index()]];
                let v = k.v_ned_fps.map(|c| c * FPS_TO_MPS);
                let w = k.wind_ned_fps.map(|c| c * FPS_TO_MPS);
                let known = [v[0] - w[0], v[1] - w[1], v[2] - w[2]];
                for (m, air) in [known, v].into_iter().enumerate() {
                    if let Some(ab) = air_data_of(angles, air) {
                        err[m][0].push(ab[0] - truth[0]);
                        err[m][1].push(ab[1] - truth[1]);
                    }
                }
            }
        }
        let [[ka, kb], [sa, sb]] = err;
        levels.push((
            name,
            [ErrorStats::of(ka), ErrorStats::of(kb)],
            [ErrorStats::of(sa), ErrorStats::of(sb)],
        ));
    }
    Ok(AirDataErrors {
        points,
        duration_s,
        levels,
    })
}

impl std::fmt::Display for AirDataErrors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "derived air data against the true angles, {} closed-loop design points of {} s at 200 Hz (derived - true, deg: bias / sd / p99 |error|)",
            self.points, self.duration_s
        )?;
        writeln!(
            f,
            "{:<14}{:>26}{:>26}{:>26}{:>26}",
            "air",
            "alpha, wind known",
            "beta, wind known",
            "alpha, still air assumed",
            "beta, still air assumed"
        )?;
        let cell = |e: &ErrorStats| format!("{:+.2} / {:.2} / {:.2}", e.bias, e.sd, e.p99_abs);
        for (name, known, still) in &self.levels {
            writeln!(
                f,
                "{name:<14}{:>26}{:>26}{:>26}{:>26}",
                cell(&known[0]),
                cell(&known[1]),
                cell(&still[0]),
                cell(&still[1])
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{self, DamageCase, DesignPoint, FlightSpec};
    use crate::telemetry::{Channel, N_KINEMATIC};

    fn run() -> SimRun {
        let mut s = FlightSpec::paper(DesignPoint::from_seed(4), DamageCase::Nominal);
        s.duration_s = 6.0;
        sim::simulate(&s).unwrap()
    }

    #[test]
    fn a_200_hz_stream_without_jitter_gives_back_the_record_on_the_grid() {
        let run = run();
        let f = &run.flight;
        let mut l = Link::uniform(200.0);
        l.jitter_ms = 0.0;
        let g = through(&run, &l, 1, 50.0).unwrap();
        assert_eq!(g.rate_hz, 50.0);
        // Every grid point is a sample of the record, to the wire's precision.
        let k0 = (g.t0_s * 200.0).round() as usize;
        assert!(g.samples.len() >= 295, "{}", g.samples.len());
        for (i, s) in g.samples.iter().enumerate() {
            let r = &f.samples[k0 + 4 * i];
            for c in [Channel::Roll, Channel::Pitch, Channel::P, Channel::Alpha] {
                let d = (s[c.index()] - r[c.index()]).abs();
                assert!(
                    d < 1e-3,
                    "{c:?} at {i}: {} vs {}",
                    s[c.index()],
                    r[c.index()]
                );
            }
        }
    }

    #[test]
    fn jitter_latency_and_low_rates_are_seeded_and_stay_contiguous() {
        let run = run();
        let f = &run.flight;
        let l = Link {
            autopilot: Autopilot::ArduPilot,
            attitude_hz: 10.0,
            position_hz: 5.0,
            airspeed_hz: 10.0,
            air_data_hz: 25.0,
            air_data_estimated: false,
            wind_hz: 1.0,
            jitter_ms: 20.0,
            latency_ms: 30.0,
            servo_hz: 10.0,
            servo_outputs: false,
        };
        let a = frames(&run, &l, 7).unwrap();
        assert_eq!(a, frames(&run, &l, 7).unwrap());
        assert_ne!(a, frames(&run, &l, 8).unwrap());
        // About 6 s x (10 + 5 + 10 + 25 + 1) messages plus the heartbeats.
        assert!((286..=316).contains(&a.len()), "{}", a.len());
        let (g, r) = receive(&a, 50.0, false).unwrap();
        assert!(r.unusable < 5, "{r:?}");
        let span = g.duration_s();
        assert!(span > 5.5 && g.t0_s < 0.4, "{} from {}", span, g.t0_s);
        // The 30 ms lag shows: the received pitch trails the record's.
        let k0 = (g.t0_s * 200.0).round() as usize;
        let err = |lag: usize| -> f64 {
            g.samples
                .iter()
                .enumerate()
                .skip(10)
                .map(|(i, s)| {
                    let r = &f.samples[k0 + 4 * i - lag];
                    (s[Channel::Roll.index()] - r[Channel::Roll.index()]).powi(2)
                })
                .sum()
        };
        assert!(err(6) < err(0), "{} vs {}", err(6), err(0));
    }

    #[test]
    fn a_closed_loop_stream_carries_the_autopilots_commands_as_servo_outputs() {
        use crate::sim::mission::Mission;
        let d = DesignPoint::from_seed(4);
        let mut s = FlightSpec::paper(d, DamageCase::Wing);
        (s.duration_s, s.onset_s) = (12.0, 6.0);
        let vmin = sim::min_level_tas_kt(&d).unwrap();
        s.mission = Some(Mission::generate(
            4,
            12.0,
            d.altitude_ft,
            d.airspeed_kt,
            vmin,
        ));
        let run = sim::simulate(&s).unwrap();
        assert_eq!(run.commands.len(), run.flight.samples.len());
        assert!(run.commands.iter().all(|c| c.bank_demand_deg.is_some()));
        let mut l = Link::uniform(50.0);
        l.servo_hz = 25.0;
        let fr = frames_with_servos(&run, &l, 3).unwrap();
        let mut counters = crate::ingest::Counters::default();
        let mut servos = Vec::new();
        for (t, b) in &fr {
            crate::ingest::split_frames(b, false, 1, &mut counters, |_, _, m| {
                if let mavlink::dialects::ardupilotmega::MavMessage::SERVO_OUTPUT_RAW(o) = m {
                    servos.push((*t, [o.servo1_raw, o.servo2_raw, o.servo3_raw, o.servo4_raw]));
                }
            });
        }
        assert_eq!(counters.total_rejected(), 0);
        assert!((295..=301).contains(&servos.len()), "{}", servos.len());
        // The wing's loss leaves the left aileron gone: the autopilot holds the right one
        // toward a right roll (PWM above neutral) after the onset.
        let after: Vec<u16> = servos
            .iter()
            .filter(|(t, _)| *t > 7.0)
            .map(|(_, p)| p[0])
            .collect();
        assert!(
            after.iter().filter(|p| **p > 1500).count() * 2 > after.len(),
            "{after:?}"
        );
        assert!(
            servos
                .iter()
                .all(|(_, p)| p.iter().all(|v| (1000..=2000).contains(v)))
        );
        // The daemon's ingest makes the same kinematic channels with or without them, and the
        // commands only with them: those the simulator recorded, to the microsecond.
        // Required, the commands start the flight: it begins at most two grid samples later
        // (the first SERVO_OUTPUT_RAW), and every sample of it has them.
        let (a, _) = receive(&fr, 50.0, true).unwrap();
        let (b, _) = receive(&frames(&run, &l, 3).unwrap(), 50.0, false).unwrap();
        let late = ((a.t0_s - b.t0_s) * 50.0).round() as usize;
        assert!(late <= 2, "{} vs {}", a.t0_s, b.t0_s);
        assert_eq!(a.samples.len() + late, b.samples.len());
        for (x, y) in a.samples.iter().zip(&b.samples[late..]) {
            assert_eq!(x[..N_KINEMATIC], y[..N_KINEMATIC]);
            assert!(crate::telemetry::has_commands(x));
            assert!(!crate::telemetry::has_commands(y));
        }
        let (c, _) = receive(&fr, 50.0, false).unwrap();
        assert_eq!(c.t0_s, b.t0_s);
        // In the first second (trimmed flight) the commands are the simulator's.
        for (i, s) in a.samples.iter().enumerate().take(50) {
            let k =
                ((a.time_s(i) * SIM_RATE_HZ).round() as usize).min(run.flight.samples.len() - 1);
            if crate::telemetry::has_commands(s) {
                let want = &run.flight.samples[k][N_KINEMATIC..];
                for (c, (got, want)) in s[N_KINEMATIC..].iter().zip(want).enumerate() {
                    assert!((got - want).abs() < 0.5, "{i} {c}: {got} vs {want}");
                }
            }
        }
        let mut short = run.clone();
        short.commands.pop();
        assert!(frames_with_servos(&short, &l, 3).is_err());
        let trim = run.commands[0].controls;
        assert_eq!(
            pwm(&trim)[2],
            (1100.0 + 8.0 * trim.throttle_pct).round() as u16
        );
    }

    #[test]
    fn derived_air_data_are_exact_in_still_air_with_the_wind_known_and_err_by_gusts() {
        let e = air_data_errors(2, 5, 12.0).unwrap();
        let (_, known, still) = &e.levels[0];
        // Still air, steady wind known: the only difference is the aircraft's own rotation
        // (the air data are those of the CG) and the wind's shear.
        assert!(known[0].p99_abs < 0.05 && known[1].p99_abs < 0.05, "{e}");
        // Wind ignored: the wind's angle (these points' winds are several knots).
        assert!(still[0].p99_abs.max(still[1].p99_abs) > 1.0, "{e}");
        // Moderate turbulence: gusts the wind estimate does not follow.
        let (_, gusty, _) = &e.levels[2];
        assert!(gusty[0].sd > 10.0 * known[0].sd.max(1e-3), "{e}");
        assert!(e.to_string().contains("MIL moderate"));
    }

    #[test]
    fn an_estimated_aoa_ssa_is_the_velocity_less_the_wind_estimate_and_misses_the_gusts() {
        use crate::sim::{latin_hypercube, min_level_tas_kt, mission::Mission, simulate};
        let d = latin_hypercube(1, 7)[0];
        let mut spec = FlightSpec::paper(d, DamageCase::Nominal);
        spec.duration_s = 8.0;
        spec.turbulence = crate::sim::Intensity::MODERATE;
        spec.mission = Some(Mission::generate(
            7,
            8.0,
            d.altitude_ft,
            d.airspeed_kt,
            min_level_tas_kt(&d).unwrap(),
        ));
        let run = simulate(&spec).unwrap();
        let mut l = Link::uniform(20.0);
        l.jitter_ms = 0.0;
        let aoa_ssa = |l: &Link| {
            let mut got = Vec::new();
            let mut c = crate::ingest::Counters::default();
            for (_, b) in frames(&run, l, 3).unwrap() {
                crate::ingest::decode_mavlink(&b, 1, &mut c, |_, m| {
                    if let mavlink::dialects::ardupilotmega::MavMessage::AOA_SSA(a) = m {
                        let j = (a.time_usec as f64 * 1e-6 * SIM_RATE_HZ).round() as usize;
                        got.push((j, f64::from(a.AOA), f64::from(a.SSA)));
                    }
                });
            }
            got
        };
        // Vanes: the simulator's angles, gusts and all.
        let vanes = aoa_ssa(&l);
        assert!(vanes.len() >= 150, "{}", vanes.len());
        for &(j, a, b) in &vanes {
            let x = &run.flight.samples[j];
            assert!((a - x[Channel::Alpha.index()]).abs() < 1e-4, "{j}");
            assert!((b - x[Channel::Beta.index()]).abs() < 1e-4, "{j}");
        }
        // ArduPlane's: the velocity it sends less the wind it sends, in body axes.
        l.air_data_estimated = true;
        let estimated = aoa_ssa(&l);
        assert_eq!(estimated.len(), vanes.len());
        let mut gust = 0.0f64;
        for &(j, a, b) in &estimated {
            let x = &run.flight.samples[j];
            let k = &run.kinematics[j];
            let v = k.v_ned_fps.map(|c| c * FPS_TO_MPS);
            let w = k.wind_ned_fps.map(|c| c * FPS_TO_MPS);
            let angles = [Channel::Roll, Channel::Pitch, Channel::Yaw].map(|c| x[c.index()]);
            let [ea, eb] = air_data_of(angles, [v[0] - w[0], v[1] - w[1], v[2] - w[2]]).unwrap();
            assert!((a - ea).abs() < 1e-4 && (b - eb).abs() < 1e-4, "{j}");
            gust = gust.max((a - x[Channel::Alpha.index()]).abs());
        }
        // Moderate turbulence: the gusts' angle is not in it.
        assert!(gust > 1.0, "{gust}");
        // It is ArduPilot's, and needs AOA_SSA sent.
        l.air_data_hz = 0.0;
        let e = frames(&run, &l, 3).unwrap_err().to_string();
        assert!(e.contains("an estimated AOA_SSA is ArduPilot's"), "{e}");
    }

    #[test]
    fn bad_links_are_named() {
        let run = run();
        let mut l = Link::uniform(50.0);
        l.attitude_hz = 0.0;
        l.jitter_ms = f64::NAN;
        l.air_data_hz = 0.2;
        let e = frames(&run, &l, 1).unwrap_err().to_string();
        assert!(
            e.contains("ATTITUDE rate 0 Hz")
                && e.contains("jitter")
                && e.contains("AOA_SSA rate 0.2 Hz must be 0 (not sent)"),
            "{e}"
        );
        let mut low = run.clone();
        low.flight.rate_hz = 50.0;
        assert!(frames(&low, &Link::uniform(50.0), 1).is_err());
        assert!(receive(&[], 50.0, false).is_err());
    }
}
