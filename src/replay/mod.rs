//! Recorded flights: the simulator's flights as an autopilot would send them (the 13 channels
//! of a sample encoded as ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD and AOA_SSA at chosen rates,
//! with a 1 Hz HEARTBEAT), MAVLink logs ([`tlog`]), a sender that paces frames onto UDP by
//! their timestamps on an absolute schedule, and offline scoring of a recording on the
//! telemetry clock through the daemon's own ingest and scorer.

use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{
    ALTITUDE_DATA, AOA_SSA_DATA, ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, GLOBAL_POSITION_INT_DATA,
    HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavMessage, MavModeFlag, MavState,
    MavType, SERVO_OUTPUT_RAW_DATA, VFR_HUD_DATA, WIND_COV_DATA, WIND_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};

use crate::config::Config;
use crate::config::SigningKeyError;
use crate::ingest::{Choice, Counters, FrameSink};
use crate::model::Model;
use crate::scorer::{Detection, MonitorState, ScorerCore, TelemetryClock};
use crate::shutdown::Shutdown;
use crate::telemetry::{Channel, DamageCase, Flight, N_KINEMATIC, Sample, ServoOutput};
use crate::tlog;

/// Which autopilot's messages a stream is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// ArduPilot (ArduPlane): ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD, AOA_SSA, WIND.
    #[default]
    ArduPilot,
    /// PX4: ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, VFR_HUD, ALTITUDE,
    /// WIND_COV (no AOA_SSA).
    Px4,
}

impl Autopilot {
    /// Both, in the order the CLI lists them.
    pub const ALL: [Autopilot; 2] = [Autopilot::ArduPilot, Autopilot::Px4];

    /// As on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Autopilot::ArduPilot => "ardupilot",
            Autopilot::Px4 => "px4",
        }
    }
}

impl std::str::FromStr for Autopilot {
    type Err = String;
    fn from_str(s: &str) -> Result<Autopilot, String> {
        Autopilot::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| format!("unknown autopilot `{s}` (ardupilot or px4)"))
    }
}

/// Who flies the aircraft, as the autopilot's HEARTBEAT says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FlightMode {
    /// The autopilot flies a mission (ArduPlane AUTO, PX4 AUTO.MISSION): its loops are closed.
    #[default]
    Auto,
    /// The surfaces are the pilot's, no loop closed (ArduPlane and PX4 MANUAL): the paper's
    /// open-loop flight, its surfaces held at trim.
    Manual,
}

impl FlightMode {
    /// The mode a recorded flight was flown in: manual when its commands never move (the
    /// paper's open-loop flight, or one without commands), else under the autopilot.
    pub fn of(flight: &Flight) -> FlightMode {
        let first = flight.samples.first().map(|s| &s[N_KINEMATIC..]);
        let moving = flight.has_commands()
            && flight
                .samples
                .iter()
                .any(|s| Some(&s[N_KINEMATIC..]) != first);
        if moving {
            FlightMode::Auto
        } else {
            FlightMode::Manual
        }
    }
}

/// Encodes samples as an autopilot's MAVLink 2 stream.
#[derive(Debug, Clone)]
pub struct AutopilotEncoder {
    /// System id the frames carry.
    pub system_id: u8,
    /// Whose HEARTBEAT the frames carry.
    pub autopilot: Autopilot,
    /// The flight mode the HEARTBEAT carries.
    pub mode: FlightMode,
    seq: u8,
}

/// Metres per degree of latitude (and of longitude at the equator) on the sphere the
/// simulator flies over, for LOCAL_POSITION_NED.
const M_PER_DEG: f64 = 6_371_000.0 * std::f64::consts::PI / 180.0;

impl AutopilotEncoder {
    /// An encoder for system `system_id` (component 1, the autopilot), ArduPilot's.
    pub fn new(system_id: u8) -> AutopilotEncoder {
        AutopilotEncoder {
            system_id,
            autopilot: Autopilot::ArduPilot,
            mode: FlightMode::Auto,
            seq: 0,
        }
    }

    /// The same encoder, its HEARTBEAT in `mode`.
    pub fn in_mode(mut self, mode: FlightMode) -> AutopilotEncoder {
        self.mode = mode;
        self
    }

    /// An encoder for `autopilot`'s messages.
    pub fn of(system_id: u8, autopilot: Autopilot) -> AutopilotEncoder {
        AutopilotEncoder {
            autopilot,
            ..AutopilotEncoder::new(system_id)
        }
    }

    /// GLOBAL_POSITION_INT at `t_s` with the ground velocity `v_ned_mps` (NED, m/s), appended
    /// to `out`.
    pub fn global_position(
        &mut self,
        t_s: f64,
        s: &Sample,
        v_ned_mps: [f64; 3],
        out: &mut Vec<u8>,
    ) {
        let c = |ch: Channel| s[ch.index()];
        let cms = |v: f64| (v * 100.0).round().clamp(-32767.0, 32767.0) as i16;
        self.frame(
            &MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms: ms_of(t_s),
                lat: (c(Channel::Latitude) * 1e7).round() as i32,
                lon: (c(Channel::Longitude) * 1e7).round() as i32,
                alt: (c(Channel::Altitude) * 0.3048 * 1000.0).round() as i32,
                relative_alt: 0,
                vx: cms(v_ned_mps[0]),
                vy: cms(v_ned_mps[1]),
                vz: cms(v_ned_mps[2]),
                hdg: (c(Channel::Yaw) * 100.0).round().clamp(0.0, 35999.0) as u16,
            }),
            out,
        );
    }

    /// LOCAL_POSITION_NED at `t_s` (position from `origin`'s latitude, longitude and
    /// altitude, deg, deg, ft), appended to `out`.
    pub fn local_position(
        &mut self,
        t_s: f64,
        s: &Sample,
        origin: [f64; 3],
        v_ned_mps: [f64; 3],
        out: &mut Vec<u8>,
    ) {
        let c = |ch: Channel| s[ch.index()];
        self.frame(
            &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms_of(t_s),
                x: ((c(Channel::Latitude) - origin[0]) * M_PER_DEG) as f32,
                y: ((c(Channel::Longitude) - origin[1]) * M_PER_DEG * origin[0].to_radians().cos())
                    as f32,
                z: (-(c(Channel::Altitude) - origin[2]) * 0.3048) as f32,
                vx: v_ned_mps[0] as f32,
                vy: v_ned_mps[1] as f32,
                vz: v_ned_mps[2] as f32,
            }),
            out,
        );
    }

    /// VFR_HUD at `t_s` (`groundspeed_mps` the ground velocity's horizontal speed), appended to
    /// `out`.
    pub fn vfr_hud(&mut self, s: &Sample, groundspeed_mps: f64, out: &mut Vec<u8>) {
        let c = |ch: Channel| s[ch.index()];
        self.frame(
            &MavMessage::VFR_HUD(VFR_HUD_DATA {
                airspeed: (c(Channel::Eas) * 0.514_444) as f32,
                groundspeed: groundspeed_mps as f32,
                alt: (c(Channel::Altitude) * 0.3048) as f32,
                climb: 0.0,
                heading: c(Channel::Yaw).round() as i16,
                throttle: 0,
            }),
            out,
        );
    }

    /// PX4's ALTITUDE at `t_s`, appended to `out`.
    pub fn altitude(&mut self, t_s: f64, s: &Sample, out: &mut Vec<u8>) {
        let h = (s[Channel::Altitude.index()] * 0.3048) as f32;
        self.frame(
            &MavMessage::ALTITUDE(ALTITUDE_DATA {
                time_usec: us_of(t_s),
                altitude_monotonic: h,
                altitude_amsl: h,
                altitude_local: h,
                altitude_relative: h,
                altitude_terrain: f32::NAN,
                bottom_clearance: f32::NAN,
            }),
            out,
        );
    }

    /// The wind estimate `wind_ned_mps` (air-mass velocity, NED, m/s) as this autopilot sends
    /// it: ArduPilot's WIND (where it blows from, its 3-D speed, its down component), PX4's
    /// WIND_COV at `t_s`; appended to `out`.
    pub fn wind(&mut self, t_s: f64, wind_ned_mps: [f64; 3], out: &mut Vec<u8>) {
        let [n, e, d] = wind_ned_mps;
        let msg = match self.autopilot {
            Autopilot::ArduPilot => MavMessage::WIND(WIND_DATA {
                direction: crate::telemetry::heading_deg((-e).atan2(-n)) as f32,
                speed: (n * n + e * e + d * d).sqrt() as f32,
                speed_z: d as f32,
            }),
            Autopilot::Px4 => MavMessage::WIND_COV(WIND_COV_DATA {
                time_usec: us_of(t_s),
                wind_x: n as f32,
                wind_y: e as f32,
                wind_z: d as f32,
                var_horiz: 0.5,
                var_vert: 0.5,
                wind_alt: f32::NAN,
                horiz_accuracy: 0.7,
                vert_accuracy: 0.7,
            }),
        };
        self.frame(&msg, out);
    }

    /// The attitude at `t_s` as this autopilot sends it: ATTITUDE (ArduPilot) or
    /// ATTITUDE_QUATERNION (PX4), appended to `out`.
    pub fn attitude(&mut self, t_s: f64, s: &Sample, out: &mut Vec<u8>) {
        let c = |ch: Channel| s[ch.index()];
        let r = |x: f64| x.to_radians() as f32;
        let yaw = c(Channel::Yaw);
        let yaw = if yaw > 180.0 { yaw - 360.0 } else { yaw };
        let msg = match self.autopilot {
            Autopilot::ArduPilot => MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms_of(t_s),
                roll: r(c(Channel::Roll)),
                pitch: r(c(Channel::Pitch)),
                yaw: r(yaw),
                rollspeed: r(c(Channel::P)),
                pitchspeed: r(c(Channel::Q)),
                yawspeed: r(c(Channel::R)),
            }),
            Autopilot::Px4 => {
                let [w, x, y, z] = quaternion_of([c(Channel::Roll), c(Channel::Pitch), yaw]);
                MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: ms_of(t_s),
                    q1: w as f32,
                    q2: x as f32,
                    q3: y as f32,
                    q4: z as f32,
                    rollspeed: r(c(Channel::P)),
                    pitchspeed: r(c(Channel::Q)),
                    yawspeed: r(c(Channel::R)),
                })
            }
        };
        self.frame(&msg, out);
    }

    fn frame(&mut self, msg: &MavMessage, out: &mut Vec<u8>) {
        let h = MavHeader {
            system_id: self.system_id as u32,
            component_id: 1,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let _ = mavlink::write_versioned_msg(out, MavlinkVersion::V2, h, msg);
    }

    /// The four messages of one sample at time `t_s` (since boot), appended to `out`, ATTITUDE
    /// last so that it completes the sample at the receiver.
    pub fn encode(&mut self, t_s: f64, s: &Sample, out: &mut Vec<u8>) {
        self.encode_some(t_s, s, [true; 4], out);
    }

    /// A HEARTBEAT as a fixed-wing ArduPlane (or PX4) sends it, armed, in
    /// [`AutopilotEncoder::mode`], with the flags each sets (read in their sources:
    /// ArduPlane's `GCS_MAVLINK_Plane::base_mode`, PX4's `HEARTBEAT.hpp`). ArduPlane's custom
    /// mode is its mode number (MANUAL 0, AUTO 10), and with stick mixing on (its default) its
    /// base mode sets STABILIZE_ENABLED even in MANUAL; PX4's custom mode holds its main mode
    /// in bits 16-23 and sub-mode in bits 24-31 (MANUAL 1; AUTO 4, MISSION 4), and a
    /// fixed-wing's MANUAL leaves STABILIZE_ENABLED clear.
    pub fn heartbeat(&mut self, out: &mut Vec<u8>) {
        use MavModeFlag as F;
        let armed = F::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | F::MAV_MODE_FLAG_SAFETY_ARMED;
        let (custom_mode, base_mode) = match (self.autopilot, self.mode) {
            (Autopilot::ArduPilot, FlightMode::Manual) => (
                0,
                armed | F::MAV_MODE_FLAG_STABILIZE_ENABLED | F::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            ),
            (Autopilot::ArduPilot, FlightMode::Auto) => (
                10,
                armed
                    | F::MAV_MODE_FLAG_GUIDED_ENABLED
                    | F::MAV_MODE_FLAG_STABILIZE_ENABLED
                    | F::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            ),
            (Autopilot::Px4, FlightMode::Manual) => {
                (1 << 16, armed | F::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
            }
            (Autopilot::Px4, FlightMode::Auto) => (
                (4 << 16) | (4 << 24),
                armed
                    | F::MAV_MODE_FLAG_AUTO_ENABLED
                    | F::MAV_MODE_FLAG_GUIDED_ENABLED
                    | F::MAV_MODE_FLAG_STABILIZE_ENABLED,
            ),
        };
        self.frame(
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode,
                mavtype: MavType::MAV_TYPE_FIXED_WING,
                autopilot: match self.autopilot {
                    Autopilot::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                    Autopilot::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
                },
                base_mode,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
            out,
        );
    }

    /// SERVO_OUTPUT_RAW at time `t_s` with the first four outputs in microseconds (ArduPlane's
    /// default functions: 1 aileron, 2 elevator, 3 throttle, 4 rudder), the others unused (0),
    /// appended to `out`.
    pub fn servo_outputs(&mut self, t_s: f64, pwm: [u16; 4], out: &mut Vec<u8>) {
        self.frame(
            &MavMessage::SERVO_OUTPUT_RAW(SERVO_OUTPUT_RAW_DATA {
                // The message's time is a u32 of microseconds: it wraps after 71 minutes.
                time_usec: ((t_s * 1e6).round().max(0.0) as u64 % (1u64 << 32)) as u32,
                servo1_raw: pwm[0],
                servo2_raw: pwm[1],
                servo3_raw: pwm[2],
                servo4_raw: pwm[3],
                servo5_raw: 0,
                servo6_raw: 0,
                servo7_raw: 0,
                servo8_raw: 0,
                port: 0,
            }),
            out,
        );
    }

    /// Some of the four messages (`which`: GLOBAL_POSITION_INT, VFR_HUD, AOA_SSA, ATTITUDE),
    /// appended to `out` in that order. The sample carries no ground velocity:
    /// GLOBAL_POSITION_INT's is the airspeed along the heading and the flight-path angle
    /// ([`AutopilotEncoder::global_position`] takes a real one).
    pub fn encode_some(&mut self, t_s: f64, s: &Sample, which: [bool; 4], out: &mut Vec<u8>) {
        let c = |ch: Channel| s[ch.index()];
        let v = c(Channel::Eas) * 0.514_444;
        let (g, psi) = (c(Channel::Gamma).to_radians(), c(Channel::Yaw).to_radians());
        let vh = v * g.cos();
        if which[0] {
            self.global_position(t_s, s, [vh * psi.cos(), vh * psi.sin(), -v * g.sin()], out);
        }
        if which[1] {
            self.vfr_hud(s, v, out);
        }
        if which[2] {
            self.aoa_ssa(t_s, s, out);
        }
        if which[3] {
            self.attitude(t_s, s, out);
        }
    }

    /// AOA_SSA at `t_s`, appended to `out`.
    pub fn aoa_ssa(&mut self, t_s: f64, s: &Sample, out: &mut Vec<u8>) {
        self.aoa_ssa_angles(
            t_s,
            s[Channel::Alpha.index()],
            s[Channel::Beta.index()],
            out,
        );
    }

    /// AOA_SSA with these angle of attack and sideslip, deg.
    pub fn aoa_ssa_angles(&mut self, t_s: f64, alpha_deg: f64, beta_deg: f64, out: &mut Vec<u8>) {
        self.frame(
            &MavMessage::AOA_SSA(AOA_SSA_DATA {
                time_usec: us_of(t_s),
                AOA: alpha_deg as f32,
                SSA: beta_deg as f32,
            }),
            out,
        );
    }
}

/// A message's `time_boot_ms`.
fn ms_of(t_s: f64) -> u32 {
    (t_s * 1000.0).round().max(0.0) as u32
}

/// A message's `time_usec`.
fn us_of(t_s: f64) -> u64 {
    (t_s * 1e6).round().max(0.0) as u64
}

/// The unit quaternion `[w, x, y, z]` of roll, pitch, yaw `angles_deg` (3-2-1, body to NED).
pub fn quaternion_of(angles_deg: [f64; 3]) -> [f64; 4] {
    let [(sr, cr), (sp, cp), (sy, cy)] = angles_deg.map(|a| (a.to_radians() / 2.0).sin_cos());
    [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
}

/// How a flight is put on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireFormat {
    /// As an autopilot's MAVLink 2 messages, one datagram per sample.
    Mavlink,
    /// The simulator's native frames.
    Native,
}

/// How a flight is paced onto the wire.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pacing {
    /// Send every this many samples (1: all).
    pub every: usize,
    /// Speed factor (1.0: real time).
    pub speed: f64,
    /// Added to the flight's times on the wire, s (an autopilot's time since boot).
    pub t_offset_s: f64,
}

impl Default for Pacing {
    fn default() -> Self {
        Pacing {
            every: 1,
            speed: 1.0,
            t_offset_s: 0.0,
        }
    }
}

/// Send `flight` to `to` paced by its timestamps on an absolute schedule (no drift), each
/// sample one datagram (as MAVLink, with SERVO_OUTPUT_RAW when it carries the commands, and a
/// HEARTBEAT every second in `encoder`'s mode; [`FlightMode::of`] tells a flight's).
/// Returns the datagrams sent.
///
/// # Errors
/// The first socket error.
pub fn send_flight(
    socket: &UdpSocket,
    to: SocketAddr,
    flight: &Flight,
    format: WireFormat,
    pacing: Pacing,
    encoder: &mut AutopilotEncoder,
) -> std::io::Result<u64> {
    let Pacing {
        every,
        speed,
        t_offset_s,
    } = pacing;
    let start = Instant::now();
    let mut sent = 0;
    let mut buf = Vec::with_capacity(256);
    let per_second = (flight.rate_hz.round() as usize).max(1);
    for (i, s) in flight.samples.iter().enumerate().step_by(every.max(1)) {
        let t = flight.time_s(i);
        let due = start + Duration::from_secs_f64(((t - flight.t0_s) / speed).max(0.0));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        buf.clear();
        match format {
            WireFormat::Mavlink => {
                // A HEARTBEAT every second, as the autopilot sends it.
                if i % per_second < every.max(1) {
                    encoder.heartbeat(&mut buf);
                }
                // The commands, when the flight has them, ahead of the ATTITUDE they go with.
                if crate::telemetry::has_commands(s) {
                    encoder.servo_outputs(t + t_offset_s, servo_pwm(s), &mut buf);
                }
                encoder.encode(t + t_offset_s, s, &mut buf)
            }
            WireFormat::Native => {
                buf.extend_from_slice(&crate::ingest::encode_native(t + t_offset_s, s))
            }
        }
        socket.send_to(&buf, to)?;
        sent += 1;
    }
    Ok(sent)
}

/// The rates an autopilot stream sends its messages at, Hz. Each must divide the flight's
/// sample rate; the defaults send everything at the sample rate (what the model was trained
/// on) and HEARTBEAT at 1 Hz.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rates {
    /// ATTITUDE (it carries the time and completes a sample).
    pub attitude_hz: Option<f64>,
    /// GLOBAL_POSITION_INT.
    pub position_hz: Option<f64>,
    /// VFR_HUD.
    pub airspeed_hz: Option<f64>,
    /// AOA_SSA.
    pub air_data_hz: Option<f64>,
}

/// Every `k` samples for a rate of `hz` on a flight sampled at `rate_hz`.
fn stride(rate_hz: f64, hz: Option<f64>, what: &str) -> Result<usize, String> {
    let Some(hz) = hz else { return Ok(1) };
    let k = rate_hz / hz;
    if !(hz.is_finite() && hz > 0.0 && (k - k.round()).abs() < 1e-9 && k >= 1.0) {
        return Err(format!(
            "{what} rate {hz} Hz must divide the flight's sample rate {rate_hz} Hz"
        ));
    }
    Ok(k.round() as usize)
}

/// The frames an autopilot would send for `flight`, each with its time (flight time plus
/// `t_offset_s`, which is also the time since boot the frames carry): a HEARTBEAT every
/// second and the four telemetry messages at `rates`. Frames of one instant are in send order
/// (ATTITUDE last).
///
/// # Errors
/// A rate that does not divide the flight's sample rate.
pub fn autopilot_frames(
    flight: &Flight,
    rates: &Rates,
    system_id: u8,
    t_offset_s: f64,
) -> Result<Vec<(f64, Vec<u8>)>, String> {
    let strides = [
        stride(flight.rate_hz, rates.position_hz, "GLOBAL_POSITION_INT")?,
        stride(flight.rate_hz, rates.airspeed_hz, "VFR_HUD")?,
        stride(flight.rate_hz, rates.air_data_hz, "AOA_SSA")?,
        stride(flight.rate_hz, rates.attitude_hz, "ATTITUDE")?,
    ];
    let per_second = (flight.rate_hz.round() as usize).max(1);
    let mut enc = AutopilotEncoder::new(system_id).in_mode(FlightMode::of(flight));
    let mut out = Vec::new();
    // A flight that carries the autopilot's commands sends them as SERVO_OUTPUT_RAW beside
    // each ATTITUDE (before it, so that the sample it completes has them), on ArduPlane's
    // default outputs.
    let servos = flight.has_commands();
    for (i, s) in flight.samples.iter().enumerate() {
        let t = flight.time_s(i) + t_offset_s;
        let mut one = |f: &mut dyn FnMut(&mut AutopilotEncoder, &mut Vec<u8>)| {
            let mut b = Vec::with_capacity(64);
            f(&mut enc, &mut b);
            out.push((t, b));
        };
        if i % per_second == 0 {
            one(&mut |e, b| e.heartbeat(b));
        }
        for (m, k) in strides.iter().enumerate() {
            if servos && m == 3 && i % k == 0 {
                one(&mut |e, b| e.servo_outputs(t, servo_pwm(s), b));
            }
            if i % k == 0 {
                let mut which = [false; 4];
                which[m] = true;
                one(&mut |e, b| e.encode_some(t, s, which, b));
            }
        }
    }
    Ok(out)
}

/// SERVO_OUTPUT_RAW's outputs 1-4 for a sample's commands, on ArduPlane's default outputs
/// ([`ServoOutput::ARDUPLANE`]).
pub fn servo_pwm(s: &Sample) -> [u16; 4] {
    let mut pwm = [0u16; 4];
    for (k, o) in ServoOutput::ARDUPLANE.iter().enumerate() {
        if let Some(p) = pwm.get_mut(usize::from(o.output) - 1) {
            *p = o.pwm_us(s[N_KINEMATIC + k]);
        }
    }
    pwm
}

/// Join frames of the same instant into one datagram each (as an autopilot's router often
/// sends them; a fifth of the datagrams of one frame per datagram).
pub fn group_by_time(frames: &[(f64, Vec<u8>)]) -> Vec<(f64, Vec<u8>)> {
    let mut out: Vec<(f64, Vec<u8>)> = Vec::new();
    for (t, f) in frames {
        match out.last_mut() {
            Some((lt, buf)) if lt == t => buf.extend_from_slice(f),
            _ => out.push((*t, f.clone())),
        }
    }
    out
}

/// Send timed frames to `to`, each as its own datagram, paced by their times on an absolute
/// schedule from the first (no drift; frames whose time has come go out together) at `speed`
/// times real time, until done or `shutdown`. Returns the frames sent.
///
/// # Errors
/// The first socket error.
pub fn send_frames(
    socket: &UdpSocket,
    to: SocketAddr,
    frames: &[(f64, Vec<u8>)],
    speed: f64,
    shutdown: &Shutdown,
) -> std::io::Result<u64> {
    let Some(t0) = frames.first().map(|f| f.0) else {
        return Ok(0);
    };
    let start = Instant::now();
    let mut sent = 0;
    for (t, frame) in frames {
        let due = start + Duration::from_secs_f64(((t - t0) / speed).max(0.0));
        loop {
            let now = Instant::now();
            if due <= now || shutdown.is_triggered() {
                break;
            }
            std::thread::sleep((due - now).min(Duration::from_millis(50)));
        }
        if shutdown.is_triggered() {
            break;
        }
        socket.send_to(frame, to)?;
        sent += 1;
    }
    Ok(sent)
}

/// A recording to replay or score: timed MAVLink frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// (time, s; frame) in send order. For a .tlog the time is its receive timestamp; for a
    /// CSV flight the flight's own time.
    pub frames: Vec<(f64, Vec<u8>)>,
    /// Bytes at the end of a .tlog that held no whole record.
    pub truncated_tail_bytes: usize,
    /// Bytes inside a .tlog that held no record, skipped ([`tlog::Tlog::skipped_bytes`]).
    pub skipped_bytes: usize,
    /// Places where they were skipped.
    pub resyncs: usize,
}

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// A .tlog problem.
    #[error(transparent)]
    Tlog(#[from] tlog::TlogError),
    /// The CSV flight could not be read.
    #[error("{}: {source}", path.display())]
    Csv {
        /// The file.
        path: std::path::PathBuf,
        /// What was wrong.
        #[source]
        source: crate::telemetry::CsvError,
    },
    /// The CSV flight cannot be sent as an autopilot stream at the rates asked for.
    #[error("{}: {message}", path.display())]
    Rates {
        /// The file.
        path: std::path::PathBuf,
        /// What was wrong.
        message: String,
    },
}

/// Read a `.tlog` (MAVLink log) or a `.csv` (the simulator's flight, encoded as an autopilot
/// stream for `system_id` at `rates`), told apart by the extension.
///
/// # Errors
/// [`RecordingError`] naming the file and the problem.
pub fn read_recording(
    path: &Path,
    system_id: u8,
    rates: &Rates,
) -> Result<Recording, RecordingError> {
    let is_csv = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("csv"));
    if is_csv {
        let csv_err = |source: crate::telemetry::CsvError| RecordingError::Csv {
            path: path.to_path_buf(),
            source,
        };
        let f = std::fs::File::open(path).map_err(|e| csv_err(e.into()))?;
        let flight = Flight::read_csv(std::io::BufReader::new(f)).map_err(csv_err)?;
        let frames = autopilot_frames(&flight, rates, system_id, 0.0).map_err(|message| {
            RecordingError::Rates {
                path: path.to_path_buf(),
                message,
            }
        })?;
        Ok(Recording {
            frames,
            truncated_tail_bytes: 0,
            skipped_bytes: 0,
            resyncs: 0,
        })
    } else {
        let t = tlog::read(path)?;
        Ok(Recording {
            frames: t
                .frames
                .into_iter()
                .map(|(us, f)| (us as f64 * 1e-6, f))
                .collect(),
            truncated_tail_bytes: t.truncated_tail_bytes,
            skipped_bytes: t.skipped_bytes,
            resyncs: t.resyncs,
        })
    }
}

/// What scoring a recording on the telemetry clock decided.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct OfflineReport {
    /// The model that scored at the end, by its index in the order given
    /// ([`score_frames_choosing`]; 0 for [`score_frames`]).
    pub model_in_use: usize,
    /// Times the stream's rates made the scoring change models.
    pub model_switches: u64,
    /// Grid samples held back while the stream's rates did not yet tell which model fits it
    /// (several models; [`crate::ingest::Choice`]).
    pub held_samples: u64,
    /// Ingest counters (the chosen model's pipeline's).
    pub ingest: Counters,
    /// Samples not made because a message group was stale.
    pub stale_samples: u64,
    /// Samples refused because ATTITUDE came too slowly for the model's grid
    /// (`ingest.max_interpolated_periods`).
    pub too_slow_samples: u64,
    /// Samples refused because their commands were not known, for a model that reads them.
    pub no_commands_samples: u64,
    /// Samples refused, for a model that reads the commands, because the autopilot's
    /// HEARTBEAT said the pilot flies (MANUAL).
    pub manual_samples: u64,
    /// Samples refused because the autopilot's HEARTBEAT said the vehicle is not an aircraft on
    /// wings ([`crate::ingest::winged`]).
    pub wingless_samples: u64,
    /// Samples refused because the autopilot said the vehicle hovers on lift motors or is in a
    /// VTOL transition ([`crate::ingest::hover_mode`], EXTENDED_SYS_STATE).
    pub hover_samples: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks skipped inside long silences.
    pub skipped_ticks: u64,
    /// Windows scored beyond the model's envelope limits (models with an envelope).
    pub outside_windows: u64,
    /// Times the monitor went OUT_OF_ENVELOPE.
    pub out_of_envelope_entries: u64,
    /// Of the windows outside, those whose implied weight was outside the model's weight check
    /// (models with one).
    pub weight_outside_windows: u64,
    /// Windows scored.
    pub windows_scored: u64,
    /// Windows a gated model scored with its rough-air member.
    pub rough_windows: u64,
    /// Times a gated model changed member.
    pub member_switches: u64,
    /// Every damage alert: class, probability, telemetry time of the window's last sample.
    pub alerts: Vec<OfflineAlert>,
    /// Every state change: telemetry time of the tick, new state.
    pub states: Vec<StateChange>,
    /// Telemetry seconds scored (sum over continuous stretches).
    pub telemetry_s: f64,
    /// State at the end.
    pub final_state: Option<MonitorState>,
    /// Why the telemetry could not be (fully) used ([`crate::ingest::Pipeline::diagnosis`]).
    pub diagnosis: Vec<String>,
    /// What arrived per message group.
    pub health: crate::ingest::Health,
    /// Where alpha and sideslip came from (`ingest.air_data`).
    pub air_data: crate::ingest::AirDataUse,
    /// Bytes at the end of the recording that held no whole record (a .tlog cut off
    /// mid-record, as by a crash), ignored; 0 for a whole recording. [`score_frames`] sees only
    /// frames and leaves it 0: the caller that read the recording sets it from
    /// [`Recording::truncated_tail_bytes`].
    pub truncated_tail_bytes: usize,
    /// Bytes inside the recording that held no record (a corrupt stretch of a .tlog),
    /// skipped; set by the caller from [`Recording::skipped_bytes`], as the tail.
    pub skipped_bytes: usize,
}

/// A change of the monitor's state on the telemetry clock.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StateChange {
    /// Telemetry time of the tick that changed it, s.
    pub tick_t_s: f64,
    /// The state entered.
    pub state: MonitorState,
}

/// One alert found offline.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct OfflineAlert {
    /// Damage class.
    pub class: DamageCase,
    /// Its probability.
    pub probability: f32,
    /// Telemetry time of the window's last sample, s.
    pub telemetry_t_s: f64,
    /// Telemetry time of the tick, s.
    pub tick_t_s: f64,
}

impl From<(Detection, f64)> for OfflineAlert {
    fn from((d, tick): (Detection, f64)) -> Self {
        OfflineAlert {
            class: d.class,
            probability: d.probability,
            telemetry_t_s: d.telemetry_t_s,
            tick_t_s: tick,
        }
    }
}

/// Score timed frames through the daemon's own pipeline (ingest with the configuration's
/// system id and limits, the scorer with its maximum age) on the telemetry clock: the
/// decisions the wall-clock daemon makes when the same frames arrive in real time. The
/// pipeline is the configuration's ([`Config::pipeline`]), signing included.
///
/// # Errors
/// [`SigningKeyError`] if the configuration requires signing with a key file that cannot be
/// used.
pub fn score_frames<'a>(
    frames: impl IntoIterator<Item = &'a [u8]>,
    model: Arc<Model>,
    config: &Config,
) -> Result<OfflineReport, SigningKeyError> {
    score_frames_choosing(frames, &[model], config)
}

/// [`score_frames`] with several models in order of preference, chosen by the stream (its
/// rates, SERVO_OUTPUT_RAW and the autopilot's mode) as the daemon chooses them ([`crate::daemon::Daemon::start_choosing`],
/// [`crate::ingest::Choice`]): the report's counters and diagnosis are the chosen model's.
///
/// # Errors
/// As [`score_frames`].
///
/// # Panics
/// If `models` is empty.
pub fn score_frames_choosing<'a>(
    frames: impl IntoIterator<Item = &'a [u8]>,
    models: &[Arc<Model>],
    config: &Config,
) -> Result<OfflineReport, SigningKeyError> {
    let pipelines = models
        .iter()
        .map(|m| config.pipeline(m))
        .collect::<Result<Vec<_>, _>>()?;
    let mut choice = Choice::new(pipelines);
    let mut cores: Vec<ScorerCore> = models
        .iter()
        .map(|m| ScorerCore::new(m.clone(), config.scorer.max_age_s))
        .collect();
    let mut current = 0;
    let mut clock = TelemetryClock::new(models[0].tick_period_s);
    let (mut ticks, mut skipped) = (0, 0);
    let mut report = OfflineReport::default();
    let mut last_t: Option<f64> = None;
    let on_tick = |report: &mut OfflineReport, t: f64, o: &crate::scorer::TickOutcome| {
        if o.changed_from.is_some() {
            report.states.push(StateChange {
                tick_t_s: t,
                state: o.state,
            });
        }
        if let Some(d) = o.detection {
            report.alerts.push((d, t).into());
        }
        report.final_state = Some(o.state);
    };
    let mut restart = false;
    let mut heard_before: Option<f64> = None;
    for f in frames {
        let core = &mut cores[current];
        choice.datagram(
            f,
            |_| {},
            |t, s, mut c| {
                if c == crate::ingest::Continuity::Continuous
                    && let Some(l) = last_t
                {
                    report.telemetry_s += t - l;
                }
                last_t = Some(t);
                // After a change of model the first grid sample restarts the window (a break
                // or a time jump already does; the restart waits past unusable samples).
                use crate::ingest::Continuity as C;
                match c {
                    C::Continuous if std::mem::take(&mut restart) => {
                        c = crate::scorer::switch_restart(heard_before, t)
                    }
                    C::Gap | C::TimeJump => restart = false,
                    _ => {}
                }
                clock.push(core, t, s, c, |tt, o, _| on_tick(&mut report, tt, o));
            },
        );
        let m = match choice.update() {
            None => continue,
            Some(crate::ingest::ChoiceChange::First(m)) => {
                // The first choice: nothing was scored yet.
                current = m;
                clock = TelemetryClock::new(models[m].tick_period_s);
                continue;
            }
            Some(crate::ingest::ChoiceChange::Switch(m)) => m,
        };
        {
            // The old model's last windows, as far as its samples went, then the new model's
            // ticks on its own period, its window from the next sample (as the daemon does).
            if let Some(t) = cores[current].last_sample_t() {
                clock.finish(&mut cores[current], t, |tt, o, _| {
                    on_tick(&mut report, tt, o)
                });
            }
            heard_before = cores[current].last_heard_t();
            (ticks, skipped) = (ticks + clock.ticks, skipped + clock.skipped);
            // The new model's core takes the latched alert (or its absence) with its state.
            let latched = cores[current].latched();
            cores[m].take_latch(latched);
            let state = cores[m].state();
            if report.final_state != Some(state) {
                report.states.push(StateChange {
                    tick_t_s: last_t.unwrap_or(0.0),
                    state,
                });
                report.final_state = Some(state);
            }
            current = m;
            clock = TelemetryClock::new(models[m].tick_period_s);
            restart = true;
        }
    }
    if let Some(t) = last_t {
        clock.finish(&mut cores[current], t, |tt, o, _| {
            on_tick(&mut report, tt, o)
        });
    }
    let pipeline = choice.pipeline();
    report.model_in_use = current;
    report.model_switches = choice.switches;
    report.held_samples = choice.held();
    report.ingest = pipeline.counters;
    report.stale_samples = pipeline.assembler.stale;
    report.too_slow_samples = pipeline.too_slow;
    report.no_commands_samples = pipeline.no_commands;
    report.manual_samples = pipeline.manual;
    report.wingless_samples = pipeline.wingless;
    report.hover_samples = pipeline.hover;
    report.diagnosis = choice.diagnosis();
    report.health = pipeline.assembler.health;
    report.air_data = pipeline.assembler.air_data_use();
    report.ticks = ticks + clock.ticks;
    report.skipped_ticks = skipped + clock.skipped;
    report.outside_windows = cores.iter().map(|c| c.outside_windows).sum();
    report.out_of_envelope_entries = cores.iter().map(|c| c.out_of_envelope_entries).sum();
    report.weight_outside_windows = cores.iter().map(|c| c.weight_outside_windows).sum();
    report.windows_scored = cores.iter().map(|c| c.windows_scored).sum();
    report.rough_windows = cores.iter().map(|c| c.rough_windows).sum();
    report.member_switches = cores.iter().map(|c| c.member_switches).sum();
    Ok(report)
}

#[cfg(all(test, feature = "sim"))]
mod tests {
    use super::*;
    use crate::ingest::{Assembler, Counters, decode_mavlink, update_of};
    use crate::sim::{self, DamageCase, DesignPoint, FlightSpec};

    #[test]
    fn an_encoded_sample_decodes_back_within_the_wire_precision() {
        let f = sim::simulate(&FlightSpec::paper(
            DesignPoint::from_seed(5),
            DamageCase::Wing,
        ))
        .unwrap()
        .flight;
        let mut enc = AutopilotEncoder::new(1);
        let mut asm = Assembler::new(0.5);
        let mut got = None;
        for i in [1500usize, 1510] {
            let mut buf = Vec::new();
            enc.encode(f.time_s(i), &f.samples[i], &mut buf);
            let mut c = Counters::default();
            decode_mavlink(&buf, 1, &mut c, |_, m| {
                if let Some(x) = update_of(&m, &mut Counters::default()).and_then(|u| asm.push(u)) {
                    got = Some(x);
                }
            });
            assert_eq!(c.frames, 4);
        }
        let (t, s) = got.unwrap();
        assert!((t - f.time_s(1510)).abs() < 1e-3);
        let want = f.samples[1510];
        let tol = [
            1e-6, 1e-6, 0.01, 0.01, 1e-4, 1e-4, 0.05, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-3,
        ];
        for c in Channel::KINEMATIC {
            let mut d = (s[c.index()] - want[c.index()]).abs();
            if c == Channel::Yaw || c == Channel::Roll {
                d = d.min(360.0 - d);
            }
            assert!(
                d <= tol[c.index()],
                "{c}: {} vs {}",
                s[c.index()],
                want[c.index()]
            );
        }
    }
}
