//! The 13 kinematic channels of the paper's Table 1 (right), and the autopilot's four
//! commands beside them: their names, units and order.
//!
//! This is the shared vocabulary of every part: the simulator produces these channels, the
//! feature code consumes them, the model file names them, and ingest maps MAVLink fields onto
//! them. The order of [`Channel::ALL`] is the column order of every sample, CSV file and model.
//!
//! The first [`N_KINEMATIC`] channels ([`Channel::KINEMATIC`]) are the paper's. The last
//! [`N_COMMANDS`] ([`Channel::COMMANDS`]) are what the autopilot commands of its surfaces and
//! throttle (SERVO_OUTPUT_RAW), as percent of each output's throw: a model may use them or not
//! ([`crate::features::ChannelSet`]). A sample whose commands are not known carries NaN there.
//!
//! It also owns [`Flight`], a uniformly sampled record of the channels, and its CSV form;
//! [`DamageCase`], the classes the monitor tells apart (the model's class order, the names in
//! alerts and files); and the angle helpers every stage shares ([`heading_deg`]).

use std::fmt;
use std::io::{self, BufRead, Write};
use std::str::FromStr;

/// Number of kinematic channels (the paper's Table 1).
pub const N_KINEMATIC: usize = 13;

/// Number of command channels (aileron, elevator, rudder, throttle).
pub const N_COMMANDS: usize = 4;

/// Number of channels in a [`Sample`]: the kinematic ones, then the commands.
pub const N_CHANNELS: usize = N_KINEMATIC + N_COMMANDS;

/// One sample of all channels, in [`Channel::ALL`] order and in the units of [`Channel::unit`];
/// NaN in the command channels when the commands are not known.
pub type Sample = [f64; N_CHANNELS];

/// One autopilot output (a servo or ESC channel) and how its pulse width maps onto a command
/// channel: ArduPilot's `SERVOn_MIN`, `SERVOn_TRIM`, `SERVOn_MAX` and `SERVOn_REVERSED`.
///
/// A surface's command is its percent of throw from trim, toward `max_us` (+100 %) or
/// `min_us` (-100 %); a throttle, whose trim is its minimum, 0-100 % of its range. `reversed`
/// flips the sign, so + is always the sense of [`Channel::COMMANDS`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoOutput {
    /// Output number as the autopilot counts them (SERVO_OUTPUT_RAW's servo1_raw is 1), 1-16.
    pub output: u8,
    /// Pulse width at the lower end of the output's throw, microseconds.
    pub min_us: u16,
    /// Pulse width at trim (a throttle: its minimum), microseconds.
    pub trim_us: u16,
    /// Pulse width at the upper end, microseconds.
    pub max_us: u16,
    /// The output moves the other way (ArduPilot's `SERVOn_REVERSED`).
    #[serde(default)]
    pub reversed: bool,
}

impl ServoOutput {
    /// ArduPlane's default outputs for [`Channel::COMMANDS`] in order: aileron on output 1,
    /// elevator on 2, rudder on 4, throttle on 3; 1100-1900 us, surfaces trimmed at 1500,
    /// the throttle at its minimum.
    pub const ARDUPLANE: [ServoOutput; N_COMMANDS] = [
        ServoOutput::surface(1),
        ServoOutput::surface(2),
        ServoOutput::surface(4),
        ServoOutput {
            output: 3,
            min_us: 1100,
            trim_us: 1100,
            max_us: 1900,
            reversed: false,
        },
    ];

    const fn surface(output: u8) -> ServoOutput {
        ServoOutput {
            output,
            min_us: 1100,
            trim_us: 1500,
            max_us: 1900,
            reversed: false,
        }
    }

    /// What is wrong with the mapping, if anything.
    pub fn problem(&self) -> Option<String> {
        if !(1..=16).contains(&self.output) {
            return Some(format!("output {} must be 1 to 16", self.output));
        }
        if !(self.min_us <= self.trim_us
            && self.trim_us <= self.max_us
            && self.min_us < self.max_us)
        {
            return Some(format!(
                "output {}: min {} us, trim {} us, max {} us must be in that order, min below max",
                self.output, self.min_us, self.trim_us, self.max_us
            ));
        }
        None
    }

    /// The command, percent, of a pulse width; NaN for 0 and 65535 (an output that is not
    /// driven, as SERVO_OUTPUT_RAW reports it).
    pub fn percent(&self, pwm_us: u16) -> f64 {
        if pwm_us == 0 || pwm_us == u16::MAX {
            return f64::NAN;
        }
        let d = f64::from(pwm_us) - f64::from(self.trim_us);
        let span = if d >= 0.0 {
            self.max_us - self.trim_us
        } else {
            self.trim_us - self.min_us
        };
        let pct = if span == 0 {
            0.0
        } else {
            100.0 * d / f64::from(span)
        };
        if self.reversed { -pct } else { pct }
    }

    /// The pulse width of a command, percent (the inverse of [`ServoOutput::percent`], to the
    /// nearest microsecond, within `min_us..=max_us`).
    pub fn pwm_us(&self, percent: f64) -> u16 {
        let pct = if self.reversed { -percent } else { percent };
        let span = if pct >= 0.0 {
            self.max_us - self.trim_us
        } else {
            self.trim_us - self.min_us
        };
        (f64::from(self.trim_us) + pct / 100.0 * f64::from(span))
            .round()
            .clamp(f64::from(self.min_us), f64::from(self.max_us)) as u16
    }
}

/// Whether a sample's commands are known (all four finite).
pub fn has_commands(s: &Sample) -> bool {
    s[N_KINEMATIC..].iter().all(|v| v.is_finite())
}

/// Whether a sample's kinematic channels are all finite.
pub fn kinematic_finite(s: &Sample) -> bool {
    s[..N_KINEMATIC].iter().all(|v| v.is_finite())
}

/// A sample from its kinematic channels, the commands unknown (NaN).
pub fn sample_of(kinematic: [f64; N_KINEMATIC]) -> Sample {
    let mut s = [f64::NAN; N_CHANNELS];
    s[..N_KINEMATIC].copy_from_slice(&kinematic);
    s
}

/// A kinematic channel of the paper's Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    /// Geodetic longitude, degrees east.
    Longitude,
    /// Geodetic latitude, degrees north.
    Latitude,
    /// Altitude above mean sea level, feet.
    Altitude,
    /// Equivalent airspeed (true airspeed scaled by the square root of the density ratio), knots.
    Eas,
    /// Angle of attack, degrees.
    Alpha,
    /// Sideslip angle, degrees.
    Beta,
    /// Flight path angle relative to the ground, degrees (positive climbing).
    Gamma,
    /// Roll (bank) angle, degrees.
    Roll,
    /// Pitch angle, degrees.
    Pitch,
    /// Yaw (heading) angle, degrees in [0, 360).
    Yaw,
    /// Body roll rate p, degrees per second.
    P,
    /// Body pitch rate q, degrees per second.
    Q,
    /// Body yaw rate r, degrees per second.
    R,
    /// Aileron command, percent of the output's throw from trim (+ rolls right).
    AileronCommand,
    /// Elevator command, percent of the output's throw from trim (+ pitches up).
    ElevatorCommand,
    /// Rudder command, percent of the output's throw from trim (+ yaws right).
    RudderCommand,
    /// Throttle command, percent of the output's range above its minimum.
    ThrottleCommand,
}

impl Channel {
    /// Every channel, in column order.
    pub const ALL: [Channel; N_CHANNELS] = [
        Channel::Longitude,
        Channel::Latitude,
        Channel::Altitude,
        Channel::Eas,
        Channel::Alpha,
        Channel::Beta,
        Channel::Gamma,
        Channel::Roll,
        Channel::Pitch,
        Channel::Yaw,
        Channel::P,
        Channel::Q,
        Channel::R,
        Channel::AileronCommand,
        Channel::ElevatorCommand,
        Channel::RudderCommand,
        Channel::ThrottleCommand,
    ];

    /// The paper's 13 kinematic channels, in column order (the first of [`Channel::ALL`]).
    pub const KINEMATIC: [Channel; N_KINEMATIC] = {
        let mut k = [Channel::Longitude; N_KINEMATIC];
        let mut i = 0;
        while i < N_KINEMATIC {
            k[i] = Channel::ALL[i];
            i += 1;
        }
        k
    };

    /// The autopilot's commands, in column order (the last of [`Channel::ALL`]).
    pub const COMMANDS: [Channel; N_COMMANDS] = {
        let mut k = [Channel::AileronCommand; N_COMMANDS];
        let mut i = 0;
        while i < N_COMMANDS {
            k[i] = Channel::ALL[N_KINEMATIC + i];
            i += 1;
        }
        k
    };

    /// Whether this is one of the autopilot's commands rather than a kinematic channel.
    pub const fn is_command(self) -> bool {
        self.index() >= N_KINEMATIC
    }

    /// Column index of this channel in a [`Sample`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Machine name with its unit, as used in CSV headers and model files.
    pub const fn name(self) -> &'static str {
        match self {
            Channel::Longitude => "longitude_deg",
            Channel::Latitude => "latitude_deg",
            Channel::Altitude => "altitude_ft",
            Channel::Eas => "eas_kt",
            Channel::Alpha => "alpha_deg",
            Channel::Beta => "beta_deg",
            Channel::Gamma => "gamma_deg",
            Channel::Roll => "roll_deg",
            Channel::Pitch => "pitch_deg",
            Channel::Yaw => "yaw_deg",
            Channel::P => "p_dps",
            Channel::Q => "q_dps",
            Channel::R => "r_dps",
            Channel::AileronCommand => "aileron_cmd_pct",
            Channel::ElevatorCommand => "elevator_cmd_pct",
            Channel::RudderCommand => "rudder_cmd_pct",
            Channel::ThrottleCommand => "throttle_cmd_pct",
        }
    }

    /// Unit of the channel.
    pub const fn unit(self) -> &'static str {
        match self {
            Channel::Longitude | Channel::Latitude => "deg",
            Channel::Altitude => "ft",
            Channel::Eas => "kt",
            Channel::Alpha
            | Channel::Beta
            | Channel::Gamma
            | Channel::Roll
            | Channel::Pitch
            | Channel::Yaw => "deg",
            Channel::P | Channel::Q | Channel::R => "deg/s",
            Channel::AileronCommand
            | Channel::ElevatorCommand
            | Channel::RudderCommand
            | Channel::ThrottleCommand => "%",
        }
    }

    /// Human description, as in the paper's Table 1.
    pub const fn description(self) -> &'static str {
        match self {
            Channel::Longitude => "longitude",
            Channel::Latitude => "latitude",
            Channel::Altitude => "altitude",
            Channel::Eas => "equivalent airspeed",
            Channel::Alpha => "angle of attack",
            Channel::Beta => "sideslip",
            Channel::Gamma => "flight path angle",
            Channel::Roll => "roll angle",
            Channel::Pitch => "pitch angle",
            Channel::Yaw => "yaw angle",
            Channel::P => "roll angular velocity",
            Channel::Q => "pitch angular velocity",
            Channel::R => "yaw angular velocity",
            Channel::AileronCommand => "aileron command",
            Channel::ElevatorCommand => "elevator command",
            Channel::RudderCommand => "rudder command",
            Channel::ThrottleCommand => "throttle command",
        }
    }

    /// Parse a machine name ([`Channel::name`]).
    pub fn from_name(name: &str) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| c.name() == name)
    }
}

impl fmt::Display for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The CSV header of a flight file: time, then the kinematic channels in column order.
pub fn csv_header() -> String {
    header_of(&Channel::KINEMATIC)
}

/// The CSV header of a flight file that carries the autopilot's commands: [`csv_header`], then
/// the command channels.
pub fn csv_header_with_commands() -> String {
    header_of(&Channel::ALL)
}

fn header_of(channels: &[Channel]) -> String {
    let mut h = String::from("t_s");
    for c in channels {
        h.push(',');
        h.push_str(c.name());
    }
    h
}

/// A uniformly sampled record of the channels.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    /// Sample rate in hertz.
    pub rate_hz: f64,
    /// Time of the first sample, seconds.
    pub t0_s: f64,
    /// Samples, one per `1 / rate_hz` seconds.
    pub samples: Vec<Sample>,
}

/// Why a flight CSV could not be read.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    /// The underlying reader failed.
    #[error("cannot read flight CSV: {0}")]
    Io(#[from] io::Error),
    /// The file has no header line.
    #[error("flight CSV is empty (expected the header `{expected}`)")]
    Empty {
        /// The header that was expected.
        expected: String,
    },
    /// The header does not name the channels in order.
    #[error("flight CSV header is `{found}`, expected `{expected}`")]
    Header {
        /// The header found.
        found: String,
        /// The header that was expected.
        expected: String,
    },
    /// A data line is malformed.
    #[error("flight CSV line {line}: {problem}")]
    Line {
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        problem: String,
    },
    /// Fewer than two samples, or times not uniformly spaced.
    #[error("flight CSV: {0}")]
    Timing(String),
}

impl Flight {
    /// Time of sample `i`, seconds.
    pub fn time_s(&self, i: usize) -> f64 {
        self.t0_s + i as f64 / self.rate_hz
    }

    /// Duration covered from the first to the last sample, seconds.
    pub fn duration_s(&self) -> f64 {
        if self.samples.is_empty() {
            0.0
        } else {
            (self.samples.len() - 1) as f64 / self.rate_hz
        }
    }

    /// One channel as a column.
    pub fn column(&self, c: Channel) -> Vec<f64> {
        self.samples.iter().map(|s| s[c.index()]).collect()
    }

    /// Whether every sample carries the autopilot's commands.
    pub fn has_commands(&self) -> bool {
        !self.samples.is_empty() && self.samples.iter().all(has_commands)
    }

    /// Write the flight as CSV: with the [`csv_header_with_commands`] header when every sample
    /// carries the commands ([`Flight::has_commands`]), else with [`csv_header`].
    ///
    /// Values are written with Rust's shortest round-trip formatting, so reading the file back
    /// gives the same numbers bit for bit.
    ///
    /// # Errors
    /// Any error of the writer.
    pub fn write_csv<W: Write>(&self, mut w: W) -> io::Result<()> {
        let commands = self.has_commands();
        let n = if commands { N_CHANNELS } else { N_KINEMATIC };
        writeln!(
            w,
            "{}",
            if commands {
                csv_header_with_commands()
            } else {
                csv_header()
            }
        )?;
        for (i, s) in self.samples.iter().enumerate() {
            write!(w, "{}", self.time_s(i))?;
            for v in &s[..n] {
                write!(w, ",{v}")?;
            }
            writeln!(w)?;
        }
        w.flush()
    }

    /// Read a flight CSV written by [`Flight::write_csv`] (or any file with one of its two
    /// headers and uniformly spaced times). Without the command columns the commands are NaN.
    ///
    /// # Errors
    /// [`CsvError`] naming the line and the problem: a wrong header, a wrong field count, a
    /// value that is not a finite number, or times that are not uniformly increasing.
    pub fn read_csv<R: BufRead>(r: R) -> Result<Flight, CsvError> {
        let expected = csv_header();
        let mut lines = r.lines();
        let header = match lines.next() {
            None => return Err(CsvError::Empty { expected }),
            Some(h) => h?,
        };
        let header = header.trim_end_matches('\r').trim_start_matches('\u{feff}');
        let n = if header == expected {
            N_KINEMATIC
        } else if header == csv_header_with_commands() {
            N_CHANNELS
        } else {
            return Err(CsvError::Header {
                found: header.to_string(),
                expected: format!("{expected}` or `{}", csv_header_with_commands()),
            });
        };
        let mut times = Vec::new();
        let mut samples = Vec::new();
        for (i, line) in lines.enumerate() {
            let line_no = i + 2;
            let line = line?;
            let line = line.trim_end_matches('\r');
            if line.is_empty() {
                continue;
            }
            let mut fields = line.split(',');
            let mut row = [f64::NAN; N_CHANNELS + 1];
            for (k, slot) in row[..=n].iter_mut().enumerate() {
                let f = fields.next().ok_or_else(|| CsvError::Line {
                    line: line_no,
                    problem: format!("{} fields, expected {}", k, n + 1),
                })?;
                let v: f64 = f.trim().parse().map_err(|_| CsvError::Line {
                    line: line_no,
                    problem: format!("field {} `{}` is not a number", k + 1, f),
                })?;
                if !v.is_finite() {
                    return Err(CsvError::Line {
                        line: line_no,
                        problem: format!("field {} is not finite", k + 1),
                    });
                }
                *slot = v;
            }
            if fields.next().is_some() {
                return Err(CsvError::Line {
                    line: line_no,
                    problem: format!("more than {} fields", n + 1),
                });
            }
            times.push(row[0]);
            let mut s = [0.0; N_CHANNELS];
            s.copy_from_slice(&row[1..]);
            samples.push(s);
        }
        if times.len() < 2 {
            return Err(CsvError::Timing(format!(
                "{} samples; at least 2 are needed to know the rate",
                times.len()
            )));
        }
        let dt = (times[times.len() - 1] - times[0]) / (times.len() - 1) as f64;
        if dt <= 0.0 {
            return Err(CsvError::Timing("times do not increase".into()));
        }
        for (i, t) in times.iter().enumerate() {
            let expect = times[0] + i as f64 * dt;
            if (t - expect).abs() > 0.01 * dt {
                return Err(CsvError::Timing(format!(
                    "sample {} at t = {t} s, expected {expect} s: times must be uniformly spaced",
                    i + 1
                )));
            }
        }
        Ok(Flight {
            rate_hz: 1.0 / dt,
            t0_s: times[0],
            samples,
        })
    }
}

/// Earth radius for local offsets, m (the simulator's, NASA GTM_DesignSim `init_design.m`).
pub const EARTH_RADIUS_M: f64 = 6.370_432_46e6;

/// Offset of sample `to` from sample `from` in metres: north, east, up (flat earth about
/// `from`; accurate to well under a metre over the few kilometres of a window).
pub fn local_offset_m(from: &Sample, to: &Sample) -> [f64; 3] {
    LocalFrame::at(from).of(to)
}

/// A flat-earth frame at one sample, for many offsets from it (the cosine of its latitude
/// computed once).
#[derive(Debug, Clone, Copy)]
pub struct LocalFrame {
    lat: f64,
    lon: f64,
    alt: f64,
    cos_lat: f64,
}

impl LocalFrame {
    /// The frame at `origin`.
    pub fn at(origin: &Sample) -> LocalFrame {
        let lat = origin[Channel::Latitude.index()];
        LocalFrame {
            lat,
            lon: origin[Channel::Longitude.index()],
            alt: origin[Channel::Altitude.index()],
            cos_lat: lat.to_radians().cos(),
        }
    }

    /// Offset of `to` in metres: north, east, up.
    pub fn of(&self, to: &Sample) -> [f64; 3] {
        let dlat = (to[Channel::Latitude.index()] - self.lat).to_radians();
        let dlon = (to[Channel::Longitude.index()] - self.lon).to_radians();
        let dh = (to[Channel::Altitude.index()] - self.alt) * 0.3048;
        [
            dlat * EARTH_RADIUS_M,
            dlon * EARTH_RADIUS_M * self.cos_lat,
            dh,
        ]
    }
}

/// Distance in metres between the last samples of two flights (NaN if either is empty): how
/// far a damaged flight ends from the nominal one.
pub fn end_distance_m(a: &Flight, b: &Flight) -> f64 {
    match (a.samples.last(), b.samples.last()) {
        (Some(x), Some(y)) => {
            let d = local_offset_m(x, y);
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        }
        _ => f64::NAN,
    }
}

// === The classes ===

/// A damage class: the paper's five damage cases plus the undamaged aircraft.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DamageCase {
    /// No damage.
    Nominal,
    /// Left wingtip (about 25 % of the semispan) off, left aileron lost.
    Wing,
    /// Left elevator (both left segments) off.
    Elevator,
    /// Left horizontal stabilizer off, with the left elevator and the stabilizer trim.
    Stabilizer,
    /// Rudder off (both segments).
    Rudder,
    /// Vertical tail off, rudder with it.
    Tail,
}

impl DamageCase {
    /// Every class, nominal first, in the order of the model's class indices.
    pub const ALL: [DamageCase; 6] = [
        DamageCase::Nominal,
        DamageCase::Wing,
        DamageCase::Elevator,
        DamageCase::Stabilizer,
        DamageCase::Rudder,
        DamageCase::Tail,
    ];

    /// The five damage cases (every class but nominal).
    pub const DAMAGED: [DamageCase; 5] = [
        DamageCase::Wing,
        DamageCase::Elevator,
        DamageCase::Stabilizer,
        DamageCase::Rudder,
        DamageCase::Tail,
    ];

    /// Name used on the command line, in files and in alerts.
    pub const fn name(self) -> &'static str {
        match self {
            DamageCase::Nominal => "nominal",
            DamageCase::Wing => "wing",
            DamageCase::Elevator => "elevator",
            DamageCase::Stabilizer => "stabilizer",
            DamageCase::Rudder => "rudder",
            DamageCase::Tail => "tail",
        }
    }

    /// Class index (position in [`DamageCase::ALL`]).
    pub const fn index(self) -> usize {
        self as usize
    }
}

impl fmt::Display for DamageCase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown damage class name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown damage class `{0}` (expected one of nominal, wing, elevator, stabilizer, rudder, tail)"
)]
pub struct UnknownDamage(pub String);

impl FromStr for DamageCase {
    type Err = UnknownDamage;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DamageCase::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| UnknownDamage(s.to_string()))
    }
}

/// Written as its [`DamageCase::name`] (model cards, alert logs, reports).
impl serde::Serialize for DamageCase {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

/// Read from its [`DamageCase::name`]; any other string is an error naming it.
impl<'de> serde::Deserialize<'de> for DamageCase {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Heading in [0, 360) degrees of a yaw angle in radians.
pub fn heading_deg(psi: f64) -> f64 {
    let h = psi.to_degrees().rem_euclid(360.0);
    if h >= 360.0 { 0.0 } else { h }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_header_matches_spec() {
        for c in Channel::ALL {
            assert_eq!(Channel::from_name(c.name()), Some(c));
            assert_eq!(Channel::ALL[c.index()], c);
        }
        assert_eq!(
            csv_header(),
            "t_s,longitude_deg,latitude_deg,altitude_ft,eas_kt,alpha_deg,beta_deg,gamma_deg,roll_deg,pitch_deg,yaw_deg,p_dps,q_dps,r_dps"
        );
        assert_eq!(
            csv_header_with_commands(),
            format!(
                "{},aileron_cmd_pct,elevator_cmd_pct,rudder_cmd_pct,throttle_cmd_pct",
                csv_header()
            )
        );
        for (k, c) in Channel::KINEMATIC.into_iter().enumerate() {
            assert_eq!(c.index(), k);
            assert!(!c.is_command());
        }
        for (k, c) in Channel::COMMANDS.into_iter().enumerate() {
            assert_eq!(c.index(), N_KINEMATIC + k);
            assert!(c.is_command());
        }
    }

    #[test]
    fn csv_carries_the_commands_only_when_every_sample_has_them() {
        let mut f = Flight {
            rate_hz: 50.0,
            t0_s: 1.0,
            samples: (0..4)
                .map(|i| {
                    let mut s = sample_of([i as f64 + 0.25; N_KINEMATIC]);
                    for (k, v) in s[N_KINEMATIC..].iter_mut().enumerate() {
                        *v = -12.5 + (i * 4 + k) as f64;
                    }
                    s
                })
                .collect(),
        };
        let mut buf = Vec::new();
        f.write_csv(&mut buf).unwrap();
        assert!(String::from_utf8_lossy(&buf).starts_with(&csv_header_with_commands()));
        assert_eq!(Flight::read_csv(&buf[..]).unwrap().samples, f.samples);
        // One sample without commands: the file has none, and reads back with NaN there.
        f.samples[2][N_KINEMATIC + 1] = f64::NAN;
        let mut buf = Vec::new();
        f.write_csv(&mut buf).unwrap();
        let text = String::from_utf8_lossy(&buf);
        assert_eq!(text.lines().next(), Some(csv_header().as_str()));
        let g = Flight::read_csv(&buf[..]).unwrap();
        assert!(!g.has_commands() && g.samples.iter().all(|s| !has_commands(s)));
        for (a, b) in f.samples.iter().zip(&g.samples) {
            assert_eq!(a[..N_KINEMATIC], b[..N_KINEMATIC]);
        }
        // A command column that is not a number is refused like any other.
        let bad = format!(
            "{}\n0{}\n",
            csv_header_with_commands(),
            ",1".repeat(16) + ",x"
        );
        let e = Flight::read_csv(bad.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("field 18"), "{e}");
    }

    #[test]
    fn csv_round_trips_bit_for_bit() {
        let f = Flight {
            rate_hz: 200.0,
            t0_s: 0.0,
            samples: (0..5)
                .map(|i| {
                    let mut s = [0.0; N_CHANNELS];
                    for (k, v) in s.iter_mut().enumerate() {
                        *v = (i * N_CHANNELS + k) as f64 * 0.1 + 1.0 / 3.0;
                    }
                    s
                })
                .collect(),
        };
        let mut buf = Vec::new();
        f.write_csv(&mut buf).unwrap();
        let g = Flight::read_csv(&buf[..]).unwrap();
        assert_eq!(f.samples, g.samples);
        assert!((g.rate_hz - 200.0).abs() < 1e-9);
    }

    #[test]
    fn csv_errors_name_the_problem() {
        let e = Flight::read_csv(&b""[..]).unwrap_err();
        assert!(e.to_string().contains("empty"));
        let e = Flight::read_csv(&b"t,x\n"[..]).unwrap_err();
        assert!(e.to_string().contains("header"));
        let bad = format!("{}\n0,1,2\n", csv_header());
        let e = Flight::read_csv(bad.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        let nan = format!("{}\n0{}\n", csv_header(), ",NaN".repeat(13));
        let e = Flight::read_csv(nan.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }

    #[test]
    fn names_parse_and_unknown_is_an_error() {
        for d in DamageCase::ALL {
            assert_eq!(d.name().parse::<DamageCase>().unwrap(), d);
            assert_eq!(DamageCase::ALL[d.index()], d);
        }
        let e = "wingtip".parse::<DamageCase>().unwrap_err();
        assert!(e.to_string().contains("wingtip"));
        let json = serde_json::to_string(&DamageCase::ALL).unwrap();
        assert!(json.starts_with("[\"nominal\",\"wing\""), "{json}");
        let back: Vec<DamageCase> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, DamageCase::ALL);
        let e = serde_json::from_str::<DamageCase>("\"wingtip\"").unwrap_err();
        assert!(e.to_string().contains("wingtip"), "{e}");
    }
}
