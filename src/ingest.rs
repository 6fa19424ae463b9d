//! Ingest: datagrams in, samples on the model's grid out. A pure, synchronous core (no
//! sockets): [`decode_mavlink`] splits a datagram into MAVLink 1/2 frames and maps the four
//! telemetry messages onto the 13 channels; [`decode_native`] reads the simulator's replay
//! frame; [`Assembler`] joins the messages into whole samples; [`Resampler`] puts them on the
//! model's uniform grid and detects gaps, stale channels and time jumps.
//!
//! # Channel mapping (MAVLink, ardupilotmega dialect)
//!
//! | channel | message.field | conversion |
//! |---|---|---|
//! | roll, pitch, yaw | ATTITUDE.roll/pitch/yaw (rad) | degrees; yaw to [0, 360) |
//! | p, q, r | ATTITUDE.rollspeed/pitchspeed/yawspeed (rad/s) | deg/s |
//! | latitude, longitude | GLOBAL_POSITION_INT.lat/lon (deg * 1e7) | degrees |
//! | altitude | GLOBAL_POSITION_INT.alt (mm above MSL) | feet |
//! | flight path angle | GLOBAL_POSITION_INT.vx/vy/vz (cm/s, NED) | atan2(-vz, hypot(vx, vy)), degrees |
//! | equivalent airspeed | VFR_HUD.airspeed (m/s) | knots; ArduPilot reports its airspeed sensor's EAS here |
//! | alpha, beta | AOA_SSA.AOA/SSA (deg) | as is (`ingest.air_data = "aoa_ssa"`) |
//! | alpha, beta | ground velocity, attitude and wind | [`air_data_of`] (`"derived"`) |
//!
//! ATTITUDE (or, from an autopilot that sends no ATTITUDE, ATTITUDE_QUATERNION) carries the
//! time (`time_boot_ms`) and completes a sample; the other messages update the latest value of
//! their channels. A sample is only made when every message has been heard within
//! [`Assembler::stale_s`] of telemetry time.
//!
//! # Derived air data
//!
//! PX4 and older ArduPilot streams carry no AOA_SSA. The air-relative velocity is then the
//! ground velocity (GLOBAL_POSITION_INT or LOCAL_POSITION_NED vx/vy/vz, whichever came last)
//! less the autopilot's wind estimate (ArduPilot's WIND, PX4's WIND_COV; zero, and the
//! diagnosis says so, when neither arrives), turned into body axes by the attitude: alpha is
//! `atan2(w, u)` and sideslip `asin(v / |V|)`. This is how ArduPilot itself makes its AOA_SSA.
//! It cannot see a gust the wind estimate has not followed: under turbulence derived air data
//! err by the gust's angle (docs/telemetry.md measures it). With `ingest.air_data = "auto"`
//! (the default) a stream uses AOA_SSA if one arrives within `ingest.stale_s` of its first
//! ATTITUDE, and derived air data otherwise; the choice holds until the stream restarts.
//!
//! # Native replay frame (version 2), 148 bytes, little-endian
//!
//! ```text
//! offset size field
//! 0      2    magic b"DM"
//! 2      1    version (2)
//! 3      1    flags (0)
//! 4      8    time, s (f64)
//! 12     104  the 13 kinematic channels in telemetry order and units (f64 each)
//! 116    32   the 4 command channels (f64 each; NaN: not known)
//! ```
//!
//! Version 1 frames (116 bytes: no commands) are still read, their commands not known.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

use crate::telemetry::{
    Channel, N_CHANNELS, N_COMMANDS, N_KINEMATIC, Sample, ServoOutput, has_commands,
    kinematic_finite,
};

/// Native frame magic.
pub const NATIVE_MAGIC: [u8; 2] = *b"DM";
/// Native frame version written.
pub const NATIVE_VERSION: u8 = 2;
/// Native frame length.
pub const NATIVE_LEN: usize = 12 + 8 * N_CHANNELS;
/// Length of a version 1 native frame (no commands), still read.
pub const NATIVE_V1_LEN: usize = 12 + 8 * N_KINEMATIC;

/// What was rejected, by kind. Every datagram and frame lands in exactly one counter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counters {
    /// Datagrams received.
    pub datagrams: u64,
    /// MAVLink frames with a valid CRC.
    pub frames: u64,
    /// Bytes skipped while looking for a frame start.
    pub garbage_bytes: u64,
    /// Frames cut short by the end of the datagram.
    pub truncated: u64,
    /// Frames whose CRC did not match.
    pub bad_crc: u64,
    /// Frames of messages this dialect does not know.
    pub unknown_message: u64,
    /// Frames whose payload did not parse.
    pub parse_error: u64,
    /// Frames from another system than the configured autopilot.
    pub wrong_system: u64,
    /// Values that were NaN or infinite.
    pub non_finite: u64,
    /// Native frames of another version or length, or with a bad magic.
    pub bad_native: u64,
    /// Samples older than or as old as the last one (out of order, duplicated).
    pub out_of_order: u64,
    /// Frames without a MAVLink 2 signature where signing is required.
    pub unsigned: u64,
    /// Signed frames whose signature or timestamp did not verify.
    pub bad_signature: u64,
    /// Silences longer than the allowed gap (the grid restarted).
    pub gaps: u64,
    /// Times that went backwards (a new flight or a replay restart; the grid restarted).
    pub time_jumps: u64,
    /// Samples put on the grid.
    pub samples: u64,
}

/// A kind of rejected input: one per rejection counter of [`Counters`], the one list the
/// daemon's log, its report and the soak all iterate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Reject {
    /// [`Counters::garbage_bytes`].
    GarbageBytes,
    /// [`Counters::truncated`].
    Truncated,
    /// [`Counters::bad_crc`].
    BadCrc,
    /// [`Counters::unknown_message`].
    UnknownMessage,
    /// [`Counters::parse_error`].
    ParseError,
    /// [`Counters::wrong_system`].
    WrongSystem,
    /// [`Counters::non_finite`].
    NonFinite,
    /// [`Counters::bad_native`].
    BadNative,
    /// [`Counters::out_of_order`].
    OutOfOrder,
    /// [`Counters::unsigned`].
    Unsigned,
    /// [`Counters::bad_signature`].
    BadSignature,
}

impl Reject {
    /// Every kind, in the order of the fields of [`Counters`].
    pub const ALL: [Reject; 11] = [
        Reject::GarbageBytes,
        Reject::Truncated,
        Reject::BadCrc,
        Reject::UnknownMessage,
        Reject::ParseError,
        Reject::WrongSystem,
        Reject::NonFinite,
        Reject::BadNative,
        Reject::OutOfOrder,
        Reject::Unsigned,
        Reject::BadSignature,
    ];

    /// The counter's field name in [`Counters`] (and in every JSON report).
    pub const fn key(self) -> &'static str {
        match self {
            Reject::GarbageBytes => "garbage_bytes",
            Reject::Truncated => "truncated",
            Reject::BadCrc => "bad_crc",
            Reject::UnknownMessage => "unknown_message",
            Reject::ParseError => "parse_error",
            Reject::WrongSystem => "wrong_system",
            Reject::NonFinite => "non_finite",
            Reject::BadNative => "bad_native",
            Reject::OutOfOrder => "out_of_order",
            Reject::Unsigned => "unsigned",
            Reject::BadSignature => "bad_signature",
        }
    }

    /// What was rejected, for a log line ("Rejected telemetry: ...").
    pub const fn describe(self) -> &'static str {
        match self {
            Reject::GarbageBytes => "garbage bytes",
            Reject::Truncated => "truncated frames",
            Reject::BadCrc => "frames with a bad CRC",
            Reject::UnknownMessage => "unknown messages",
            Reject::ParseError => "unparsable payloads",
            Reject::WrongSystem => "frames from another system",
            Reject::NonFinite => "non-finite values",
            Reject::BadNative => "bad native frames",
            Reject::OutOfOrder => "out-of-order or duplicated samples",
            Reject::Unsigned => "unsigned frames (signing required)",
            Reject::BadSignature => "frames with a bad signature",
        }
    }
}

impl Counters {
    /// The counter of one kind of rejected input.
    pub const fn rejected(&self, kind: Reject) -> u64 {
        match kind {
            Reject::GarbageBytes => self.garbage_bytes,
            Reject::Truncated => self.truncated,
            Reject::BadCrc => self.bad_crc,
            Reject::UnknownMessage => self.unknown_message,
            Reject::ParseError => self.parse_error,
            Reject::WrongSystem => self.wrong_system,
            Reject::NonFinite => self.non_finite,
            Reject::BadNative => self.bad_native,
            Reject::OutOfOrder => self.out_of_order,
            Reject::Unsigned => self.unsigned,
            Reject::BadSignature => self.bad_signature,
        }
    }

    /// Every rejection counter with its kind, in [`Reject::ALL`] order.
    pub fn rejects(&self) -> impl Iterator<Item = (Reject, u64)> + '_ {
        Reject::ALL.into_iter().map(|k| (k, self.rejected(k)))
    }

    /// Everything rejected, of every kind.
    pub fn total_rejected(&self) -> u64 {
        self.rejects().map(|(_, n)| n).sum()
    }
}

/// A channel update decoded from one message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Update {
    /// ATTITUDE: time (s since boot), roll, pitch, yaw (deg), p, q, r (deg/s).
    Attitude {
        /// Time since the autopilot booted, s.
        t_s: f64,
        /// Roll, pitch, yaw, deg (yaw in [0, 360)).
        angles_deg: [f64; 3],
        /// p, q, r, deg/s.
        rates_dps: [f64; 3],
        /// From ATTITUDE_QUATERNION rather than ATTITUDE.
        quaternion: bool,
    },
    /// GLOBAL_POSITION_INT: latitude, longitude (deg), altitude (ft), flight-path angle (deg).
    Position {
        /// Latitude, longitude, deg.
        lat_lon_deg: [f64; 2],
        /// Altitude above MSL, ft.
        altitude_ft: f64,
        /// Flight-path angle, deg.
        gamma_deg: f64,
        /// Ground velocity, NED, m/s.
        v_ned_mps: [f64; 3],
    },
    /// LOCAL_POSITION_NED: ground velocity, NED, m/s.
    Velocity {
        /// Ground velocity, NED, m/s.
        v_ned_mps: [f64; 3],
    },
    /// WIND (ArduPilot) or WIND_COV (PX4): the autopilot's wind estimate.
    Wind {
        /// Air-mass velocity (where the wind blows to), NED, m/s.
        ned_mps: [f64; 3],
        /// From WIND_COV rather than WIND.
        covariance_message: bool,
    },
    /// VFR_HUD: equivalent airspeed, kt.
    Airspeed {
        /// Equivalent airspeed, kt.
        eas_kt: f64,
    },
    /// AOA_SSA: angle of attack and sideslip, deg.
    AirData {
        /// Angle of attack, deg.
        alpha_deg: f64,
        /// Sideslip, deg.
        beta_deg: f64,
    },
    /// HEARTBEAT from the autopilot (not from a ground station, or a companion or other
    /// component without an autopilot): whether it flies the aircraft ([`flown_by_autopilot`]).
    Mode {
        /// The autopilot's loops are closed.
        stabilized: bool,
        /// The vehicle's MAV_TYPE, when it is not an aircraft flown on wings
        /// ([`winged`]): a multicopter's, a submarine's or a rover's.
        wingless: Option<u8>,
        /// The mode hovers on lift motors: an ArduPlane QuadPlane's Q mode, its number
        /// ([`hover_mode`]).
        hover_mode: Option<u8>,
    },
    /// EXTENDED_SYS_STATE from the autopilot: a VTOL's state, when it says one.
    Vtol {
        /// Hovering or in a transition (MAV_VTOL_STATE_MC, TRANSITION_TO_FW or
        /// TRANSITION_TO_MC): `Some(true)`; on its wings (FW): `Some(false)`; not a VTOL
        /// (UNDEFINED): `None`.
        hover: Option<bool>,
    },
    /// SERVO_OUTPUT_RAW: eight of the autopilot's outputs, microseconds.
    Servo {
        /// The number of the first (1 on port 0, 9 on port 1), in the autopilot's numbering.
        first_output: u8,
        /// Outputs `first_output..first_output + 8` (0: not driven).
        pwm_us: [u16; 8],
    },
}

const M_TO_FT: f64 = 1.0 / 0.3048;
const MPS_TO_KT: f64 = 1.0 / 0.514_444;

fn finite<const N: usize>(v: [f64; N]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Roll, pitch and yaw (rad, 3-2-1) of a unit quaternion `[w, x, y, z]` (MAVLink's q1..q4,
/// body to NED); a quaternion of another length is normalised first, and one of no length (or
/// not finite) gives NaN.
pub fn euler_of(q: [f64; 4]) -> [f64; 3] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if !(n.is_finite() && n > 0.0) {
        // Not a rotation: no angles (counted as non-finite, not taken for level flight).
        return [f64::NAN; 3];
    }
    let [w, x, y, z] = q.map(|c| c / n);
    [
        (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y)),
        (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin(),
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)),
    ]
}

/// A wind estimate (WIND, WIND_COV) older than this, s of telemetry time, is no longer used
/// for derived air data (still air is assumed, and the diagnosis says so): ArduPilot sends WIND
/// at 1-2 Hz.
pub const WIND_STALE_S: f64 = 10.0;

/// Below this air-relative speed, m/s, angle of attack and sideslip are not defined (an
/// aircraft on the ground) and [`air_data_of`] gives none.
pub const MIN_AIR_DATA_SPEED_MPS: f64 = 1.0;

/// Angle of attack and sideslip, deg, of the air-relative velocity `v_air_ned_mps` (ground
/// velocity less wind, NED) seen from a body at roll, pitch, yaw `angles_deg`; `None` below
/// [`MIN_AIR_DATA_SPEED_MPS`].
pub fn air_data_of(angles_deg: [f64; 3], v_air_ned_mps: [f64; 3]) -> Option<[f64; 2]> {
    let [phi, theta, psi] = angles_deg.map(f64::to_radians);
    let (sf, cf) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = psi.sin_cos();
    let [n, e, d] = v_air_ned_mps;
    let u = ct * cp * n + ct * sp * e - st * d;
    let v = (sf * st * cp - cf * sp) * n + (sf * st * sp + cf * cp) * e + sf * ct * d;
    let w = (cf * st * cp + sf * sp) * n + (cf * st * sp - sf * cp) * e + cf * ct * d;
    let speed = (u * u + v * v + w * w).sqrt();
    if speed.is_nan() || speed < MIN_AIR_DATA_SPEED_MPS {
        return None;
    }
    Some([
        w.atan2(u).to_degrees(),
        (v / speed).clamp(-1.0, 1.0).asin().to_degrees(),
    ])
}

/// Whether a HEARTBEAT's vehicle type (MAV_TYPE) is an aircraft flown on wings, as the GTM
/// is: a fixed-wing aircraft, a VTOL (for ArduPlane, outside its Q modes,
/// [`flown_by_autopilot`]; a PX4 VTOL's hover is not told apart), or an unspecified vehicle
/// (GENERIC, taken at its word). A multicopter's, a helicopter's, a submarine's or a rover's
/// telemetry is not a fixed-wing aircraft's, and its outputs are not surfaces: no model fits
/// it. (An ArduPlane QuadPlane reports its `Q_MAV_TYPE`, which may be set to a multicopter's
/// type for a ground station's display; the diagnosis says so.)
pub fn winged(mavtype: mavlink::dialects::ardupilotmega::MavType) -> bool {
    use mavlink::dialects::ardupilotmega::MavType;
    matches!(
        mavtype,
        MavType::MAV_TYPE_GENERIC
            | MavType::MAV_TYPE_FIXED_WING
            | MavType::MAV_TYPE_VTOL_TAILSITTER_DUOROTOR
            | MavType::MAV_TYPE_VTOL_TAILSITTER_QUADROTOR
            | MavType::MAV_TYPE_VTOL_TILTROTOR
            | MavType::MAV_TYPE_VTOL_FIXEDROTOR
            | MavType::MAV_TYPE_VTOL_TAILSITTER
            | MavType::MAV_TYPE_VTOL_TILTWING
            | MavType::MAV_TYPE_VTOL_RESERVED5
    )
}

/// Whether a HEARTBEAT says the autopilot flies the aircraft on its wings (its loops closed on
/// the surfaces), as the flight model learnt it, rather than the pilot directly. ArduPlane sets
/// STABILIZE_ENABLED even in MANUAL (with stick mixing, its default;
/// `GCS_MAVLINK_Plane::base_mode`), so for ArduPlane (`arduplane`: an ArduPilot fixed-wing or
/// VTOL) its mode number decides: MANUAL (0) and TRAINING (3) are the pilot's, and a VTOL's Q
/// modes (17-23 and 25: QSTABILIZE to QACRO, LOITER_ALT_QLAND) hover on its lift motors. For
/// PX4 and any other autopilot or vehicle, STABILIZE_ENABLED (clear in a fixed-wing PX4's MANUAL
/// and ACRO).
pub fn flown_by_autopilot(arduplane: bool, custom_mode: u32, stabilize_enabled: bool) -> bool {
    if arduplane {
        !matches!(custom_mode, 0 | 3) && hover_mode(arduplane, custom_mode).is_none()
    } else {
        stabilize_enabled
    }
}

/// The ArduPlane mode number when it hovers on a QuadPlane's lift motors (QSTABILIZE 17, QHOVER
/// 18, QLOITER 19, QLAND 20, QRTL 21, QAUTOTUNE 22, QACRO 23, LOITER_ALT_QLAND 25), `None` for
/// any other mode or autopilot. PX4 says it by EXTENDED_SYS_STATE's VTOL state instead
/// ([`Update::Vtol`]). No model here knows a hover: the GTM flies on its wings only.
pub fn hover_mode(arduplane: bool, custom_mode: u32) -> Option<u8> {
    (arduplane && matches!(custom_mode, 17..=23 | 25)).then_some(custom_mode as u8)
}

/// Map a decoded message onto channel updates (`None` for messages that carry none, or for
/// non-finite values, which `counters.non_finite` counts).
pub fn update_of(msg: &MavMessage, counters: &mut Counters) -> Option<Update> {
    let u = match msg {
        MavMessage::ATTITUDE(a) => Update::Attitude {
            quaternion: false,
            t_s: a.time_boot_ms as f64 / 1000.0,
            angles_deg: [
                (a.roll as f64).to_degrees(),
                (a.pitch as f64).to_degrees(),
                crate::telemetry::heading_deg(a.yaw as f64),
            ],
            rates_dps: [
                (a.rollspeed as f64).to_degrees(),
                (a.pitchspeed as f64).to_degrees(),
                (a.yawspeed as f64).to_degrees(),
            ],
        },
        MavMessage::ATTITUDE_QUATERNION(a) => {
            let [roll, pitch, yaw] = euler_of([a.q1, a.q2, a.q3, a.q4].map(f64::from));
            Update::Attitude {
                quaternion: true,
                t_s: a.time_boot_ms as f64 / 1000.0,
                angles_deg: [
                    roll.to_degrees(),
                    pitch.to_degrees(),
                    crate::telemetry::heading_deg(yaw),
                ],
                rates_dps: [
                    (a.rollspeed as f64).to_degrees(),
                    (a.pitchspeed as f64).to_degrees(),
                    (a.yawspeed as f64).to_degrees(),
                ],
            }
        }
        MavMessage::GLOBAL_POSITION_INT(g) => {
            let (vx, vy, vz) = (g.vx as f64, g.vy as f64, g.vz as f64);
            Update::Position {
                lat_lon_deg: [g.lat as f64 * 1e-7, g.lon as f64 * 1e-7],
                altitude_ft: g.alt as f64 / 1000.0 * M_TO_FT,
                gamma_deg: (-vz).atan2(vx.hypot(vy)).to_degrees(),
                v_ned_mps: [vx * 0.01, vy * 0.01, vz * 0.01],
            }
        }
        MavMessage::LOCAL_POSITION_NED(l) => Update::Velocity {
            v_ned_mps: [l.vx, l.vy, l.vz].map(f64::from),
        },
        MavMessage::WIND(w) => {
            // ArduPilot: `direction` is where the wind comes from, deg; `speed` the length of
            // the 3-D wind vector and `speed_z` its down component, m/s.
            let (from, speed, down) = (
                (w.direction as f64).to_radians(),
                w.speed as f64,
                w.speed_z as f64,
            );
            let horizontal = (speed * speed - down * down).max(0.0).sqrt();
            Update::Wind {
                ned_mps: [-horizontal * from.cos(), -horizontal * from.sin(), down],
                covariance_message: false,
            }
        }
        MavMessage::WIND_COV(w) => Update::Wind {
            // PX4 leaves the vertical component NaN when it does not estimate it.
            ned_mps: [
                w.wind_x as f64,
                w.wind_y as f64,
                if w.wind_z.is_nan() {
                    0.0
                } else {
                    w.wind_z as f64
                },
            ],
            covariance_message: true,
        },
        MavMessage::VFR_HUD(v) => Update::Airspeed {
            eas_kt: v.airspeed as f64 * MPS_TO_KT,
        },
        MavMessage::AOA_SSA(a) => Update::AirData {
            alpha_deg: a.AOA as f64,
            beta_deg: a.SSA as f64,
        },
        MavMessage::HEARTBEAT(h) => {
            use mavlink::dialects::ardupilotmega::{MavAutopilot, MavModeFlag, MavType};
            if h.autopilot == MavAutopilot::MAV_AUTOPILOT_INVALID
                || h.mavtype == MavType::MAV_TYPE_GCS
            {
                return None;
            }
            let wings = winged(h.mavtype);
            let arduplane = h.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
                && h.mavtype != MavType::MAV_TYPE_GENERIC;
            Update::Mode {
                stabilized: wings
                    && flown_by_autopilot(
                        arduplane,
                        h.custom_mode,
                        h.base_mode
                            .contains(MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED),
                    ),
                wingless: (!wings).then_some(h.mavtype as u8),
                hover_mode: hover_mode(wings && arduplane, h.custom_mode),
            }
        }
        MavMessage::EXTENDED_SYS_STATE(e) => {
            use mavlink::dialects::ardupilotmega::MavVtolState;
            Update::Vtol {
                hover: match e.vtol_state {
                    MavVtolState::MAV_VTOL_STATE_UNDEFINED => None,
                    MavVtolState::MAV_VTOL_STATE_FW => Some(false),
                    _ => Some(true),
                },
            }
        }
        MavMessage::SERVO_OUTPUT_RAW(o) => {
            let raw = [
                o.servo1_raw,
                o.servo2_raw,
                o.servo3_raw,
                o.servo4_raw,
                o.servo5_raw,
                o.servo6_raw,
                o.servo7_raw,
                o.servo8_raw,
            ];
            // Port 0 carries outputs 1-8, port 1 outputs 9-16 (in the same eight fields); other
            // ports are banks the four commands cannot be mapped to.
            let first_output = match o.port {
                0 => 1,
                1 => 9,
                _ => return None,
            };
            Update::Servo {
                first_output,
                pwm_us: raw,
            }
        }
        _ => return None,
    };
    let ok = match u {
        Update::Attitude {
            t_s,
            angles_deg,
            rates_dps,
            ..
        } => t_s.is_finite() && finite(angles_deg) && finite(rates_dps),
        Update::Position {
            lat_lon_deg,
            altitude_ft,
            gamma_deg,
            v_ned_mps,
        } => {
            finite(lat_lon_deg)
                && altitude_ft.is_finite()
                && gamma_deg.is_finite()
                && finite(v_ned_mps)
        }
        Update::Velocity { v_ned_mps } => finite(v_ned_mps),
        Update::Wind { ned_mps, .. } => finite(ned_mps),
        Update::Airspeed { eas_kt } => eas_kt.is_finite(),
        Update::AirData {
            alpha_deg,
            beta_deg,
        } => alpha_deg.is_finite() && beta_deg.is_finite(),
        Update::Servo { .. } | Update::Mode { .. } | Update::Vtol { .. } => true,
    };
    if ok {
        Some(u)
    } else {
        counters.non_finite += 1;
        None
    }
}

/// Split one datagram into MAVLink frames (several may share a datagram), check each frame's
/// CRC, keep those from `system_id`, and pass every decoded message to `on_message`. Never
/// panics; every rejected byte or frame is counted.
pub fn decode_mavlink(
    buf: &[u8],
    system_id: u8,
    counters: &mut Counters,
    mut on_message: impl FnMut(MavHeader, MavMessage),
) {
    counters.datagrams += 1;
    split_frames(buf, false, system_id, counters, |_, h, m| on_message(h, m));
}

/// The frame splitter under [`decode_mavlink`]: `on_frame` also gets each accepted frame's raw
/// bytes (for recording). With `stream` set (TCP, serial) a frame cut short by the end of `buf`
/// is not counted: the returned length tells how much of `buf` was consumed, and the caller
/// keeps the rest for the next read. Without it (one datagram), the cut frame is counted as
/// truncated and everything is consumed.
pub fn split_frames(
    buf: &[u8],
    stream: bool,
    system_id: u8,
    counters: &mut Counters,
    on_frame: impl FnMut(&[u8], MavHeader, MavMessage),
) -> usize {
    split_frames_signed(buf, stream, system_id, None, counters, on_frame)
}

/// [`split_frames`], and with `signing` set, only MAVLink 2 frames whose signature verifies
/// with the shared key (and whose timestamp moves forward) are accepted; the others are
/// counted as `unsigned` or `bad_signature`.
pub fn split_frames_signed(
    buf: &[u8],
    stream: bool,
    system_id: u8,
    signing: Option<&mavlink::SigningData>,
    counters: &mut Counters,
    on_frame: impl FnMut(&[u8], MavHeader, MavMessage),
) -> usize {
    split(buf, stream, system_id, signing, counters, None, on_frame)
}

/// Who else is on the link: what [`Pipeline::diagnosis`] needs to name the autopilot when
/// `ingest.autopilot_system_id` is not its id.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OtherSystems {
    /// ATTITUDE or ATTITUDE_QUATERNION frames from other systems.
    pub attitude_frames: u64,
    /// The system the latest of them came from.
    pub attitude_system: Option<u8>,
}

/// ATTITUDE's and ATTITUDE_QUATERNION's message ids.
const ATTITUDE_IDS: [u32; 2] = [30, 31];

fn split(
    buf: &[u8],
    stream: bool,
    system_id: u8,
    signing: Option<&mavlink::SigningData>,
    counters: &mut Counters,
    mut others: Option<&mut OtherSystems>,
    mut on_frame: impl FnMut(&[u8], MavHeader, MavMessage),
) -> usize {
    let mut i = 0;
    while i < buf.len() {
        let (version, header_len, len_index) = match buf[i] {
            0xFE => (MavlinkVersion::V1, 6usize, 1usize),
            0xFD => (MavlinkVersion::V2, 10usize, 1usize),
            _ => {
                counters.garbage_bytes += 1;
                i += 1;
                continue;
            }
        };
        let cut = |counters: &mut Counters| {
            if stream {
                i
            } else {
                counters.truncated += 1;
                buf.len()
            }
        };
        if i + header_len > buf.len() {
            return cut(counters);
        }
        let payload_len = buf[i + len_index] as usize;
        let signed = version == MavlinkVersion::V2 && buf[i + 2] & 0x01 != 0;
        let frame_len = header_len + payload_len + 2 + if signed { 13 } else { 0 };
        if i + frame_len > buf.len() {
            return cut(counters);
        }
        let frame = &buf[i..i + frame_len];
        let (sysid, compid, seq, msgid) = match version {
            MavlinkVersion::V1 => (frame[3], frame[4], frame[2], frame[5] as u32),
            MavlinkVersion::V2 => (
                frame[5],
                frame[6],
                frame[4],
                u32::from_le_bytes([frame[7], frame[8], frame[9], 0]),
            ),
        };
        let payload = &frame[header_len..header_len + payload_len];
        let crc_at = header_len + payload_len;
        let stored = u16::from_le_bytes([frame[crc_at], frame[crc_at + 1]]);
        let extra = MavMessage::extra_crc(msgid);
        let calc = mavlink::calculate_crc(&frame[1..crc_at], extra);
        if calc != stored {
            // A bad CRC may also be a frame start inside garbage: resynchronise one byte on.
            counters.bad_crc += 1;
            i += 1;
            continue;
        }
        i += frame_len;
        counters.frames += 1;
        if sysid != system_id {
            counters.wrong_system += 1;
            if let Some(o) = others.as_deref_mut()
                && ATTITUDE_IDS.contains(&msgid)
            {
                o.attitude_frames += 1;
                o.attitude_system = Some(sysid);
            }
            continue;
        }
        if let Some(sd) = signing {
            if !signed {
                counters.unsigned += 1;
                continue;
            }
            let mut raw = mavlink::MAVLinkV2MessageRaw::new();
            raw.as_mut_slice()[..frame.len()].copy_from_slice(frame);
            if !sd.verify_signature(&raw) {
                counters.bad_signature += 1;
                continue;
            }
        }
        match MavMessage::parse(version, msgid, payload) {
            Ok(m) => on_frame(
                frame,
                MavHeader {
                    system_id: sysid as u32,
                    component_id: compid,
                    sequence: seq,
                },
                m,
            ),
            Err(mavlink::error::ParserError::UnknownMessage { .. }) => {
                counters.unknown_message += 1
            }
            Err(_) => counters.parse_error += 1,
        }
    }
    buf.len()
}

/// The whole pure ingest path for one telemetry source: datagrams or stream chunks in
/// (MAVLink or native frames), samples on the model's grid out, every rejection counted.
/// The daemon's ingest thread, offline scoring and the property tests all run this.
pub struct Pipeline {
    /// What was received and rejected.
    pub counters: Counters,
    /// Joins messages into samples.
    pub assembler: Assembler,
    resampler: Resampler,
    system_id: u8,
    max_gap_s: f64,
    signing: Option<mavlink::SigningData>,
    /// The shared key behind `signing`, so the frames the daemon sends can be signed with it.
    signing_key: Option<[u8; 32]>,
    /// Frames accepted from the autopilot's system, of any message.
    own_frames: u64,
    /// The most grid periods between ATTITUDE messages (their median interval) that the
    /// samples are put on the grid across; slower, they are unusable.
    max_interpolated_periods: f64,
    /// Samples refused because ATTITUDE was slower than that.
    pub too_slow: u64,
    /// Whether samples without the commands are refused (a model that reads them).
    require_commands: bool,
    /// Samples refused because their commands were not known.
    pub no_commands: u64,
    /// Samples refused, for a model that reads the commands, because the autopilot's
    /// HEARTBEAT said the pilot flies ([`flown_by_autopilot`]).
    pub manual: u64,
    /// Samples refused because the autopilot's HEARTBEAT said the vehicle is not an aircraft
    /// on wings ([`winged`]), for any model.
    pub wingless: u64,
    /// Samples refused because the autopilot said the vehicle hovers on lift motors or is in a
    /// VTOL transition (an ArduPlane Q mode, [`hover_mode`]; EXTENDED_SYS_STATE), for any model.
    pub hover: u64,
    /// Attitude from other systems.
    others: OtherSystems,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("counters", &self.counters)
            .field("system_id", &self.system_id)
            .field("signing", &self.signing.is_some())
            .finish_non_exhaustive()
    }
}

impl Pipeline {
    /// A pipeline for the autopilot `system_id` onto a grid of `rate_hz`, with the staleness
    /// and gap limits of the configuration.
    pub fn new(system_id: u8, rate_hz: f64, stale_s: f64, max_gap_s: f64) -> Pipeline {
        Pipeline {
            counters: Counters::default(),
            assembler: Assembler::new(stale_s),
            resampler: Resampler::new(rate_hz, max_gap_s),
            system_id,
            max_gap_s,
            signing: None,
            signing_key: None,
            own_frames: 0,
            max_interpolated_periods: f64::INFINITY,
            too_slow: 0,
            require_commands: false,
            no_commands: 0,
            manual: 0,
            wingless: 0,
            hover: 0,
            others: OtherSystems::default(),
        }
    }

    /// Refuse the samples (pass them on as [`Continuity::Unusable`], so the scorer says
    /// DEGRADED and the diagnosis names the rate needed) while ATTITUDE arrives more than
    /// `periods` grid periods apart (its median interval; `ingest.max_interpolated_periods`).
    /// A model trained on a stream at its grid rate has never seen the straight lines the
    /// resampler draws across a slower one. Unset: no limit.
    pub fn max_interpolated_periods(mut self, periods: f64) -> Pipeline {
        self.max_interpolated_periods = periods;
        self
    }

    /// Refuse samples whose commands are not known (no SERVO_OUTPUT_RAW within
    /// `ingest.stale_s`), passing them on as [`Continuity::Unusable`] so the scorer says
    /// DEGRADED and the diagnosis names the message: for a model that reads the commands.
    pub fn require_commands(mut self, required: bool) -> Pipeline {
        self.require_commands = required;
        self
    }

    /// Map the autopilot's outputs onto the command channels (`ingest.commands`).
    pub fn commands(mut self, outputs: [ServoOutput; N_COMMANDS]) -> Pipeline {
        self.assembler.commands = outputs;
        self
    }

    /// Take alpha and sideslip from AOA_SSA, derive them, or choose per stream
    /// (`ingest.air_data`; [`AirDataMode::Auto`] unless set).
    pub fn air_data(mut self, mode: AirDataMode) -> Pipeline {
        self.assembler.air_data = mode;
        self
    }

    /// Require MAVLink 2 signing with this 32-byte shared key: unsigned frames (MAVLink 1
    /// included) and frames whose signature does not verify are counted and dropped. Native
    /// frames carry no signature and are refused too (counted as `unsigned`).
    pub fn require_signing(mut self, key: [u8; 32]) -> Pipeline {
        self.signing = Some(mavlink::SigningData::from_config(
            mavlink::SigningConfig::new(key, 0, false, false),
        ));
        self.signing_key = Some(key);
        self
    }

    /// The shared key signing is required with, if it is.
    pub fn signing_key(&self) -> Option<[u8; 32]> {
        self.signing_key
    }

    /// Whether ATTITUDE's median interval is within what this pipeline's grid takes
    /// (`ingest.max_interpolated_periods` grid periods, with [`RATE_TOLERANCE`]); `None` before
    /// [`CHOICE_MIN_INTERVALS`] intervals are measured.
    pub fn attitude_fits(&self) -> Option<bool> {
        let slowest_s = self.slowest_attitude_interval_s();
        let h = &self.assembler.health;
        if h.n_intervals[0] < CHOICE_MIN_INTERVALS {
            return None;
        }
        h.interval_s(0).map(|dt| dt <= slowest_s)
    }

    /// Whether the stream fits this pipeline's model: its vehicle is not said to be other than
    /// an aircraft on wings ([`winged`]), ATTITUDE's rate fits its grid
    /// ([`Pipeline::attitude_fits`]) and, for a model that reads the commands, SERVO_OUTPUT_RAW
    /// arrives at that rate too and the autopilot flies the aircraft on its wings (its
    /// HEARTBEAT, [`flown_by_autopilot`]; a stream without HEARTBEAT for [`HEARTBEAT_WAIT_S`] is
    /// taken to be flown by it). `None`
    /// while it cannot be told yet: before [`CHOICE_MIN_INTERVALS`] ATTITUDE intervals, while
    /// SERVO_OUTPUT_RAW is still within the stream's first `ingest.stale_s` or has fewer
    /// intervals measured, or while the HEARTBEAT is awaited.
    pub fn stream_fits(&self) -> Option<bool> {
        if !self.attitude_fits()? || self.assembler.wingless.is_some() || self.assembler.hovering()
        {
            return Some(false);
        }
        if !self.require_commands {
            return Some(true);
        }
        let h = &self.assembler.health;
        let now = h.last_t_s[0]?;
        // When SERVO_OUTPUT_RAW last came in this stream (since its last restart).
        match self.assembler.heard[5] {
            None if self.assembler.is_starting(now) => return None,
            None => return Some(false),
            Some(l) if now - l > self.assembler.stale_s => return Some(false),
            Some(_) => {}
        }
        if h.n_intervals[SERVO_GROUP] < CHOICE_MIN_INTERVALS {
            return None;
        }
        if h.interval_s(SERVO_GROUP)
            .is_none_or(|dt| dt > self.slowest_attitude_interval_s())
        {
            return Some(false);
        }
        // A model that reads the commands learnt them under the autopilot's loops: in MANUAL
        // the pilot's commands answer nothing it knows.
        match self.assembler.stabilized {
            Some(s) => Some(s),
            None if now - self.assembler.first_t.unwrap_or(now) < HEARTBEAT_WAIT_S => None,
            None => Some(true),
        }
    }

    /// The longest median ATTITUDE interval the grid takes, s: `ingest.max_interpolated_periods`
    /// grid periods, with [`RATE_TOLERANCE`] (infinite when no limit is set).
    fn slowest_attitude_interval_s(&self) -> f64 {
        self.max_interpolated_periods * self.resampler.period_s * RATE_TOLERANCE
    }

    /// What a stream must be for this pipeline's model, in words: ATTITUDE's rate and, for a
    /// model that reads the commands, SERVO_OUTPUT_RAW and the autopilot flying.
    pub fn requirement(&self) -> String {
        let hz = self.needed_hz();
        if self.require_commands {
            format!(
                "ATTITUDE and SERVO_OUTPUT_RAW at {hz:.0} Hz or more, the autopilot flying a winged aircraft (not MANUAL)"
            )
        } else {
            format!("ATTITUDE at {hz:.0} Hz or more")
        }
    }

    /// Whether samples without the commands are refused ([`Pipeline::require_commands`]).
    pub fn requires_commands(&self) -> bool {
        self.require_commands
    }

    /// The grid rate, Hz.
    pub fn grid_hz(&self) -> f64 {
        1.0 / self.resampler.period_s
    }

    /// One datagram (MAVLink frames or one native frame, told apart by the first bytes).
    /// `on_frame` sees each accepted MAVLink frame's bytes; grid samples go to `emit`.
    pub fn datagram(
        &mut self,
        d: &[u8],
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    ) {
        if d.starts_with(&NATIVE_MAGIC) {
            if self.signing.is_some() {
                self.counters.datagrams += 1;
                self.counters.unsigned += 1;
                return;
            }
            if let Some((t, s)) = decode_native(d, &mut self.counters) {
                self.sample(t, &s, emit);
            }
        } else {
            self.counters.datagrams += 1;
            self.frames(d, false, on_frame, emit);
        }
    }

    /// MAVLink bytes from a stream (TCP, serial); returns how many were consumed (the rest
    /// is an incomplete frame to keep for the next read).
    pub fn stream(
        &mut self,
        d: &[u8],
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    ) -> usize {
        self.frames(d, true, on_frame, emit)
    }

    fn frames(
        &mut self,
        d: &[u8],
        stream: bool,
        mut on_frame: impl FnMut(&[u8]),
        mut emit: impl FnMut(f64, &Sample, Continuity),
    ) -> usize {
        // Each sample goes to the resampler as soon as its ATTITUDE completes it, however many
        // one read holds (a TCP reader that fell behind gets dozens). The sample counters are
        // kept apart while the splitter holds the frame counters, and added after.
        let mut values = Counters::default();
        let slowest_s = self.slowest_attitude_interval_s();
        let asm = &mut self.assembler;
        let rs = &mut self.resampler;
        let signing = self.signing.as_ref();
        let own = &mut self.own_frames;
        let too_slow = &mut self.too_slow;
        let no_commands = &mut self.no_commands;
        let manual = &mut self.manual;
        let wingless = &mut self.wingless;
        let hover = &mut self.hover;
        let require_commands = self.require_commands;
        let used = split(
            d,
            stream,
            self.system_id,
            signing,
            &mut self.counters,
            Some(&mut self.others),
            |raw, header, m| {
                *own += 1;
                on_frame(raw);
                // The flight mode is the autopilot component's (a camera or gimbal of the same
                // system sends its own HEARTBEAT).
                if matches!(
                    m,
                    MavMessage::HEARTBEAT(_) | MavMessage::EXTENDED_SYS_STATE(_)
                ) && header.component_id != AUTOPILOT_COMPONENT
                {
                    return;
                }
                let Some(u) = update_of(&m, &mut values) else {
                    return;
                };
                let attitude_t = match u {
                    Update::Attitude { t_s, .. } => Some(t_s),
                    _ => None,
                };
                let stale = asm.stale;
                let made = asm.push(u);
                // An ATTITUDE that made no sample is unusable telemetry only when it was
                // refused for staleness (not when ignored as the second attitude message, nor
                // while the air data source is being chosen).
                let refused = asm.stale > stale;
                // What the vehicle is comes before how fast it reports: a copter's slow stream
                // is counted as a copter's.
                match (made, attitude_t.filter(|_| refused)) {
                    (Some((t, s)), _) if asm.wingless.is_some() => {
                        *wingless += 1;
                        emit(t, &s, Continuity::Unusable)
                    }
                    (Some((t, s)), _) if asm.hovering() => {
                        *hover += 1;
                        emit(t, &s, Continuity::Unusable)
                    }
                    (Some((t, _)), _)
                        if asm.health.interval_s(0).is_some_and(|dt| dt > slowest_s) =>
                    {
                        *too_slow += 1;
                        emit(t, &asm.latest, Continuity::Unusable)
                    }
                    (Some((t, s)), _) if require_commands && !has_commands(&s) => {
                        // In a stream's first stale_s the commands may not have come yet.
                        if asm.is_starting(t) {
                            asm.starting += 1;
                        } else {
                            *no_commands += 1;
                            emit(t, &s, Continuity::Unusable)
                        }
                    }
                    (Some((t, s)), _) if require_commands && asm.stabilized == Some(false) => {
                        *manual += 1;
                        emit(t, &s, Continuity::Unusable)
                    }
                    (Some((t, s)), _) => resample(rs, &mut values, t, &s, &mut emit),
                    (None, Some(t)) => emit(t, &asm.latest, Continuity::Unusable),
                    (None, None) => {}
                }
            },
        );
        let c = &mut self.counters;
        c.non_finite += values.non_finite;
        c.samples += values.samples;
        c.out_of_order += values.out_of_order;
        c.gaps += values.gaps;
        c.time_jumps += values.time_jumps;
        used
    }

    /// Why the telemetry so far cannot be (fully) used, one plain sentence per problem, each
    /// naming the message and the configuration key involved; empty when every sample could be
    /// made. Native frames are whole samples and never need a diagnosis.
    pub fn diagnosis(&self) -> Vec<String> {
        let c = &self.counters;
        let h = &self.assembler.health;
        let mut out = Vec::new();
        if h.count.iter().all(|&n| n == 0) {
            // No channel message from the autopilot (native frames only need none).
            let elsewhere = match self.others.attitude_system {
                Some(id) => format!(
                    "; {} ATTITUDE frames came from system {id}: is that the autopilot?",
                    self.others.attitude_frames
                ),
                None => String::new(),
            };
            if c.samples > 0 {
            } else if self.own_frames > 0 {
                out.push(format!(
                    "{} frames from system {} (ingest.autopilot_system_id) but none of ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, VFR_HUD, AOA_SSA{elsewhere}",
                    self.own_frames, self.system_id
                ));
            } else if c.wrong_system > 0 {
                out.push(format!(
                    "no frame from system {} (ingest.autopilot_system_id); {} came from other systems{elsewhere}",
                    self.system_id, c.wrong_system
                ));
            } else if c.frames > 0 {
                out.push(format!(
                    "{} frames but none of ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, VFR_HUD, AOA_SSA",
                    c.frames
                ));
            } else if c.datagrams > 0 {
                out.push(format!(
                    "{} datagrams but no valid frame in them (see the rejection counters)",
                    c.datagrams
                ));
            }
            if self.no_commands > 0 {
                out.push(format!(
                    "{} samples refused because they carry no commands (native frames of version 1, a flight CSV without the command columns, or commands not known), and the model reads them",
                    self.no_commands
                ));
            }
            return out;
        }
        let asm = &self.assembler;
        let derived = asm.air_data_source() == Some(AirDataSource::Derived);
        for (g, (msg, what)) in GROUPS.iter().enumerate() {
            if (g == 3 && derived) || (g == SERVO_GROUP && !self.require_commands) {
                continue;
            }
            if h.count[g] == 0 {
                let hint = match g {
                    3 => " (ingest.air_data = \"auto\" or \"derived\" derives them from ground velocity, attitude and wind)".to_string(),
                    SERVO_GROUP => format!(
                        ", and the model reads them (a model of the kinematic channels does not); {}",
                        rate_hint(g, self.needed_hz())
                    ),
                    _ => String::new(),
                };
                out.push(format!("{msg} ({what}) never received{hint}"));
                continue;
            }
            let Some(dt) = h.interval_s(g) else { continue };
            let (limit, key) = if g == 0 {
                (self.max_gap_s, "ingest.max_gap_s")
            } else {
                (self.assembler.stale_s, "ingest.stale_s")
            };
            if dt > limit {
                out.push(format!(
                    "{msg} arrives every {dt:.2} s ({:.1} Hz): slower than {key} = {limit} s allows; {}",
                    1.0 / dt,
                    rate_hint(g, (1.0 / limit).ceil())
                ));
            }
        }
        let grid_hz = 1.0 / self.resampler.period_s;
        let periods = self.interpolated_periods();
        let need_hz = self.needed_hz();
        if let Some(dt) = h.interval_s(0)
            && dt > periods * self.resampler.period_s * RATE_TOLERANCE
        {
            out.push(format!(
                "ATTITUDE at {:.1} Hz (median interval {dt:.3} s) is too slow for the model's {grid_hz:.0} Hz grid, which needs it at {need_hz:.0} Hz or more (the resampler interpolates across {:.0} grid samples{}): {}",
                1.0 / dt,
                dt / self.resampler.period_s,
                if self.too_slow > 0 {
                    if self.require_commands
                        && self.max_interpolated_periods >= commands_max_interpolated_periods(grid_hz)
                    {
                        format!(
                            "; {} samples refused, {} grid periods apart at most for a model that reads the commands, whatever ingest.max_interpolated_periods says",
                            self.too_slow,
                            commands_max_interpolated_periods(grid_hz)
                        )
                    } else {
                        format!(
                            "; {} samples refused, ingest.max_interpolated_periods = {}",
                            self.too_slow, self.max_interpolated_periods
                        )
                    }
                } else {
                    String::new()
                },
                rate_hint(0, need_hz)
            ));
        }
        if let Some(t) = self.assembler.wingless {
            out.push(format!(
                "the autopilot's HEARTBEAT says the vehicle is not an aircraft on wings (MAV_TYPE {t}; {} samples refused): every model here is a fixed-wing transport's (an ArduPlane QuadPlane reports its Q_MAV_TYPE: 0 or a VTOL type says what it is)",
                self.wingless
            ));
        } else if self.wingless > 0 {
            out.push(format!(
                "{} samples refused while the autopilot's HEARTBEAT said the vehicle was not an aircraft on wings",
                self.wingless
            ));
        }
        if self.assembler.hovering() {
            out.push(format!(
                "the autopilot says the vehicle hovers on its lift motors ({}; {} samples refused): every model here knows flight on the wings only, and monitoring resumes once it flies on them",
                self.assembler.hover_cause(),
                self.hover
            ));
        } else if self.hover > 0 {
            out.push(format!(
                "{} samples refused while the autopilot said the vehicle hovered on its lift motors or was in a VTOL transition",
                self.hover
            ));
        }
        if self.manual > 0 {
            out.push(format!(
                "{} samples refused because the autopilot's HEARTBEAT said the pilot flies (MANUAL or TRAINING{}): this model reads the commands, and learnt them under the autopilot's loops",
                self.manual,
                if self.assembler.stabilized == Some(false) {
                    ", as it still says"
                } else {
                    "; it flies again now"
                }
            ));
        }
        if self.no_commands > 0 {
            out.push(format!(
                "{} samples refused because SERVO_OUTPUT_RAW had not arrived within ingest.stale_s = {} s (outputs {} for the aileron, elevator, rudder and throttle, ingest.commands)",
                self.no_commands,
                self.assembler.stale_s,
                self.assembler
                    .commands
                    .iter()
                    .map(|o| o.output.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        if derived && !asm.wind_in_use {
            out.push(format!(
                "no WIND (ArduPilot) or WIND_COV (PX4) {}: angle of attack and sideslip are derived as if the air were still, and err by the wind",
                if asm.wind_messages == 0 {
                    "received".to_string()
                } else {
                    format!("in the last {WIND_STALE_S} s")
                }
            ));
        }
        if self.assembler.stale > 0 {
            out.push(format!(
                "{} of {} ATTITUDE messages made no sample: another message group was stale or missing (ingest.stale_s = {} s)",
                self.assembler.stale, h.count[0], self.assembler.stale_s
            ));
        }
        out
    }

    /// The most grid periods ATTITUDE may come apart (the limit set, or
    /// [`MAX_INTERPOLATED_PERIODS`]).
    fn interpolated_periods(&self) -> f64 {
        if self.max_interpolated_periods.is_finite() {
            self.max_interpolated_periods
        } else {
            MAX_INTERPOLATED_PERIODS
        }
    }

    /// The rate the model's grid needs ATTITUDE (and SERVO_OUTPUT_RAW) at, Hz.
    pub fn needed_hz(&self) -> f64 {
        let grid_hz = 1.0 / self.resampler.period_s;
        (grid_hz / self.interpolated_periods()).ceil()
    }

    /// One whole sample (native frames arrive as samples).
    pub fn sample(&mut self, t: f64, s: &Sample, mut emit: impl FnMut(f64, &Sample, Continuity)) {
        if self.require_commands && !has_commands(s) {
            self.no_commands += 1;
            emit(t, s, Continuity::Unusable);
            return;
        }
        resample(&mut self.resampler, &mut self.counters, t, s, &mut emit);
    }
}

/// Where a link's bytes go: one [`Pipeline`], or a [`Choice`] of several.
pub trait FrameSink {
    /// One datagram ([`Pipeline::datagram`]).
    fn datagram(
        &mut self,
        d: &[u8],
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    );
    /// Stream bytes; returns how many were consumed ([`Pipeline::stream`]).
    fn stream(
        &mut self,
        d: &[u8],
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    ) -> usize;
}

impl FrameSink for Pipeline {
    fn datagram(
        &mut self,
        d: &[u8],
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    ) {
        Pipeline::datagram(self, d, on_frame, emit);
    }

    fn stream(
        &mut self,
        d: &[u8],
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    ) -> usize {
        Pipeline::stream(self, d, on_frame, emit)
    }
}

/// ATTITUDE intervals measured before a [`Choice`] is made on their median, and ATTITUDE
/// messages a better fit must stay the best before the choice changes to it.
pub const CHOICE_MIN_INTERVALS: usize = 8;

/// Several pipelines over the same link, one per model in order of preference, each onto its
/// own model's grid: every one reads every frame (so each knows the stream's rates), and the
/// samples of the chosen one go on. The choice is the first pipeline the stream fits
/// ([`Pipeline::stream_fits`]: ATTITUDE's rate within its grid and, for a model that reads the
/// commands, SERVO_OUTPUT_RAW at that rate too). Until the stream's rates tell which, no
/// sample goes on (they are counted in [`Choice::held`]); if it fits none, the first is chosen,
/// and its diagnosis names what it needs. Afterwards [`Choice::update`] changes the choice when
/// the rates do. The first pipeline alone sees `on_frame` (a frame is recorded once).
#[derive(Debug)]
pub struct Choice {
    pipelines: Vec<Pipeline>,
    chosen: usize,
    /// Whether the first choice is made (from the start with a single pipeline).
    decided: bool,
    /// Another pipeline found to fit better, and the ATTITUDE count when it was first found.
    candidate: Option<(usize, u64)>,
    /// Times the choice changed after the first.
    pub switches: u64,
    /// Per pipeline, grid samples (or unusable ones) dropped while the first choice was not
    /// yet made.
    held: Vec<u64>,
    /// The first choice, made but not yet reported by [`Choice::update`].
    first: Option<usize>,
    /// The first choice once made (whose dropped samples [`Choice::held`] reports).
    first_chosen: usize,
}

/// A choice [`Choice::update`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChoiceChange {
    /// The first choice (this pipeline's samples go on from now).
    First(usize),
    /// A change of choice after the first (the samples go on from this pipeline instead).
    Switch(usize),
}

impl Choice {
    /// A choice among `pipelines` (at least one); a single one is chosen from the start.
    ///
    /// # Panics
    /// If `pipelines` is empty.
    pub fn new(pipelines: Vec<Pipeline>) -> Choice {
        assert!(!pipelines.is_empty(), "a choice needs a pipeline");
        let n = pipelines.len();
        Choice {
            decided: pipelines.len() == 1,
            pipelines,
            chosen: 0,
            candidate: None,
            switches: 0,
            held: vec![0; n],
            first: None,
            first_chosen: 0,
        }
    }

    /// The chosen pipeline's index (the first while [`Choice::is_decided`] is false).
    pub fn chosen(&self) -> usize {
        self.chosen
    }

    /// Whether the first choice is made, so that samples go on.
    pub fn is_decided(&self) -> bool {
        self.decided
    }

    /// The first chosen pipeline's grid samples (unusable ones included) dropped while the
    /// choice was not yet made.
    pub fn held(&self) -> u64 {
        self.held[self.first_chosen]
    }

    /// The chosen pipeline (its counters and diagnosis are the stream's as its model gets it).
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipelines[self.chosen]
    }

    /// The pipelines, in order of preference.
    pub fn pipelines(&self) -> &[Pipeline] {
        &self.pipelines
    }

    /// The chosen pipeline's [`Pipeline::diagnosis`], and, when there are several and the
    /// stream is known to fit none, what each needs.
    pub fn diagnosis(&self) -> Vec<String> {
        let mut out = self.pipeline().diagnosis();
        if self.pipelines.len() > 1 && self.best() == Some(None) {
            let needs: Vec<String> = self
                .pipelines
                .iter()
                .enumerate()
                .map(|(k, p)| format!("model {k} needs {}", p.requirement()))
                .collect();
            out.push(format!(
                "the stream fits none of the {} models ({}); model {} scores, as the diagnosis above says",
                self.pipelines.len(),
                needs.join("; "),
                self.chosen
            ));
        }
        out
    }

    /// The first pipeline the stream fits, `Some(None)` if it fits none, `None` while a
    /// pipeline before the first that fits cannot be told yet.
    fn best(&self) -> Option<Option<usize>> {
        for (i, p) in self.pipelines.iter().enumerate() {
            match p.stream_fits() {
                Some(true) => return Some(Some(i)),
                Some(false) => {}
                None => return None,
            }
        }
        Some(None)
    }

    /// Make the first choice once the rates tell it: at the end of a datagram or stream read
    /// that brought an ATTITUDE (`attitude_before`: pipeline 0's ATTITUDE count before it), so
    /// that it falls on the same ATTITUDE however the frames of an instant are grouped.
    fn decide_first(&mut self, attitude_before: u64) {
        if self.decided || self.pipelines[0].assembler.health.count[0] == attitude_before {
            return;
        }
        if let Some(best) = self.best() {
            self.decided = true;
            self.chosen = best.unwrap_or(0);
            self.first = Some(self.chosen);
            self.first_chosen = self.chosen;
        }
    }

    /// Report the first choice once it is made, and choose again from the rates measured so
    /// far. After the first choice a better fit is taken once it has stayed the best for
    /// [`CHOICE_MIN_INTERVALS`] more ATTITUDE messages, so a rate at a model's limit does not
    /// change models at every message, and a stream that fits none keeps the choice.
    pub fn update(&mut self) -> Option<ChoiceChange> {
        if let Some(k) = self.first.take() {
            return Some(ChoiceChange::First(k));
        }
        if !self.decided {
            return None;
        }
        let best = self.best().flatten();
        let Some(best) = best.filter(|&b| b != self.chosen) else {
            self.candidate = None;
            return None;
        };
        let seen = self.pipelines[0].assembler.health.count[0];
        match self.candidate {
            Some((c, since)) if c == best => {
                if seen.saturating_sub(since) < CHOICE_MIN_INTERVALS as u64 {
                    return None;
                }
            }
            _ => {
                self.candidate = Some((best, seen));
                return None;
            }
        }
        self.candidate = None;
        self.chosen = best;
        self.switches += 1;
        Some(ChoiceChange::Switch(best))
    }
}

impl FrameSink for Choice {
    fn datagram(
        &mut self,
        d: &[u8],
        mut on_frame: impl FnMut(&[u8]),
        mut emit: impl FnMut(f64, &Sample, Continuity),
    ) {
        let (chosen, decided) = (self.chosen, self.decided);
        let attitude_before = self.pipelines[0].assembler.health.count[0];
        // A native frame is a whole sample with no HEARTBEAT or message rates to tell by:
        // the first model that takes its samples is chosen at once (this one is dropped, as
        // the samples before a choice are).
        if !self.decided
            && d.starts_with(&NATIVE_MAGIC)
            && let Some((_, s)) = decode_native(d, &mut Counters::default())
        {
            let commands = has_commands(&s);
            self.chosen = self
                .pipelines
                .iter()
                .position(|p| commands || !p.require_commands)
                .unwrap_or(0);
            self.decided = true;
            self.first = Some(self.chosen);
            self.first_chosen = self.chosen;
        }
        for (i, p) in self.pipelines.iter_mut().enumerate() {
            let held = &mut self.held[i];
            let pass = |t: f64, s: &Sample, c: Continuity| {
                if !decided {
                    *held += 1;
                } else if i == chosen {
                    emit(t, s, c)
                }
            };
            if i == 0 {
                p.datagram(d, &mut on_frame, pass);
            } else {
                p.datagram(d, |_| {}, pass);
            }
        }
        self.decide_first(attitude_before);
    }

    fn stream(
        &mut self,
        d: &[u8],
        mut on_frame: impl FnMut(&[u8]),
        mut emit: impl FnMut(f64, &Sample, Continuity),
    ) -> usize {
        let (chosen, decided) = (self.chosen, self.decided);
        let attitude_before = self.pipelines[0].assembler.health.count[0];
        let mut used = 0;
        for (i, p) in self.pipelines.iter_mut().enumerate() {
            let held = &mut self.held[i];
            let pass = |t: f64, s: &Sample, c: Continuity| {
                if !decided {
                    *held += 1;
                } else if i == chosen {
                    emit(t, s, c)
                }
            };
            // The same bytes split the same way in every pipeline.
            if i == 0 {
                used = p.stream(d, &mut on_frame, pass);
            } else {
                p.stream(d, |_| {}, pass);
            }
        }
        self.decide_first(attitude_before);
        used
    }
}

/// The most grid periods the resampler may interpolate across between ATTITUDE messages
/// before the diagnosis calls the stream too slow for the model (a 200 Hz model needs
/// ATTITUDE at 50 Hz, what a companion computer's serial link gets).
pub const MAX_INTERPOLATED_PERIODS: f64 = 4.0;

/// The most grid periods ATTITUDE may come apart for a model that reads the autopilot's
/// commands, whatever `ingest.max_interpolated_periods` says: interpolated across more, the
/// commands' steps look like damage (a 50 Hz such model on a 10 Hz stream raised 282 false
/// alarms in 600 flights, docs/validation.md); such a stream needs a model of its own rate.
pub const COMMANDS_MAX_INTERPOLATED_PERIODS: f64 = 2.0;

/// The longest the resampler may interpolate across for a model that reads the commands,
/// s, whatever its grid: the 10 Hz flight model on a 5 Hz stream (2 of its grid periods) raised
/// 3 false alarms in 600 flights, and none at 10 Hz in 2400 (docs/validation.md).
pub const COMMANDS_MAX_INTERPOLATED_S: f64 = 0.1;

/// The most grid periods ATTITUDE may come apart for a model that reads the commands on a
/// grid of `grid_hz`: [`COMMANDS_MAX_INTERPOLATED_PERIODS`], and no longer than
/// [`COMMANDS_MAX_INTERPOLATED_S`] (2 periods at 50 Hz, 1 at 10 Hz), but never under one grid
/// period (a grid slower than 10 Hz takes one of its own periods).
pub fn commands_max_interpolated_periods(grid_hz: f64) -> f64 {
    COMMANDS_MAX_INTERPOLATED_PERIODS.min((COMMANDS_MAX_INTERPOLATED_S * grid_hz).max(1.0))
}

/// How far ATTITUDE's median interval may stretch beyond `ingest.max_interpolated_periods`
/// grid periods before the stream is refused: an autopilot asked for 50 Hz whose scheduler
/// falls behind, or that slows its streams on a busy link, sends 40-50 Hz.
pub const RATE_TOLERANCE: f64 = 1.25;

/// How to get message group `g` (see [`GROUPS`]) at `hz` from each autopilot.
fn rate_hint(g: usize, hz: f64) -> String {
    let (msg, ardupilot) = match g {
        0 => ("ATTITUDE", "SRn_EXTRA1"),
        1 => ("GLOBAL_POSITION_INT", "SRn_POSITION"),
        2 => ("VFR_HUD", "SRn_EXTRA2"),
        SERVO_GROUP => ("SERVO_OUTPUT_RAW_0", "SRn_RC_CHAN"),
        _ => ("AOA_SSA", "SRn_EXTRA1"),
    };
    let px4 = if g == 3 {
        "PX4 does not send it (ingest.air_data = \"auto\" derives the air data)".to_string()
    } else {
        format!("PX4 with `mavlink stream -d DEVICE -s {msg} -r {hz:.0}`")
    };
    format!(
        "ArduPilot sets its rate with {ardupilot} (n: the MAVLink port), {px4}; ingest.request_message_rate_hz = {hz:.0} asks the autopilot for it"
    )
}

/// Put one whole sample through the resampler, counting grid samples and stream breaks.
fn resample(
    rs: &mut Resampler,
    counters: &mut Counters,
    t: f64,
    s: &Sample,
    emit: &mut impl FnMut(f64, &Sample, Continuity),
) {
    let mut made = 0;
    let c = rs.push(t, s, |gt, gs, c| {
        made += 1;
        emit(gt, gs, c)
    });
    counters.samples += made;
    match c {
        Continuity::Dropped => counters.out_of_order += 1,
        Continuity::Gap => counters.gaps += 1,
        Continuity::TimeJump => counters.time_jumps += 1,
        Continuity::Continuous | Continuity::Unusable => {}
    }
}

/// Encode one sample as a native replay frame.
pub fn encode_native(t_s: f64, s: &Sample) -> [u8; NATIVE_LEN] {
    let mut out = [0u8; NATIVE_LEN];
    out[..2].copy_from_slice(&NATIVE_MAGIC);
    out[2] = NATIVE_VERSION;
    out[4..12].copy_from_slice(&t_s.to_le_bytes());
    for (k, v) in s.iter().enumerate() {
        out[12 + 8 * k..20 + 8 * k].copy_from_slice(&v.to_le_bytes());
    }
    out
}

/// The latest telemetry time a native frame may carry, s (about 31 years; MAVLink's
/// `time_boot_ms` ends at 49.7 days).
pub const MAX_TELEMETRY_T_S: f64 = 1e9;

/// Decode a native replay frame, counting what is wrong with a bad one.
pub fn decode_native(buf: &[u8], counters: &mut Counters) -> Option<(f64, Sample)> {
    counters.datagrams += 1;
    let channels = match (buf.len(), buf.get(2)) {
        (NATIVE_LEN, Some(&NATIVE_VERSION)) => N_CHANNELS,
        (NATIVE_V1_LEN, Some(1)) => N_KINEMATIC,
        _ => {
            counters.bad_native += 1;
            return None;
        }
    };
    if buf[..2] != NATIVE_MAGIC {
        counters.bad_native += 1;
        return None;
    }
    let f = |at: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&buf[at..at + 8]);
        f64::from_le_bytes(b)
    };
    let t = f(4);
    let mut s = [f64::NAN; N_CHANNELS];
    for (k, v) in s[..channels].iter_mut().enumerate() {
        *v = f(12 + 8 * k);
    }
    // Commands may be NaN (not known); a command that is infinite is not a command.
    if !t.is_finite() || !kinematic_finite(&s) || s.iter().any(|v| v.is_infinite()) {
        counters.non_finite += 1;
        return None;
    }
    // Telemetry time is seconds since the autopilot's boot or the replay's start: a negative
    // or absurd one (past MAX_TELEMETRY_T_S) is a bad frame, not a flight.
    if !(0.0..MAX_TELEMETRY_T_S).contains(&t) {
        counters.bad_native += 1;
        return None;
    }
    Some((t, s))
}

/// Where angle of attack and sideslip come from (`ingest.air_data`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AirDataMode {
    /// AOA_SSA only: a stream without it makes no sample.
    AoaSsa,
    /// Derived from ground velocity, attitude and wind ([`air_data_of`]); AOA_SSA is ignored.
    Derived,
    /// AOA_SSA if one arrives within `ingest.stale_s` of the stream's first ATTITUDE, derived
    /// otherwise; the choice holds until the stream restarts.
    #[default]
    Auto,
}

impl AirDataMode {
    /// The configuration value.
    pub const fn name(self) -> &'static str {
        match self {
            AirDataMode::AoaSsa => "aoa_ssa",
            AirDataMode::Derived => "derived",
            AirDataMode::Auto => "auto",
        }
    }
}

/// Where a stream's angle of attack and sideslip came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AirDataSource {
    /// The autopilot's AOA_SSA.
    AoaSsa,
    /// Derived from ground velocity, attitude and the autopilot's wind estimate.
    Derived,
}

impl AirDataSource {
    /// As in the reports.
    pub const fn name(self) -> &'static str {
        match self {
            AirDataSource::AoaSsa => "aoa_ssa",
            AirDataSource::Derived => "derived",
        }
    }
}

/// Where a stream's air data came from, for the reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct AirDataUse {
    /// AOA_SSA or derived; none until the stream's first ATTITUDE decided it.
    pub source: Option<AirDataSource>,
    /// The message the derived air data's wind came from (`WIND`, `WIND_COV`); none: still
    /// air was assumed (or AOA_SSA was used).
    pub wind: Option<&'static str>,
}

/// Joins MAVLink updates into whole samples, one per ATTITUDE message.
#[derive(Debug, Clone)]
pub struct Assembler {
    /// The latest value of every channel (what the next sample is made of).
    pub latest: Sample,
    /// A message group older than this (telemetry time) makes the sample stale.
    pub stale_s: f64,
    /// Where alpha and sideslip are to come from.
    pub air_data: AirDataMode,
    /// Which autopilot output carries each command, and how its pulse width maps onto it
    /// (`ingest.commands`; ArduPlane's defaults unless set).
    pub commands: [ServoOutput; N_COMMANDS],
    /// Telemetry time at which each input (position, airspeed, AOA_SSA, ground velocity, wind,
    /// SERVO_OUTPUT_RAW) last arrived.
    heard: [Option<f64>; 6],
    last_t: Option<f64>,
    /// Inputs heard since the last ATTITUDE: at the first ATTITUDE of a stream (or after time
    /// went back) they are as new as it is.
    since_attitude: [bool; 6],
    /// Telemetry time of the stream's first ATTITUDE (since the last restart).
    first_t: Option<f64>,
    /// The air data source in use (decided once per stream under [`AirDataMode::Auto`]).
    source: Option<AirDataSource>,
    /// The latest ground velocity, NED, m/s.
    v_ned_mps: Option<[f64; 3]>,
    /// The latest wind estimate, NED, m/s, and whether it came from WIND_COV.
    wind: Option<([f64; 3], bool)>,
    /// Whether the last derived sample had a wind estimate younger than [`WIND_STALE_S`].
    wind_in_use: bool,
    /// WIND and WIND_COV messages accepted.
    pub wind_messages: u64,
    /// Telemetry time of the last ATTITUDE. ATTITUDE is preferred: ATTITUDE_QUATERNION (PX4
    /// sends both) completes samples only while no ATTITUDE has come within `stale_s`, so that
    /// an autopilot sending both does not complete every sample twice.
    last_attitude_t: Option<f64>,
    /// ATTITUDE_QUATERNION messages ignored because ATTITUDE was arriving.
    pub other_attitude: u64,
    /// Samples not made because a group was stale or never heard.
    pub stale: u64,
    /// ATTITUDE messages of a stream's first `stale_s` that made no sample because a message
    /// group had not arrived yet, or [`AirDataMode::Auto`] was still waiting for an AOA_SSA:
    /// the stream is starting, not unusable.
    pub starting: u64,
    /// What arrived, per message group, for [`Pipeline::diagnosis`].
    pub health: Health,
    /// Whether the autopilot's latest HEARTBEAT said it flies the aircraft
    /// ([`flown_by_autopilot`]); none before its first.
    pub stabilized: Option<bool>,
    /// The vehicle type (MAV_TYPE) of the latest HEARTBEAT, when it is not an aircraft on wings
    /// ([`winged`]).
    pub wingless: Option<u8>,
    /// The ArduPlane Q mode of the latest HEARTBEAT, when it hovers ([`hover_mode`]).
    pub hover_mode: Option<u8>,
    /// The latest EXTENDED_SYS_STATE's VTOL state: hovering or in a transition (`true`), on
    /// the wings (`false`); none before its first, or from a vehicle that says it is no VTOL.
    pub vtol_hover: Option<bool>,
    /// HEARTBEATs accepted from the autopilot.
    pub heartbeats: u64,
}

/// The component id of an autopilot (MAV_COMP_ID_AUTOPILOT1): the HEARTBEAT that carries the
/// flight mode.
pub const AUTOPILOT_COMPONENT: u8 = 1;

/// How long into a stream (telemetry time since its first ATTITUDE) a choice that needs the
/// autopilot's flight mode waits for its HEARTBEAT, s: ArduPilot and PX4 send it at 1 Hz. A
/// stream without one is taken to be flown by the autopilot.
pub const HEARTBEAT_WAIT_S: f64 = 2.0;

/// Message groups in the order [`Health`] counts them.
pub const GROUPS: [(&str, &str); N_GROUPS] = [
    ("ATTITUDE", "roll, pitch, yaw, p, q, r"),
    (
        "GLOBAL_POSITION_INT",
        "latitude, longitude, altitude, flight-path angle",
    ),
    ("VFR_HUD", "equivalent airspeed"),
    ("AOA_SSA", "angle of attack, sideslip"),
    (
        "SERVO_OUTPUT_RAW",
        "the aileron, elevator, rudder and throttle commands",
    ),
];

/// Number of message groups.
pub const N_GROUPS: usize = 5;

/// The group of SERVO_OUTPUT_RAW in [`GROUPS`]: needed only by a model that reads the
/// commands.
const SERVO_GROUP: usize = 4;

/// Intervals kept per message group for [`Health::interval_s`].
const INTERVALS: usize = 64;

/// Per message group (see [`GROUPS`]): how many arrived and their recent spacing in telemetry
/// time, so a stream the model cannot use says which message is missing or too slow.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Health {
    /// Messages of each group accepted.
    pub count: [u64; N_GROUPS],
    /// Telemetry time (of the newest ATTITUDE) when each group last arrived, s; none until an
    /// ATTITUDE has given the time.
    pub last_t_s: [Option<f64>; N_GROUPS],
    #[serde(skip)]
    intervals: [[f64; INTERVALS]; N_GROUPS],
    #[serde(skip)]
    n_intervals: [usize; N_GROUPS],
}

impl Default for Health {
    fn default() -> Self {
        Health {
            count: [0; N_GROUPS],
            last_t_s: [None; N_GROUPS],
            intervals: [[0.0; INTERVALS]; N_GROUPS],
            n_intervals: [0; N_GROUPS],
        }
    }
}

impl Health {
    fn heard(&mut self, g: usize, t: Option<f64>) {
        self.count[g] += 1;
        let Some(t) = t else { return };
        if let Some(l) = self.last_t_s[g]
            && t > l
        {
            self.intervals[g][self.n_intervals[g] % INTERVALS] = t - l;
            self.n_intervals[g] += 1;
        }
        self.last_t_s[g] = Some(t);
    }

    /// Median of the last 64 intervals between messages of group `g` in telemetry time (so
    /// one long pause does not skew it), once at least one was measured. For the other groups
    /// the times are those of the newest ATTITUDE, so their intervals come in its steps.
    pub fn interval_s(&self, g: usize) -> Option<f64> {
        let n = self.n_intervals[g].min(INTERVALS);
        if n == 0 {
            return None;
        }
        let mut v = self.intervals[g];
        let v = &mut v[..n];
        v.sort_by(f64::total_cmp);
        Some(v[n / 2])
    }
}

impl Assembler {
    /// An assembler that needs every group within `stale_s`, with air data from AOA_SSA or
    /// derived as [`AirDataMode::Auto`] decides.
    pub fn new(stale_s: f64) -> Assembler {
        Assembler {
            stale_s,
            air_data: AirDataMode::Auto,
            latest: crate::telemetry::sample_of([0.0; N_KINEMATIC]),
            commands: ServoOutput::ARDUPLANE,
            heard: [None; 6],
            last_t: None,
            since_attitude: [false; 6],
            first_t: None,
            source: None,
            stabilized: None,
            wingless: None,
            hover_mode: None,
            vtol_hover: None,
            heartbeats: 0,
            v_ned_mps: None,
            wind: None,
            wind_in_use: false,
            wind_messages: 0,
            last_attitude_t: None,
            other_attitude: 0,
            stale: 0,
            starting: 0,
            health: Health::default(),
        }
    }

    /// Where alpha and sideslip come from in this stream, once decided.
    pub fn air_data_source(&self) -> Option<AirDataSource> {
        self.source
    }

    /// The message the wind estimate comes from (`WIND`, `WIND_COV`), if one is in use.
    pub fn wind_source(&self) -> Option<&'static str> {
        self.wind
            .filter(|_| self.wind_in_use)
            .map(|(_, cov)| if cov { "WIND_COV" } else { "WIND" })
    }

    /// Where this stream's air data come from.
    pub fn air_data_use(&self) -> AirDataUse {
        AirDataUse {
            source: self.source,
            wind: match self.source {
                Some(AirDataSource::Derived) => self.wind_source(),
                _ => None,
            },
        }
    }

    /// Whether the autopilot's latest word is that the vehicle hovers on its lift motors or is
    /// in a VTOL transition: an ArduPlane Q mode ([`hover_mode`]) or EXTENDED_SYS_STATE.
    pub fn hovering(&self) -> bool {
        self.hover_mode.is_some() || self.vtol_hover == Some(true)
    }

    /// What says the vehicle hovers, for the diagnosis.
    fn hover_cause(&self) -> String {
        match (self.hover_mode, self.vtol_hover) {
            (Some(m), _) => format!("ArduPlane Q mode {m}"),
            _ => "EXTENDED_SYS_STATE: VTOL state MC or a transition".into(),
        }
    }

    /// Whether telemetry time `t` is within the stream's first `stale_s` (since its first
    /// ATTITUDE or restart), when a message group may not have arrived yet.
    pub fn is_starting(&self, t: f64) -> bool {
        self.first_t.is_some_and(|f| t - f < self.stale_s - 1e-9)
    }

    fn heard_now(&mut self, i: usize) {
        self.heard[i] = Some(self.last_t.unwrap_or(0.0));
        self.since_attitude[i] = true;
    }

    /// Apply one update; returns a whole sample when an ATTITUDE completes one.
    pub fn push(&mut self, u: Update) -> Option<(f64, Sample)> {
        match u {
            Update::Position {
                lat_lon_deg,
                altitude_ft,
                gamma_deg,
                v_ned_mps,
            } => {
                self.latest[Channel::Latitude.index()] = lat_lon_deg[0];
                self.latest[Channel::Longitude.index()] = lat_lon_deg[1];
                self.latest[Channel::Altitude.index()] = altitude_ft;
                self.latest[Channel::Gamma.index()] = gamma_deg;
                self.v_ned_mps = Some(v_ned_mps);
                self.heard_now(0);
                self.heard_now(3);
                self.health.heard(1, self.last_t);
                None
            }
            Update::Velocity { v_ned_mps } => {
                self.v_ned_mps = Some(v_ned_mps);
                self.heard_now(3);
                None
            }
            Update::Wind {
                ned_mps,
                covariance_message,
            } => {
                self.wind = Some((ned_mps, covariance_message));
                self.wind_messages += 1;
                self.heard_now(4);
                None
            }
            Update::Airspeed { eas_kt } => {
                self.latest[Channel::Eas.index()] = eas_kt;
                self.heard_now(1);
                self.health.heard(2, self.last_t);
                None
            }
            Update::AirData {
                alpha_deg,
                beta_deg,
            } => {
                if self.source != Some(AirDataSource::Derived) {
                    self.latest[Channel::Alpha.index()] = alpha_deg;
                    self.latest[Channel::Beta.index()] = beta_deg;
                }
                self.heard_now(2);
                self.health.heard(3, self.last_t);
                None
            }
            Update::Mode {
                stabilized,
                wingless,
                hover_mode,
            } => {
                self.stabilized = Some(stabilized);
                self.wingless = wingless;
                self.hover_mode = hover_mode;
                self.heartbeats += 1;
                None
            }
            Update::Vtol { hover } => {
                self.vtol_hover = hover;
                None
            }
            Update::Servo {
                first_output,
                pwm_us,
            } => {
                let mut any = false;
                for (k, o) in self.commands.iter().enumerate() {
                    if let Some(i) = o.output.checked_sub(first_output)
                        && let Some(&pwm) = pwm_us.get(usize::from(i))
                    {
                        self.latest[N_KINEMATIC + k] = o.percent(pwm);
                        any = true;
                    }
                }
                if any {
                    self.heard_now(5);
                    self.health.heard(SERVO_GROUP, self.last_t);
                }
                None
            }
            Update::Attitude {
                t_s,
                angles_deg,
                rates_dps,
                quaternion,
            } => {
                if quaternion {
                    if self
                        .last_attitude_t
                        .is_some_and(|l| (t_s - l).abs() <= self.stale_s + 1e-9)
                    {
                        self.other_attitude += 1;
                        return None;
                    }
                } else {
                    self.last_attitude_t = Some(t_s);
                }
                self.latest[Channel::Roll.index()] = angles_deg[0];
                self.latest[Channel::Pitch.index()] = angles_deg[1];
                self.latest[Channel::Yaw.index()] = angles_deg[2];
                self.latest[Channel::P.index()] = rates_dps[0];
                self.latest[Channel::Q.index()] = rates_dps[1];
                self.latest[Channel::R.index()] = rates_dps[2];
                if self.last_t.is_none_or(|l| t_s < l - self.stale_s) {
                    // The first ATTITUDE, or time went back by more than the staleness limit (a
                    // reboot or a new replay; a smaller step back is a reordered datagram, which
                    // the resampler drops): the groups heard since the last ATTITUDE belong to
                    // this one, the rest are forgotten, and the air data source is chosen anew.
                    for (h, &new) in self.heard.iter_mut().zip(&self.since_attitude) {
                        *h = new.then_some(t_s);
                    }
                    self.first_t = Some(t_s);
                    self.source = None;
                }
                self.since_attitude = [false; 6];
                self.last_t = Some(t_s);
                self.health.heard(0, Some(t_s));
                self.source = match self.air_data {
                    AirDataMode::AoaSsa => Some(AirDataSource::AoaSsa),
                    AirDataMode::Derived => Some(AirDataSource::Derived),
                    AirDataMode::Auto => self.source.or_else(|| {
                        if self.heard[2].is_some() {
                            Some(AirDataSource::AoaSsa)
                        } else if t_s - self.first_t.unwrap_or(t_s) >= self.stale_s - 1e-9 {
                            Some(AirDataSource::Derived)
                        } else {
                            None
                        }
                    }),
                };
                let fresh =
                    |i: usize| self.heard[i].is_some_and(|h| t_s - h <= self.stale_s + 1e-9);
                let base = fresh(0) && fresh(1);
                let fresh_commands = fresh(5);
                let starting = t_s - self.first_t.unwrap_or(t_s) < self.stale_s - 1e-9;
                let fresh = match self.source {
                    Some(AirDataSource::AoaSsa) => base && fresh(2),
                    Some(AirDataSource::Derived) => {
                        // A wind estimate older than WIND_STALE_S (or from before a restart)
                        // is not used: still air, which the diagnosis says.
                        self.wind_in_use = self.wind.is_some()
                            && self.heard[4].is_some_and(|h| t_s - h <= WIND_STALE_S);
                        let wind = match self.wind {
                            Some((w, _)) if self.wind_in_use => w,
                            _ => [0.0; 3],
                        };
                        if let Some(v) = self.v_ned_mps {
                            // Below MIN_AIR_DATA_SPEED_MPS (on the ground) the angles are 0, as
                            // ArduPilot's own AOA_SSA gives them.
                            let [a, b] = air_data_of(
                                angles_deg,
                                [v[0] - wind[0], v[1] - wind[1], v[2] - wind[2]],
                            )
                            .unwrap_or([0.0; 2]);
                            self.latest[Channel::Alpha.index()] = a;
                            self.latest[Channel::Beta.index()] = b;
                        }
                        base && fresh(3)
                    }
                    None => false,
                };
                if !fresh && starting {
                    self.starting += 1;
                    return None;
                }
                if fresh {
                    // Commands older than stale_s are not known (a model that reads them
                    // refuses the sample; see Pipeline::require_commands).
                    let mut s = self.latest;
                    if !fresh_commands {
                        s[N_KINEMATIC..].fill(f64::NAN);
                    }
                    Some((t_s, s))
                } else {
                    self.stale += 1;
                    None
                }
            }
        }
    }
}

/// What the resampler made of one input sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Continuity {
    /// The sample continues the stream.
    Continuous,
    /// More than the allowed gap since the last sample: the grid restarts here.
    Gap,
    /// Time went backwards by more than the allowed gap (a new flight or a replay restart):
    /// the grid restarts here. A smaller step back is `Dropped`.
    TimeJump,
    /// Older than or as old as the last sample: dropped.
    Dropped,
    /// Not a grid sample: an ATTITUDE arrived at this telemetry time but no sample could be
    /// made (a message group stale or never heard; the values are the latest known, not to be
    /// scored). Telemetry is arriving but is unusable: the scorer reports DEGRADED, not
    /// WARMING_UP, and [`Pipeline::diagnosis`] says why.
    Unusable,
}

/// Puts irregular samples onto the model's uniform grid by linear interpolation between
/// consecutive inputs (angles interpolated the short way round).
#[derive(Debug, Clone)]
pub struct Resampler {
    period_s: f64,
    max_gap_s: f64,
    prev: Option<(f64, Sample)>,
    /// Index of the next grid point: its time is `next_k x period_s`, multiplied rather than
    /// summed so that hours of grid points stay on whole multiples of the period.
    next_k: i64,
    /// A restart not yet passed on with a grid sample.
    pending_break: Option<Continuity>,
}

fn lerp_sample(a: &Sample, b: &Sample, f: f64) -> Sample {
    let mut out = [0.0; N_CHANNELS];
    for c in 0..N_CHANNELS {
        let d = if c == Channel::Yaw.index() || c == Channel::Roll.index() {
            (b[c] - a[c] + 180.0).rem_euclid(360.0) - 180.0
        } else {
            b[c] - a[c]
        };
        out[c] = a[c] + f * d;
    }
    out[Channel::Yaw.index()] = out[Channel::Yaw.index()].rem_euclid(360.0);
    let r = &mut out[Channel::Roll.index()];
    *r = (*r + 180.0).rem_euclid(360.0) - 180.0;
    out
}

impl Resampler {
    /// A resampler onto a grid of `rate_hz` that restarts after gaps longer than `max_gap_s`.
    pub fn new(rate_hz: f64, max_gap_s: f64) -> Resampler {
        Resampler {
            period_s: 1.0 / rate_hz,
            max_gap_s,
            prev: None,
            next_k: 0,
            pending_break: None,
        }
    }

    /// Feed one sample; grid samples (time, values, continuity) go to `emit`, oldest first. The
    /// first grid sample after a gap or a time jump carries it, so a consumer resets its
    /// history before taking that sample.
    pub fn push(
        &mut self,
        t: f64,
        s: &Sample,
        mut emit: impl FnMut(f64, &Sample, Continuity),
    ) -> Continuity {
        let Some((pt, ps)) = self.prev else {
            self.start(t, s, Continuity::Continuous, &mut emit);
            return Continuity::Continuous;
        };
        // Back by more than the allowed gap: a new flight or a replay restart. A smaller step
        // back is a reordered or repeated datagram and is dropped below.
        if t < pt - self.max_gap_s.max(self.period_s) {
            self.start(t, s, Continuity::TimeJump, &mut emit);
            return Continuity::TimeJump;
        }
        if t <= pt {
            return Continuity::Dropped;
        }
        if t - pt > self.max_gap_s {
            self.start(t, s, Continuity::Gap, &mut emit);
            return Continuity::Gap;
        }
        // At most max_gap_s / period_s + 1 points: t - pt is at most max_gap_s here.
        loop {
            let g = self.grid_t(self.next_k);
            if g > t + 1e-9 {
                break;
            }
            let f = ((g - pt) / (t - pt)).clamp(0.0, 1.0);
            let c = self.pending_break.take().unwrap_or(Continuity::Continuous);
            emit(g, &lerp_sample(&ps, s, f), c);
            self.next_k = self.next_k.saturating_add(1);
        }
        self.prev = Some((t, *s));
        Continuity::Continuous
    }

    /// Time of grid point `k`.
    fn grid_t(&self, k: i64) -> f64 {
        k as f64 * self.period_s
    }

    /// Restart the grid at `t`; the first grid sample after it carries `why`.
    fn start(
        &mut self,
        t: f64,
        s: &Sample,
        why: Continuity,
        emit: &mut impl FnMut(f64, &Sample, Continuity),
    ) {
        // Grid points at whole multiples of the period, so every flight's grid is the same.
        // (The cast saturates; telemetry times are bounded well inside i64 at any rate.)
        self.next_k = (t / self.period_s).ceil() as i64;
        if (self.grid_t(self.next_k.saturating_sub(1)) - t).abs() < 1e-9 {
            self.next_k -= 1;
        }
        self.prev = Some((t, *s));
        self.pending_break = (why != Continuity::Continuous).then_some(why);
        let first = self.grid_t(self.next_k);
        if (first - t).abs() < 1e-9 {
            emit(
                first,
                s,
                self.pending_break.take().unwrap_or(Continuity::Continuous),
            );
            self.next_k = self.next_k.saturating_add(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, VFR_HUD_DATA};

    fn frame(version: MavlinkVersion, sysid: u8, msg: &MavMessage) -> Vec<u8> {
        let mut buf = Vec::new();
        let h = MavHeader {
            system_id: sysid as u32,
            component_id: 1,
            sequence: 7,
        };
        mavlink::write_versioned_msg(&mut buf, version, h, msg).unwrap();
        buf
    }

    fn attitude(ms: u32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: ms,
            roll: std::f32::consts::FRAC_PI_4,
            pitch: 0.05,
            yaw: -0.5,
            rollspeed: 0.01,
            pitchspeed: 0.1,
            yawspeed: 0.2,
        })
    }

    #[test]
    fn decodes_v1_and_v2_frames_several_per_datagram() {
        let mut d = frame(MavlinkVersion::V2, 1, &attitude(1000));
        d.extend(frame(MavlinkVersion::V1, 1, &attitude(1010)));
        let mut c = Counters::default();
        let mut got = Vec::new();
        decode_mavlink(&d, 1, &mut c, |_, m| {
            got.push(update_of(&m, &mut Counters::default()))
        });
        assert_eq!(c.frames, 2);
        assert_eq!(got.len(), 2);
        match got[0] {
            Some(Update::Attitude {
                t_s, angles_deg, ..
            }) => {
                assert!((t_s - 1.0).abs() < 1e-12);
                assert!((angles_deg[0] - 45.0).abs() < 1e-3);
                assert!((angles_deg[2] - (360.0 - 28.6479)).abs() < 1e-3);
            }
            ref u => panic!("{u:?}"),
        }
    }

    #[test]
    fn garbage_truncation_bad_crc_and_wrong_system_are_counted() {
        let good = frame(MavlinkVersion::V2, 1, &attitude(1000));
        let mut c = Counters::default();
        let mut n = 0;
        decode_mavlink(b"hello world", 1, &mut c, |_, _| n += 1);
        assert_eq!(c.garbage_bytes, 11);
        decode_mavlink(&good[..good.len() - 3], 1, &mut c, |_, _| n += 1);
        assert_eq!(c.truncated, 1);
        let mut bad = good.clone();
        bad[12] ^= 0xff;
        decode_mavlink(&bad, 1, &mut c, |_, _| n += 1);
        assert_eq!(c.bad_crc, 1);
        decode_mavlink(&good, 2, &mut c, |_, _| n += 1);
        assert_eq!(c.wrong_system, 1);
        assert_eq!(n, 0);
        decode_mavlink(&good, 1, &mut c, |_, _| n += 1);
        assert_eq!(n, 1);
        assert_eq!(c.datagrams, 5);
    }

    #[test]
    fn non_finite_fields_are_refused() {
        let mut c = Counters::default();
        let m = MavMessage::VFR_HUD(VFR_HUD_DATA {
            airspeed: f32::NAN,
            ..VFR_HUD_DATA::DEFAULT
        });
        assert_eq!(update_of(&m, &mut c), None);
        assert_eq!(c.non_finite, 1);
    }

    #[test]
    fn native_frames_round_trip_and_bad_ones_are_counted() {
        let s: Sample = std::array::from_fn(|k| k as f64 * 1.5 - 3.0);
        let f = encode_native(12.345, &s);
        let mut c = Counters::default();
        assert_eq!(decode_native(&f, &mut c), Some((12.345, s)));
        assert_eq!(decode_native(&f[..50], &mut c), None);
        let mut v = f;
        v[2] = 9;
        assert_eq!(decode_native(&v, &mut c), None);
        assert_eq!(c.bad_native, 2);
        let mut n = f;
        n[20..28].copy_from_slice(&f64::INFINITY.to_le_bytes());
        assert_eq!(decode_native(&n, &mut c), None);
        assert_eq!(c.non_finite, 1);
        // A time no flight has: before the start, or past MAX_TELEMETRY_T_S.
        for t in [-0.001, MAX_TELEMETRY_T_S, 1e300] {
            assert_eq!(decode_native(&encode_native(t, &s), &mut c), None, "{t}");
        }
        assert_eq!(c.bad_native, 5);
        assert!(decode_native(&encode_native(4.0e6, &s), &mut c).is_some());
    }

    /// Grid points are whole multiples of the period however long the stream runs: an hour at
    /// 200 Hz from a time_boot_ms of 45 days (where a running sum of 0.005 s steps drifts
    /// 80 us, 0.016 periods, off the grid), fed by uneven 50 Hz samples.
    #[test]
    fn the_grid_stays_on_whole_multiples_of_the_period_over_long_uptimes() {
        let mut r = Resampler::new(200.0, 0.25);
        let t0 = 45.0 * 86400.0;
        let s = [0.0; N_CHANNELS];
        let (mut n, mut worst) = (0u64, 0.0f64);
        for i in 0..(3600 * 50) {
            let jitter = [0.0, 0.003, -0.002, 0.001][i % 4];
            let t = t0 + i as f64 * 0.02 + jitter;
            r.push(t, &s, |g, _, c| {
                assert_eq!(c, Continuity::Continuous);
                worst = worst.max((g * 200.0 - (g * 200.0).round()).abs());
                n += 1;
            });
        }
        assert!(n > 3600 * 200 - 10, "{n}");
        assert!(worst < 1e-6, "grid points {worst} periods off the grid");
    }

    #[test]
    fn assembler_needs_every_group_fresh() {
        let mut a = Assembler::new(0.5);
        let att = |t: f64| Update::Attitude {
            t_s: t,
            angles_deg: [45.0, 3.0, 90.0],
            rates_dps: [0.0; 3],
            quaternion: false,
        };
        assert!(a.push(att(1.0)).is_none());
        a.push(Update::Position {
            lat_lon_deg: [37.0, -75.0],
            altitude_ft: 800.0,
            gamma_deg: 0.0,
            v_ned_mps: [0.0, 40.0, 0.0],
        });
        a.push(Update::Airspeed { eas_kt: 70.0 });
        a.push(Update::AirData {
            alpha_deg: 5.0,
            beta_deg: 0.0,
        });
        let (t, s) = a.push(att(1.02)).unwrap();
        assert_eq!(t, 1.02);
        assert_eq!(s[Channel::Eas.index()], 70.0);
        // The first ATTITUDE came before the other groups: the stream was starting.
        assert_eq!((a.starting, a.stale), (1, 0));
        // Nothing but attitude for a second: stale.
        assert!(a.push(att(2.0)).is_none());
        assert_eq!((a.starting, a.stale), (1, 1));
    }

    #[test]
    fn attitude_is_preferred_to_attitude_quaternion_and_either_alone_is_used() {
        use crate::replay::{Autopilot, AutopilotEncoder};
        let s = {
            let mut s = [1.0; N_CHANNELS];
            s[Channel::Roll.index()] = 20.0;
            s
        };
        let feed = |p: &mut Pipeline, t0: f64, n: u32, att: bool, quat: bool| {
            let (mut a, mut q) = (
                AutopilotEncoder::new(1),
                AutopilotEncoder::of(1, Autopilot::Px4),
            );
            let mut made = 0;
            for i in 0..n {
                let t = t0 + i as f64 * 0.01;
                let mut b = Vec::new();
                a.encode_some(t, &s, [true, true, true, false], &mut b);
                if att {
                    a.attitude(t, &s, &mut b);
                }
                if quat {
                    q.attitude(t + 0.002, &s, &mut b);
                }
                p.datagram(
                    &b,
                    |_| {},
                    |_, _, c| made += usize::from(c != Continuity::Unusable),
                );
            }
            made
        };
        // Both: ATTITUDE is used, every quaternion ignored (no sample made twice).
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25);
        feed(&mut p, 10.0, 300, true, true);
        assert_eq!(p.assembler.other_attitude, 300);
        assert_eq!(p.assembler.health.count[0], 300);
        assert_eq!(p.counters.out_of_order, 0);
        // ATTITUDE stops: after stale_s the quaternion completes the samples.
        // (3 s at 100 Hz onto a 50 Hz grid, less the half second ATTITUDE was still expected.)
        let made = feed(&mut p, 13.0, 300, false, true);
        assert!(made > 110, "{made}");
        assert!(
            p.assembler.other_attitude < 300 + 60,
            "{}",
            p.assembler.other_attitude
        );
        // The quaternion alone from the start.
        let mut q = Pipeline::new(1, 50.0, 0.5, 0.25);
        assert!(feed(&mut q, 10.0, 300, false, true) > 130);
        assert_eq!(q.assembler.other_attitude, 0);
        assert!((q.assembler.latest[Channel::Roll.index()] - 20.0).abs() < 1e-4);
    }

    #[test]
    fn attitude_slower_than_the_limit_is_refused_and_named() {
        // Every message at 25 Hz onto a 200 Hz grid: 8 periods apart.
        let run = |p: &mut Pipeline| {
            let mut enc = crate::replay::AutopilotEncoder::new(1);
            let mut out = Vec::new();
            for i in 0..100 {
                let mut b = Vec::new();
                enc.encode(10.0 + i as f64 * 0.04, &[1.0; N_CHANNELS], &mut b);
                p.datagram(&b, |_| {}, |_, _, c| out.push(c));
            }
            out
        };
        let mut open = Pipeline::new(1, 200.0, 0.5, 0.25);
        assert!(run(&mut open).iter().all(|c| *c != Continuity::Unusable));
        assert!(open.counters.samples > 700);
        let mut p = Pipeline::new(1, 200.0, 0.5, 0.25).max_interpolated_periods(4.0);
        let c = run(&mut p);
        // The first sample passes (no interval measured yet); every later one is refused.
        assert_eq!(c.iter().filter(|c| **c == Continuity::Unusable).count(), 99);
        assert_eq!(p.too_slow, 99);
        let d = p.diagnosis().join("\n");
        assert!(
            d.contains("ATTITUDE at 25.0 Hz")
                && d.contains("needs it at 50 Hz or more")
                && d.contains("99 samples refused"),
            "{d}"
        );
        // At 50 Hz (4 periods) the stream is used, with a scheduler late by up to 3 ms (19-22 ms
        // intervals), and at 42 Hz (within the 25 % tolerance) too.
        for (step_ms, jitter) in [(20.0, 3.0), (24.0, 0.0)] {
            let mut q = Pipeline::new(1, 200.0, 0.5, 0.25).max_interpolated_periods(4.0);
            let mut enc = crate::replay::AutopilotEncoder::new(1);
            for i in 0..300u32 {
                let late = jitter * f64::from((i * 7919) % 4) / 3.0;
                let t = 10.0 + (f64::from(i) * step_ms + late) * 1e-3;
                let mut b = Vec::new();
                enc.encode(t, &[1.0; N_CHANNELS], &mut b);
                q.datagram(&b, |_| {}, |_, _, _| {});
            }
            assert_eq!(q.too_slow, 0, "{step_ms} ms");
            assert_eq!(q.diagnosis(), Vec::<String>::new());
        }
    }

    /// SERVO_OUTPUT_RAW fills the command channels through the configured outputs; without it
    /// (or older than stale_s) they are not known, which a model that reads them refuses.
    #[test]
    fn servo_outputs_become_the_command_channels_and_a_model_that_needs_them_says_so() {
        use crate::telemetry::{ServoOutput, has_commands};
        // 50 Hz telemetry onto a 50 Hz grid, SERVO_OUTPUT_RAW for the first 2 s of 4.
        let run = |p: &mut Pipeline, servos_until_s: f64| {
            let mut enc = crate::replay::AutopilotEncoder::new(1);
            let mut out = Vec::new();
            for i in 0..200 {
                let t = 10.0 + i as f64 * 0.02;
                let mut b = Vec::new();
                if t < 10.0 + servos_until_s {
                    // Outputs 1-4: aileron +50 %, elevator -25 %, throttle 40 %, rudder +100 %.
                    enc.servo_outputs(t, [1700, 1400, 1420, 1900], &mut b);
                }
                enc.encode(t, &[1.0; N_CHANNELS], &mut b);
                p.datagram(&b, |_| {}, |t, s, c| out.push((t, *s, c)));
            }
            out
        };
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25);
        let got = run(&mut p, 2.0);
        let made: Vec<_> = got.iter().filter(|x| x.2 != Continuity::Unusable).collect();
        assert!(made.len() > 190, "{}", made.len());
        let early = made.iter().find(|x| x.0 > 10.5 && x.0 < 11.0).unwrap().1;
        assert_eq!(early[N_KINEMATIC..], [50.0, -25.0, 100.0, 40.0][..]);
        // After the last SERVO_OUTPUT_RAW plus stale_s the commands are not known.
        let late = made.iter().find(|x| x.0 > 12.6).unwrap().1;
        assert!(!has_commands(&late) && late[..N_KINEMATIC].iter().all(|v| v.is_finite()));
        // A kinematic model's pipeline neither refuses nor diagnoses anything.
        assert_eq!(p.no_commands, 0);
        assert_eq!(p.diagnosis(), Vec::<String>::new());

        // Required: the samples without commands are refused and the diagnosis names why.
        let mut q = Pipeline::new(1, 50.0, 0.5, 0.25).require_commands(true);
        let got = run(&mut q, 2.0);
        let refused = got.iter().filter(|x| x.2 == Continuity::Unusable).count();
        assert!(refused > 60 && refused as u64 == q.no_commands, "{refused}");
        assert!(
            got.iter()
                .filter(|x| x.2 != Continuity::Unusable)
                .all(|x| has_commands(&x.1))
        );
        let d = q.diagnosis().join("\n");
        assert!(
            d.contains("samples refused because SERVO_OUTPUT_RAW had not arrived"),
            "{d}"
        );
        assert!(d.contains("outputs 1, 2, 4, 3"), "{d}");
        let mut never = Pipeline::new(1, 50.0, 0.5, 0.25).require_commands(true);
        run(&mut never, 0.0);
        let d = never.diagnosis().join("\n");
        assert!(
            d.contains("SERVO_OUTPUT_RAW (the aileron, elevator, rudder and throttle commands) never received")
                && d.contains("SRn_RC_CHAN")
                && d.contains("SERVO_OUTPUT_RAW_0 -r 13"),
            "{d}"
        );

        // Another airframe: aileron on output 6 (port 0), reversed, 1000-2000 us; rudder on
        // output 10 (port 1's second field).
        let mut outputs = ServoOutput::ARDUPLANE;
        outputs[0] = ServoOutput {
            output: 6,
            min_us: 1000,
            trim_us: 1500,
            max_us: 2000,
            reversed: true,
        };
        outputs[2].output = 10;
        let mut a = Assembler::new(0.5);
        a.commands = outputs;
        let mut raw = [1500u16; 8];
        raw[5] = 1250;
        a.push(Update::Servo {
            first_output: 1,
            pwm_us: raw,
        });
        let mut bank = [0u16; 8];
        bank[1] = 1300;
        a.push(Update::Servo {
            first_output: 9,
            pwm_us: bank,
        });
        assert_eq!(a.latest[Channel::AileronCommand.index()], 50.0);
        assert_eq!(a.latest[Channel::RudderCommand.index()], -50.0);
        // Port 1 left outputs 1-8 as they were; an output reported 0 is not driven.
        assert_eq!(a.latest[Channel::ElevatorCommand.index()], 0.0);
        bank[1] = 0;
        a.push(Update::Servo {
            first_output: 9,
            pwm_us: bank,
        });
        assert!(a.latest[Channel::RudderCommand.index()].is_nan());
    }

    #[test]
    fn version_1_native_frames_are_read_without_commands() {
        let s: Sample = std::array::from_fn(|k| k as f64 + 0.5);
        let v2 = encode_native(3.0, &s);
        let mut v1 = v2[..NATIVE_V1_LEN].to_vec();
        v1[2] = 1;
        let mut c = Counters::default();
        let (t, got) = decode_native(&v1, &mut c).unwrap();
        assert_eq!(t, 3.0);
        assert_eq!(got[..N_KINEMATIC], s[..N_KINEMATIC]);
        assert!(got[N_KINEMATIC..].iter().all(|v| v.is_nan()));
        // A version 1 header on a version 2 frame, or the reverse, is a bad frame.
        let mut wrong = v2;
        wrong[2] = 1;
        assert_eq!(decode_native(&wrong, &mut c), None);
        v1[2] = 2;
        assert_eq!(decode_native(&v1, &mut c), None);
        assert_eq!(c.bad_native, 2);
        // A model that reads the commands refuses such samples, and the diagnosis says why.
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25).require_commands(true);
        let mut unusable = 0;
        p.sample(3.0, &got, |_, _, c| {
            unusable += usize::from(c == Continuity::Unusable)
        });
        assert_eq!((unusable, p.no_commands), (1, 1));
        assert!(
            p.diagnosis()[0].contains("carry no commands"),
            "{:?}",
            p.diagnosis()
        );
    }

    #[test]
    fn air_data_follow_from_the_air_velocity_in_body_axes() {
        let close =
            |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9;
        // Level, heading north, nose 5 deg up: alpha 5.
        let a = air_data_of([0.0, 5.0, 0.0], [40.0, 0.0, 0.0]).unwrap();
        assert!(close(a, [5.0, 0.0]), "{a:?}");
        // Air from 10 deg right of the nose: sideslip +10.
        let t = 10f64.to_radians();
        let a = air_data_of([0.0, 0.0, 0.0], [40.0 * t.cos(), 40.0 * t.sin(), 0.0]).unwrap();
        assert!(close(a, [0.0, 10.0]), "{a:?}");
        // Along the body's x axis whatever the roll: no angle.
        let (th, ps) = (5f64.to_radians(), 30f64.to_radians());
        let x = [th.cos() * ps.cos(), th.cos() * ps.sin(), -th.sin()].map(|c| 40.0 * c);
        let a = air_data_of([40.0, 5.0, 30.0], x).unwrap();
        assert!(close(a, [0.0, 0.0]), "{a:?}");
        // Level flight, nose 5 deg up, banked 60: alpha is atan(cos 60 tan 5).
        let a = air_data_of([60.0, 5.0, 0.0], [40.0, 0.0, 0.0]).unwrap();
        let want = (0.5 * 5f64.to_radians().tan()).atan().to_degrees();
        assert!((a[0] - want).abs() < 1e-9, "{a:?} vs {want}");
        assert_eq!(air_data_of([0.0; 3], [0.5, 0.0, 0.0]), None);
        // Quaternions, against values worked by hand: yaw 90 is a half-angle of 45 about z,
        // pitch 30 one of 15 about y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let (s15, c15) = 15f64.to_radians().sin_cos();
        for (angles, want) in [
            ([0.0, 0.0, 90.0], [h, 0.0, 0.0, h]),
            ([0.0, 30.0, 0.0], [c15, 0.0, s15, 0.0]),
            ([30.0, 0.0, 0.0], [c15, s15, 0.0, 0.0]),
        ] {
            let q = crate::replay::quaternion_of(angles);
            assert!(
                q.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
                "{angles:?}: {q:?}"
            );
        }
        // A quaternion of no length, or not finite, has no angles (counted as non-finite).
        assert!(euler_of([0.0; 4]).iter().all(|a| a.is_nan()));
        assert!(
            euler_of([f64::NAN, 0.0, 0.0, 1.0])
                .iter()
                .all(|a| a.is_nan())
        );
        let mut c = Counters::default();
        let bad = MavMessage::ATTITUDE_QUATERNION(
            mavlink::dialects::ardupilotmega::ATTITUDE_QUATERNION_DATA::default(),
        );
        assert_eq!(update_of(&bad, &mut c), None);
        assert_eq!(c.non_finite, 1);
        // ATTITUDE_QUATERNION's angles are ATTITUDE's.
        for angles in [[0.0, 0.0, 0.0], [30.0, -10.0, 120.0], [-75.0, 40.0, -170.0]] {
            let q = crate::replay::quaternion_of(angles);
            let back = euler_of(q).map(f64::to_degrees);
            for k in 0..3 {
                assert!((back[k] - angles[k]).abs() < 1e-9, "{angles:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn wind_messages_of_both_autopilots_decode_to_the_same_wind() {
        use crate::replay::{Autopilot, AutopilotEncoder};
        // 10 m/s from the east (blowing west) and 1 m/s down.
        let wind = [0.0, -10.0, 1.0];
        for ap in Autopilot::ALL {
            let mut enc = AutopilotEncoder::of(1, ap);
            let mut b = Vec::new();
            enc.wind(3.0, wind, &mut b);
            let mut got = Vec::new();
            let mut c = Counters::default();
            decode_mavlink(&b, 1, &mut c, |_, m| {
                got.push(update_of(&m, &mut Counters::default()))
            });
            let Some(Some(Update::Wind {
                ned_mps,
                covariance_message,
            })) = got.first().copied()
            else {
                panic!("{ap:?}: {got:?}");
            };
            assert_eq!(covariance_message, ap == Autopilot::Px4);
            for k in 0..3 {
                assert!((ned_mps[k] - wind[k]).abs() < 1e-5, "{ap:?}: {ned_mps:?}");
            }
        }
        // ArduPilot's fields themselves: from the east (90 deg), 3-D speed sqrt(101), 1 m/s down.
        let mut b = Vec::new();
        AutopilotEncoder::new(1).wind(3.0, wind, &mut b);
        let mut c = Counters::default();
        decode_mavlink(&b, 1, &mut c, |_, m| {
            let MavMessage::WIND(w) = m else {
                panic!("{m:?}")
            };
            assert!((w.direction - 90.0).abs() < 1e-4, "{w:?}");
            assert!((w.speed - 101f32.sqrt()).abs() < 1e-4, "{w:?}");
            assert!((w.speed_z - 1.0).abs() < 1e-6, "{w:?}");
        });
        assert_eq!(c.frames, 1);
    }

    #[test]
    fn without_aoa_ssa_auto_derives_the_air_data_and_says_when_it_assumes_still_air() {
        // Heading north, crabbing into a 10 m/s wind blowing east: the ground velocity is
        // (40, 10, 0) m/s, the air velocity (40, 0, 0).
        let feed = |p: &mut Pipeline, t0: f64, n: u32, wind: bool, aoa: bool| {
            let mut enc = crate::replay::AutopilotEncoder::new(1);
            let mut out = Vec::new();
            let mut s = [0.0; N_CHANNELS];
            s[Channel::Pitch.index()] = 3.0;
            s[Channel::Alpha.index()] = 2.5;
            s[Channel::Eas.index()] = 77.0;
            for i in 0..n {
                let t = t0 + i as f64 * 0.02;
                let mut b = Vec::new();
                enc.global_position(t, &s, [40.0, 10.0, 0.0], &mut b);
                enc.vfr_hud(&s, 41.0, &mut b);
                if wind {
                    enc.wind(t, [0.0, 10.0, 0.0], &mut b);
                }
                if aoa {
                    enc.aoa_ssa(t, &s, &mut b);
                }
                enc.attitude(t, &s, &mut b);
                p.datagram(&b, |_| {}, |t, s, c| out.push((t, *s, c)));
            }
            out
        };
        let grid = |o: &[(f64, Sample, Continuity)]| -> Vec<Sample> {
            o.iter()
                .filter(|x| x.2 != Continuity::Unusable)
                .map(|x| x.1)
                .collect()
        };
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25);
        let o = feed(&mut p, 10.0, 100, false, false);
        // Undecided for the first half second (stale_s): no sample, and not unusable either;
        // then derived.
        assert_eq!(p.assembler.air_data_source(), Some(AirDataSource::Derived));
        assert_eq!(p.assembler.starting, 25);
        assert!(o.iter().all(|x| x.2 != Continuity::Unusable));
        let g = grid(&o);
        assert!(g.len() > 70);
        let beta_still = 14.036_243_467_926_479;
        for s in &g {
            // Still air assumed: the crab angle is taken for sideslip.
            assert!(
                (s[Channel::Beta.index()] - beta_still).abs() < 1e-3,
                "{s:?}"
            );
            assert!((s[Channel::Alpha.index()] - 3.0).abs() < 1e-3, "{s:?}");
        }
        let d = p.diagnosis().join("\n");
        assert!(
            d.contains("no WIND (ArduPilot) or WIND_COV (PX4) received"),
            "{d}"
        );
        assert!(!d.contains("AOA_SSA"), "{d}");
        assert_eq!(
            p.assembler.air_data_use(),
            AirDataUse {
                source: Some(AirDataSource::Derived),
                wind: None
            }
        );
        // With the wind estimate the sideslip is gone.
        let o = feed(&mut p, 12.0, 50, true, false);
        for s in grid(&o).iter().skip(1) {
            assert!(s[Channel::Beta.index()].abs() < 1e-3, "{s:?}");
        }
        assert_eq!(p.assembler.air_data_use().wind, Some("WIND"));
        assert_eq!(p.diagnosis(), Vec::<String>::new());
        // The wind estimate stops: 10 s on it is no longer used, and the diagnosis says so.
        let o = feed(&mut p, 13.0, 600, false, false);
        let g = grid(&o);
        let last = g.last().unwrap();
        assert!(
            (last[Channel::Beta.index()] - beta_still).abs() < 1e-3,
            "{last:?}"
        );
        assert!(g[g.len() / 3][Channel::Beta.index()].abs() < 1e-3);
        assert_eq!(p.assembler.air_data_use().wind, None);
        let d = p.diagnosis().join("\n");
        assert!(
            d.contains("no WIND (ArduPilot) or WIND_COV (PX4) in the last 10 s"),
            "{d}"
        );
        // A restart (time back to 0) forgets the old flight's wind at once.
        let mut r = Pipeline::new(1, 50.0, 0.5, 0.25);
        feed(&mut r, 10.0, 50, true, false);
        assert_eq!(r.assembler.air_data_use().wind, Some("WIND"));
        let g = grid(&feed(&mut r, 1.0, 50, false, false));
        assert!(
            g.iter()
                .all(|s| (s[Channel::Beta.index()] - beta_still).abs() < 1e-3)
        );
        assert_eq!(r.assembler.air_data_use().wind, None);
        // AOA_SSA present: auto takes it.
        let mut q = Pipeline::new(1, 50.0, 0.5, 0.25);
        let g = grid(&feed(&mut q, 10.0, 50, false, true));
        assert!(g.len() > 20, "{}", g.len());
        assert_eq!(q.assembler.air_data_source(), Some(AirDataSource::AoaSsa));
        assert!(
            g.iter()
                .all(|s| (s[Channel::Alpha.index()] - 2.5).abs() < 1e-6)
        );
        // Forced to AOA_SSA, a stream without it makes no sample, and the diagnosis says how
        // to derive the air data instead.
        let mut r = Pipeline::new(1, 50.0, 0.5, 0.25).air_data(AirDataMode::AoaSsa);
        assert!(grid(&feed(&mut r, 10.0, 50, true, false)).is_empty());
        let d = r.diagnosis().join("\n");
        assert!(
            d.contains(
                "AOA_SSA (angle of attack, sideslip) never received (ingest.air_data = \"auto\""
            ),
            "{d}"
        );
        // Forced to derived, AOA_SSA is ignored.
        let mut r = Pipeline::new(1, 50.0, 0.5, 0.25).air_data(AirDataMode::Derived);
        let g = grid(&feed(&mut r, 10.0, 50, true, true));
        assert!(
            g.len() > 40
                && g.iter()
                    .all(|s| (s[Channel::Alpha.index()] - 3.0).abs() < 1e-3)
        );
    }

    #[test]
    fn resampler_puts_uneven_samples_on_the_grid_and_reports_gaps_and_jumps() {
        let mut r = Resampler::new(50.0, 0.25);
        let mut out = Vec::new();
        let s = |v: f64| {
            let mut x = [0.0; N_CHANNELS];
            x[Channel::Eas.index()] = v;
            x
        };
        assert_eq!(
            r.push(0.0, &s(0.0), |t, x, _| out.push((t, x[3]))),
            Continuity::Continuous
        );
        assert_eq!(
            r.push(0.033, &s(33.0), |t, x, _| out.push((t, x[3]))),
            Continuity::Continuous
        );
        assert_eq!(
            r.push(0.061, &s(61.0), |t, x, _| out.push((t, x[3]))),
            Continuity::Continuous
        );
        let ts: Vec<f64> = out.iter().map(|p| (p.0 * 1000.0).round()).collect();
        assert_eq!(ts, vec![0.0, 20.0, 40.0, 60.0]);
        assert!((out[1].1 - 20.0).abs() < 1e-9 && (out[2].1 - 40.0).abs() < 1e-9);
        assert_eq!(r.push(0.061, &s(1.0), |_, _, _| {}), Continuity::Dropped);
        let mut tags = Vec::new();
        assert_eq!(
            r.push(0.5, &s(1.0), |t, _, c| tags.push((t, c))),
            Continuity::Gap
        );
        assert_eq!(
            r.push(0.51, &s(1.0), |t, _, c| tags.push((t, c))),
            Continuity::Continuous
        );
        // The gap is passed on with the first grid sample after it, on the grid.
        assert_eq!(tags, vec![(0.5, Continuity::Gap)]);
        tags.clear();
        assert_eq!(
            r.push(0.105, &s(1.0), |t, _, c| tags.push((t, c))),
            Continuity::TimeJump
        );
        assert!(tags.is_empty(), "0.105 is off the grid: nothing yet");
        r.push(0.121, &s(1.0), |t, _, c| tags.push((t, c)));
        assert_eq!(tags.len(), 1);
        assert!(
            (tags[0].0 - 0.12).abs() < 1e-9 && tags[0].1 == Continuity::TimeJump,
            "{tags:?}"
        );
        // Yaw is interpolated the short way round 360.
        let mut r = Resampler::new(10.0, 1.0);
        let mut y = Vec::new();
        let mut a = [0.0; N_CHANNELS];
        a[Channel::Yaw.index()] = 350.0;
        let mut b = a;
        b[Channel::Yaw.index()] = 10.0;
        r.push(0.0, &a, |_, x, _| y.push(x[Channel::Yaw.index()]));
        r.push(0.2, &b, |_, x, _| y.push(x[Channel::Yaw.index()]));
        assert_eq!(y.len(), 3);
        assert!(
            (y[1] - 0.0).abs() < 1e-9 || (y[1] - 360.0).abs() < 1e-9,
            "{y:?}"
        );
    }

    #[test]
    fn with_signing_required_only_frames_signed_with_the_key_get_through() {
        let key = [7u8; 32];
        let signed = |key: [u8; 32], ms: u32| {
            let sd =
                mavlink::SigningData::from_config(mavlink::SigningConfig::new(key, 0, true, false));
            let mut buf = Vec::new();
            let h = MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 1,
            };
            mavlink::write_versioned_msg_signed(
                &mut buf,
                MavlinkVersion::V2,
                h,
                &attitude(ms),
                Some(&sd),
            )
            .unwrap();
            buf
        };
        let mut p = Pipeline::new(1, 200.0, 0.5, 0.25).require_signing(key);
        let mut n = 0;
        let good = signed(key, 1000);
        p.datagram(&good, |_| n += 1, |_, _, _| {});
        assert_eq!(
            (n, p.counters.bad_signature, p.counters.unsigned),
            (1, 0, 0)
        );
        // The same frame again: its timestamp does not move forward (a replay attack).
        p.datagram(&good, |_| n += 1, |_, _, _| {});
        assert_eq!((n, p.counters.bad_signature), (1, 1));
        p.datagram(&signed([8u8; 32], 1010), |_| n += 1, |_, _, _| {});
        assert_eq!((n, p.counters.bad_signature), (1, 2));
        p.datagram(
            &frame(MavlinkVersion::V2, 1, &attitude(1020)),
            |_| n += 1,
            |_, _, _| {},
        );
        p.datagram(
            &frame(MavlinkVersion::V1, 1, &attitude(1030)),
            |_| n += 1,
            |_, _, _| {},
        );
        p.datagram(
            &encode_native(1.0, &[0.0; N_CHANNELS]),
            |_| n += 1,
            |_, _, _| {},
        );
        assert_eq!((n, p.counters.unsigned), (1, 3));
        assert_eq!(p.counters.datagrams, 6);
    }

    #[test]
    fn a_choice_scores_with_the_first_model_whose_grid_the_attitude_rate_fits() {
        // A 50 Hz and a 10 Hz grid, each taking ATTITUDE at most 2 grid periods apart.
        let pipelines = || {
            vec![
                Pipeline::new(1, 50.0, 0.5, 0.25).max_interpolated_periods(2.0),
                Pipeline::new(1, 10.0, 0.5, 0.5).max_interpolated_periods(2.0),
            ]
        };
        let mut choice = Choice::new(pipelines());
        let mut enc = crate::replay::AutopilotEncoder::new(1);
        let mut s = [0.0; N_CHANNELS];
        s[Channel::Eas.index()] = 80.0;
        let mut send = |choice: &mut Choice, t: f64| {
            let mut b = Vec::new();
            enc.encode(t, &s, &mut b);
            let mut got = Vec::new();
            FrameSink::datagram(choice, &b, |_| {}, |t, _, c| got.push((t, c)));
            (got, choice.update())
        };
        // A 10 Hz stream: no sample goes on until the rate is measured, then the second
        // model is chosen at once, and its samples fall on its 10 Hz grid.
        let mut changes = Vec::new();
        let mut after = Vec::new();
        for k in 0..40 {
            let (got, change) = send(&mut choice, 10.0 + 0.1 * k as f64);
            if !choice.is_decided() || change.is_some() {
                assert!(got.is_empty(), "message {k}: {got:?}");
            }
            changes.extend(change.map(|c| (k, c)));
            if choice.chosen() == 1 && changes.len() == 1 && changes[0].0 < k {
                after.extend(got);
            }
        }
        // Measured over 8 intervals (the 9th message); the first choice is not a switch.
        assert_eq!(
            changes,
            vec![(CHOICE_MIN_INTERVALS, ChoiceChange::First(1))]
        );
        assert_eq!(choice.switches, 0);
        assert!(choice.held() > 0 && choice.held() <= CHOICE_MIN_INTERVALS as u64 + 1);
        assert_eq!(choice.pipeline().grid_hz(), 10.0);
        assert!(after.len() >= 28, "{after:?}");
        assert!(
            after
                .iter()
                .all(|(t, c)| ((t * 10.0) - (t * 10.0).round()).abs() < 1e-6
                    && *c != Continuity::Unusable),
            "{after:?}"
        );
        // The same stream at 50 Hz: back to the first once the median interval is 0.02 s.
        let mut back = None;
        for k in 0..80 {
            if let (_, Some(c)) = send(&mut choice, 14.0 + 0.02 * k as f64) {
                back = Some((k, c));
            }
        }
        assert_eq!(back.map(|b| b.1), Some(ChoiceChange::Switch(0)));
        assert_eq!(choice.switches, 1);
        // At the first model's limit (ATTITUDE 0.049 s and 0.051 s apart in turn, the median
        // across it at every other message) the choice, once made, does not change.
        let mut edge = Choice::new(pipelines());
        let mut t = 60.0;
        for k in 0..60 {
            t += if k % 2 == 1 { 0.049 } else { 0.051 };
            let (_, change) = send(&mut edge, t);
            assert!(
                !matches!(change, Some(ChoiceChange::Switch(_))),
                "message {k}"
            );
        }
        assert!(edge.is_decided());
        assert_eq!(edge.switches, 0);
        // Too slow for both (3 Hz): the first is chosen, and it refuses the stream.
        let mut slow = Choice::new(pipelines());
        for k in 0..30 {
            let (got, change) = send(&mut slow, 30.0 + 0.34 * k as f64);
            assert!(!matches!(change, Some(ChoiceChange::Switch(_))));
            if k > CHOICE_MIN_INTERVALS {
                assert!(slow.is_decided());
                assert!(got.iter().all(|g| g.1 == Continuity::Unusable), "{got:?}");
            }
        }
        assert_eq!((slow.chosen(), slow.switches), (0, 0));
        assert!(slow.pipeline().too_slow > 0);
        // A stream read (TCP, serial) splits the same way in every pipeline.
        let mut bytes = Vec::new();
        let mut enc2 = crate::replay::AutopilotEncoder::new(1);
        for k in 0..20 {
            enc2.encode(50.0 + 0.1 * k as f64, &s, &mut bytes);
        }
        let mut c = Choice::new(pipelines());
        let used = FrameSink::stream(&mut c, &bytes[..bytes.len() - 3], |_| {}, |_, _, _| {});
        assert!(used < bytes.len() - 3 && used > bytes.len() / 2);
        let (a, b) = (&c.pipelines()[0].counters, &c.pipelines()[1].counters);
        assert_eq!((a.frames, a.garbage_bytes), (b.frames, b.garbage_bytes));
        assert_eq!(
            a.frames,
            4 * 20 - 1,
            "the cut frame waits for the next read"
        );
    }

    /// Pipelines as for the daemon's defaults: a 50 Hz model that reads the commands, then a
    /// 200 Hz one that does not (ATTITUDE at 25 and 50 Hz or more).
    fn default_pipelines() -> Vec<Pipeline> {
        vec![
            Pipeline::new(1, 50.0, 0.5, 0.25)
                .max_interpolated_periods(2.0)
                .require_commands(true),
            Pipeline::new(1, 200.0, 0.5, 0.25).max_interpolated_periods(4.0),
        ]
    }

    /// A sample of level flight at 80 kt.
    fn level_sample() -> Sample {
        let mut s = [0.0; N_CHANNELS];
        s[Channel::Eas.index()] = 80.0;
        s
    }

    #[test]
    fn a_model_that_reads_the_commands_is_chosen_only_while_the_autopilot_flies_and_sends_them() {
        use crate::replay::{Autopilot, AutopilotEncoder, FlightMode};
        let (pipelines, s) = (default_pipelines, level_sample());
        // `beat`: the HEARTBEAT's mode, or none sent; `servos`: SERVO_OUTPUT_RAW beside each
        // ATTITUDE. 50 Hz from t = 10 s for `n` messages, the mode changing at `change`.
        let fly = |ap: Autopilot,
                   beat: Option<FlightMode>,
                   servos: bool,
                   n: usize,
                   change: Option<(usize, FlightMode)>| {
            let mut enc = AutopilotEncoder::of(1, ap);
            let mut c = Choice::new(pipelines());
            let (mut first, mut changes, mut samples) = (None, Vec::new(), 0);
            for k in 0..n {
                let t = 10.0 + 0.02 * k as f64;
                let mut b = Vec::new();
                if let Some((at, m)) = change
                    && k == at
                {
                    enc.mode = m;
                }
                if let Some(m) = beat
                    && k % 50 == 0
                {
                    if change.is_none_or(|(at, _)| k < at) {
                        enc.mode = m;
                    }
                    enc.heartbeat(&mut b);
                }
                if servos {
                    enc.servo_outputs(t, [1500, 1500, 1300, 1500], &mut b);
                }
                enc.encode(t, &s, &mut b);
                FrameSink::datagram(&mut c, &b, |_| {}, |_, _, _| samples += 1);
                match c.update() {
                    Some(ChoiceChange::First(m)) => first = Some((k, m)),
                    Some(ChoiceChange::Switch(m)) => changes.push((k, m)),
                    None => {}
                }
            }
            (first, changes, c.held(), samples)
        };
        for ap in Autopilot::ALL {
            // Under the autopilot, with its commands: the commands model, once 8 intervals
            // of each are measured, and not a sample before.
            let (first, changes, held, samples) = fly(ap, Some(FlightMode::Auto), true, 200, None);
            // (SERVO_OUTPUT_RAW's first interval ends one ATTITUDE after ATTITUDE's.)
            assert_eq!(first, Some((CHOICE_MIN_INTERVALS + 1, 0)), "{ap:?}");
            assert!(changes.is_empty() && held > 0, "{ap:?}");
            assert!(samples > 180, "{ap:?}: {samples}");
            // No commands: the other model.
            let (first, ..) = fly(ap, Some(FlightMode::Auto), false, 200, None);
            assert_eq!(first.map(|f| f.1), Some(1), "{ap:?}");
            // MANUAL (ArduPlane still sets STABILIZE_ENABLED there; its mode number tells):
            // the pilot's commands are not the autopilot's, so the other model.
            let (first, ..) = fly(ap, Some(FlightMode::Manual), true, 200, None);
            assert_eq!(first.map(|f| f.1), Some(1), "{ap:?}");
            // AUTO, then MANUAL from message 300 (a HEARTBEAT goes with it): the other
            // model once 8 more ATTITUDE messages have agreed.
            let (first, changes, ..) = fly(
                ap,
                Some(FlightMode::Auto),
                true,
                500,
                Some((300, FlightMode::Manual)),
            );
            assert_eq!(first.map(|f| f.1), Some(0), "{ap:?}");
            assert_eq!(changes, vec![(300 + CHOICE_MIN_INTERVALS, 1)], "{ap:?}");
        }
        // No HEARTBEAT at all: the choice waits HEARTBEAT_WAIT_S, then takes the stream for
        // the autopilot's.
        let (first, _, held, _) = fly(Autopilot::ArduPilot, None, true, 200, None);
        let wait = (HEARTBEAT_WAIT_S / 0.02).round() as usize;
        assert_eq!(first, Some((wait, 0)));
        assert!(held as usize >= wait - 1, "{held}");
        // A ground station's HEARTBEAT, or a companion's (no autopilot), on the same system
        // says nothing of the mode.
        let mut enc = AutopilotEncoder::new(1);
        let mut c = Choice::new(pipelines());
        let mut b = Vec::new();
        for (mavtype, autopilot) in [
            (
                mavlink::dialects::ardupilotmega::MavType::MAV_TYPE_GCS,
                mavlink::dialects::ardupilotmega::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            ),
            (
                mavlink::dialects::ardupilotmega::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink::dialects::ardupilotmega::MavAutopilot::MAV_AUTOPILOT_INVALID,
            ),
        ] {
            b.extend(frame(
                MavlinkVersion::V2,
                1,
                &MavMessage::HEARTBEAT(mavlink::dialects::ardupilotmega::HEARTBEAT_DATA {
                    mavtype,
                    autopilot,
                    ..Default::default()
                }),
            ));
        }
        enc.encode(10.0, &s, &mut b);
        FrameSink::datagram(&mut c, &b, |_| {}, |_, _, _| {});
        assert_eq!(c.pipelines()[0].assembler.heartbeats, 0);
        assert_eq!(c.pipelines()[0].assembler.stabilized, None);
        // The rule itself, on both autopilots' flags.
        assert!(!flown_by_autopilot(true, 0, true));
        assert!(!flown_by_autopilot(true, 3, true));
        assert!(flown_by_autopilot(true, 10, true) && flown_by_autopilot(true, 5, true));
        assert!(!flown_by_autopilot(false, 1 << 16, false));
        assert!(flown_by_autopilot(false, (4 << 16) | (4 << 24), true));
        assert!(!flown_by_autopilot(true, 17, true) && flown_by_autopilot(true, 24, true));
        // The mode is the autopilot component's: a MANUAL HEARTBEAT from another component
        // (a camera, 100) of the same system is not it, and an ArduPlane VTOL's MANUAL is.
        use mavlink::dialects::ardupilotmega::{
            HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavType,
        };
        let beat = |mavtype, component: u8| {
            let mut f = Vec::new();
            let h = MavHeader {
                system_id: 1,
                component_id: component,
                sequence: 0,
            };
            let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                mavtype,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                custom_mode: 0,
                base_mode: MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED,
                ..Default::default()
            });
            mavlink::write_versioned_msg(&mut f, MavlinkVersion::V2, h, &msg).unwrap();
            f
        };
        // A vehicle that is not an aircraft on wings (ArduSub, ArduCopter, with STABILIZE_ENABLED
        // set) is not flown as the flight model knows, whatever its mode; an unspecified one
        // (GENERIC) is taken at its flag.
        for (mavtype, component, expect, wingless) in [
            (MavType::MAV_TYPE_FIXED_WING, 100, None, None),
            (MavType::MAV_TYPE_FIXED_WING, 1, Some(false), None),
            (MavType::MAV_TYPE_VTOL_TILTROTOR, 1, Some(false), None),
            (MavType::MAV_TYPE_SUBMARINE, 1, Some(false), Some(12)),
            (MavType::MAV_TYPE_QUADROTOR, 1, Some(false), Some(2)),
            (MavType::MAV_TYPE_GENERIC, 1, Some(true), None),
        ] {
            let mut p = Pipeline::new(1, 50.0, 0.5, 0.25);
            p.datagram(&beat(mavtype, component), |_| {}, |_, _, _| {});
            assert_eq!(p.assembler.stabilized, expect, "{mavtype:?} {component}");
            assert_eq!(p.assembler.wingless, wingless, "{mavtype:?} {component}");
        }
        assert!(winged(MavType::MAV_TYPE_VTOL_TAILSITTER) && !winged(MavType::MAV_TYPE_HELICOPTER));
        // No model fits a wingless vehicle, one that reads no commands neither: its samples
        // are refused and counted, and the diagnosis names the type.
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25).max_interpolated_periods(4.0);
        p.datagram(&beat(MavType::MAV_TYPE_SUBMARINE, 1), |_| {}, |_, _, _| {});
        let mut enc = crate::replay::AutopilotEncoder::new(1);
        let mut kinds = Vec::new();
        for k in 0..100 {
            let mut b = Vec::new();
            enc.encode(10.0 + 0.02 * k as f64, &level_sample(), &mut b);
            p.datagram(&b, |_| {}, |_, _, c| kinds.push(c));
        }
        assert!(
            kinds.iter().all(|c| *c == Continuity::Unusable),
            "{kinds:?}"
        );
        assert!(p.wingless > 90 && p.manual == 0, "{}", p.wingless);
        assert_eq!(p.stream_fits(), Some(false));
        let d = p.diagnosis().join(" | ");
        assert!(d.contains("not an aircraft on wings (MAV_TYPE 12;"), "{d}");
        // A copter's slow stream (a ground station's tlog at 2 Hz) is counted as a copter's.
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25).max_interpolated_periods(4.0);
        p.datagram(&beat(MavType::MAV_TYPE_QUADROTOR, 1), |_| {}, |_, _, _| {});
        let mut enc = crate::replay::AutopilotEncoder::new(1);
        for k in 0..20 {
            let mut b = Vec::new();
            enc.encode(10.0 + 0.5 * k as f64, &level_sample(), &mut b);
            p.datagram(&b, |_| {}, |_, _, _| {});
        }
        assert!(
            p.wingless > 0 && p.too_slow == 0,
            "{} {}",
            p.wingless,
            p.too_slow
        );
        // A commands model interpolates across 2 grid periods, and 0.1 s at most.
        assert_eq!(commands_max_interpolated_periods(50.0), 2.0);
        assert_eq!(commands_max_interpolated_periods(200.0), 2.0);
        assert_eq!(commands_max_interpolated_periods(10.0), 1.0);
    }

    /// A VTOL hovering on its lift motors is not flown on its wings, whatever the model: an
    /// ArduPlane Q mode (its HEARTBEAT) or PX4's VTOL state MC or a transition
    /// (EXTENDED_SYS_STATE) has every sample refused and counted, the stream fits no model and
    /// the diagnosis says why; back on the wings, the samples go on again. Only the autopilot
    /// component's word counts.
    #[test]
    fn a_hovering_vtol_has_its_samples_refused_by_every_model_until_it_flies_on_its_wings() {
        use mavlink::dialects::ardupilotmega::{
            EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavType,
            MavVtolState,
        };
        let send = |component: u8, msg: MavMessage| {
            let mut f = Vec::new();
            let h = MavHeader {
                system_id: 1,
                component_id: component,
                sequence: 0,
            };
            mavlink::write_versioned_msg(&mut f, MavlinkVersion::V2, h, &msg).unwrap();
            f
        };
        let beat = |autopilot, custom_mode| {
            send(
                1,
                MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    mavtype: MavType::MAV_TYPE_VTOL_TILTROTOR,
                    autopilot,
                    custom_mode,
                    base_mode: MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED,
                    ..Default::default()
                }),
            )
        };
        let vtol = |component, vtol_state| {
            send(
                component,
                MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state,
                    ..Default::default()
                }),
            )
        };
        let mut enc = crate::replay::AutopilotEncoder::new(1);
        let mut t = 10.0;
        // A second of samples; how many came through usable.
        let mut fly = |p: &mut Pipeline| {
            let mut usable = 0;
            for _ in 0..50 {
                let mut b = Vec::new();
                enc.encode(t, &level_sample(), &mut b);
                p.datagram(
                    &b,
                    |_| {},
                    |_, _, c| usable += (c != Continuity::Unusable) as usize,
                );
                t += 0.02;
            }
            usable
        };
        let ardupilot = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        // A model that reads no commands (the anytime model's pipeline) takes a hand-flown
        // stream, but not a hover: QLOITER (19).
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25).max_interpolated_periods(4.0);
        p.datagram(&beat(ardupilot, 10), |_| {}, |_, _, _| {});
        assert!(fly(&mut p) > 30);
        assert_eq!(p.stream_fits(), Some(true));
        p.datagram(&beat(ardupilot, 19), |_| {}, |_, _, _| {});
        assert_eq!(p.assembler.hover_mode, Some(19));
        assert_eq!(fly(&mut p), 0);
        assert!(p.hover >= 50 && p.manual == 0, "{} {}", p.hover, p.manual);
        assert_eq!(p.stream_fits(), Some(false));
        let d = p.diagnosis().join(" | ");
        assert!(
            d.contains("hovers on its lift motors (ArduPlane Q mode 19;"),
            "{d}"
        );
        // FBWA (5) flies on the wings again.
        p.datagram(&beat(ardupilot, 5), |_| {}, |_, _, _| {});
        assert!(fly(&mut p) > 30);
        assert_eq!(p.stream_fits(), Some(true));
        let d = p.diagnosis().join(" | ");
        assert!(
            d.contains("samples refused while the autopilot said the vehicle hovered"),
            "{d}"
        );
        // PX4 says it in EXTENDED_SYS_STATE; a camera's (component 100) does not count.
        let px4 = MavAutopilot::MAV_AUTOPILOT_PX4;
        let mut p = Pipeline::new(1, 50.0, 0.5, 0.25).max_interpolated_periods(4.0);
        p.datagram(&beat(px4, (4 << 16) | (4 << 24)), |_| {}, |_, _, _| {});
        p.datagram(
            &vtol(100, MavVtolState::MAV_VTOL_STATE_MC),
            |_| {},
            |_, _, _| {},
        );
        assert!(fly(&mut p) > 30);
        for state in [
            MavVtolState::MAV_VTOL_STATE_MC,
            MavVtolState::MAV_VTOL_STATE_TRANSITION_TO_FW,
            MavVtolState::MAV_VTOL_STATE_TRANSITION_TO_MC,
        ] {
            p.datagram(&vtol(1, state), |_| {}, |_, _, _| {});
            assert!(p.assembler.hovering(), "{state:?}");
            assert_eq!(fly(&mut p), 0, "{state:?}");
        }
        let d = p.diagnosis().join(" | ");
        assert!(d.contains("EXTENDED_SYS_STATE"), "{d}");
        p.datagram(
            &vtol(1, MavVtolState::MAV_VTOL_STATE_FW),
            |_| {},
            |_, _, _| {},
        );
        assert!(fly(&mut p) > 30);
        // A vehicle that says it is no VTOL (UNDEFINED) is not hovering.
        p.datagram(
            &vtol(1, MavVtolState::MAV_VTOL_STATE_UNDEFINED),
            |_| {},
            |_, _, _| {},
        );
        assert_eq!(p.assembler.vtol_hover, None);
        assert!(!p.assembler.hovering());
        // The rule: Q modes only, ArduPlane only.
        assert_eq!(hover_mode(true, 25), Some(25));
        assert_eq!(hover_mode(true, 24), None);
        assert_eq!(hover_mode(false, 19), None);
        assert!(!flown_by_autopilot(true, 19, true));
    }

    #[test]
    fn a_commands_model_refuses_manual_flight_and_the_choice_follows_the_mode_and_a_new_flight() {
        use crate::replay::{AutopilotEncoder, FlightMode};
        let (pipelines, s) = (default_pipelines, level_sample());
        // One message of a stream at `t`: a HEARTBEAT in `mode` when `beat`, the commands
        // when `servos`, then the sample. Returns what was emitted and the change.
        let send = |c: &mut Choice,
                    enc: &mut AutopilotEncoder,
                    t: f64,
                    beat: Option<FlightMode>,
                    servos: bool| {
            let mut b = Vec::new();
            if let Some(m) = beat {
                enc.mode = m;
                enc.heartbeat(&mut b);
            }
            if servos {
                enc.servo_outputs(t, [1500, 1500, 1300, 1500], &mut b);
            }
            enc.encode(t, &s, &mut b);
            let mut got = Vec::new();
            FrameSink::datagram(c, &b, |_| {}, |_, _, k| got.push(k));
            (got, c.update())
        };
        // MANUAL at 25 Hz with the commands: too slow for the 200 Hz model, and the pilot's
        // for the commands model; the first scores and refuses every sample, saying why.
        let (mut c, mut enc) = (Choice::new(pipelines()), AutopilotEncoder::new(1));
        let mut refused = 0;
        for k in 0..100 {
            let beat = (k % 25 == 0).then_some(FlightMode::Manual);
            let (got, _) = send(&mut c, &mut enc, 10.0 + 0.04 * k as f64, beat, true);
            refused += got.iter().filter(|g| **g == Continuity::Unusable).count();
            assert!(
                got.iter().all(|g| *g == Continuity::Unusable),
                "{k}: {got:?}"
            );
        }
        assert_eq!(c.chosen(), 0);
        assert!(refused > 80 && c.pipeline().manual > 80, "{refused}");
        let d = c.diagnosis().join(" | ");
        assert!(
            d.contains("the pilot flies (MANUAL or TRAINING, as it still says)")
                && d.contains("fits none of the 2 models"),
            "{d}"
        );
        // MANUAL at 50 Hz: the 200 Hz model; then AUTO: the commands model, 8 ATTITUDE
        // messages after the HEARTBEAT that says so.
        let (mut c, mut enc) = (Choice::new(pipelines()), AutopilotEncoder::new(1));
        let mut changes = Vec::new();
        for k in 0..400 {
            let mode = if k < 200 {
                FlightMode::Manual
            } else {
                FlightMode::Auto
            };
            let beat = (k % 50 == 0).then_some(mode);
            let (_, ch) = send(&mut c, &mut enc, 10.0 + 0.02 * k as f64, beat, true);
            changes.extend(ch.map(|ch| (k, ch)));
        }
        assert_eq!(
            changes,
            vec![
                (CHOICE_MIN_INTERVALS + 1, ChoiceChange::First(1)),
                (200 + CHOICE_MIN_INTERVALS, ChoiceChange::Switch(0))
            ]
        );
        // The commands model's pipeline refused every MANUAL sample; the 200 Hz model scored
        // them.
        assert_eq!(c.pipelines()[0].manual, 200);
        // A new flight (time back to 2 s: a reboot) that sends no commands: the commands
        // model no longer fits once the new stream's first stale_s has passed, though the old
        // flight's SERVO_OUTPUT_RAW came later in telemetry time.
        let mut after = Vec::new();
        for k in 0..200 {
            let beat = (k % 50 == 0).then_some(FlightMode::Auto);
            let (_, ch) = send(&mut c, &mut enc, 2.0 + 0.02 * k as f64, beat, false);
            after.extend(ch.map(|ch| (k, ch)));
        }
        assert_eq!(after.len(), 1, "{after:?}");
        assert_eq!(after[0].1, ChoiceChange::Switch(1));
        assert!(
            after[0].0 >= 25 && after[0].0 <= 25 + 2 * CHOICE_MIN_INTERVALS,
            "{after:?}"
        );
        // A native stream: its first frame chooses at once (a frame without commands: the
        // model that does not read them), and is itself dropped, as samples before a choice.
        let mut c = Choice::new(pipelines());
        let mut got = Vec::new();
        for k in 0..3 {
            let mut f = encode_native(10.0 + 0.005 * k as f64, &s).to_vec();
            f.truncate(NATIVE_V1_LEN);
            f[2] = 1;
            FrameSink::datagram(&mut c, &f, |_| {}, |t, _, _| got.push(t));
            if k == 0 {
                assert_eq!(c.update(), Some(ChoiceChange::First(1)));
            }
        }
        assert_eq!(c.chosen(), 1);
        assert!(!got.is_empty() && got.iter().all(|t| *t > 10.0), "{got:?}");
    }

    #[test]
    fn a_stream_read_holding_many_samples_loses_none() {
        // 60 samples at 200 Hz in one 8 KiB chunk, as a TCP reader that fell behind gets them,
        // give exactly what the same bytes give one sample per read.
        let mut enc = crate::replay::AutopilotEncoder::new(1);
        let mut chunks = Vec::new();
        for i in 0..60 {
            let mut s = [0.0; N_CHANNELS];
            s[Channel::Eas.index()] = 80.0;
            s[Channel::Roll.index()] = 45.0;
            let mut b = Vec::new();
            enc.encode(10.0 + i as f64 * 0.005, &s, &mut b);
            chunks.push(b);
        }
        let bytes = chunks.concat();
        let mut p = Pipeline::new(1, 200.0, 0.5, 0.25);
        let mut got = Vec::new();
        let used = p.stream(&bytes, |_| {}, |t, _, _| got.push(t));
        assert_eq!(used, bytes.len());
        let mut q = Pipeline::new(1, 200.0, 0.5, 0.25);
        let mut want = Vec::new();
        for c in &chunks {
            q.stream(c, |_| {}, |t, _, _| want.push(t));
        }
        assert_eq!(got, want);
        assert!(got.len() >= 57, "{}", got.len());
        assert_eq!(p.counters, q.counters);
    }

    #[test]
    fn attitude_without_air_data_is_unusable_and_the_diagnosis_names_the_message() {
        // ATTITUDE and VFR_HUD at 4 Hz, no position, no AOA_SSA: after the stream's first
        // half second (ingest.stale_s, for its messages to arrive) every ATTITUDE is passed on
        // as Unusable (no grid sample), and the diagnosis names the missing message and the
        // rate needed.
        let mut p = Pipeline::new(1, 200.0, 0.5, 0.25);
        let mut got = Vec::new();
        for i in 0..20u32 {
            let hud = MavMessage::VFR_HUD(VFR_HUD_DATA {
                airspeed: 40.0,
                ..VFR_HUD_DATA::default()
            });
            let mut d = frame(MavlinkVersion::V2, 1, &hud);
            d.extend(frame(MavlinkVersion::V2, 1, &attitude(1000 + 250 * i)));
            p.datagram(&d, |_| {}, |t, _, c| got.push((t, c)));
        }
        assert_eq!(got.len(), 18);
        assert!(
            got.iter().all(|&(_, c)| c == Continuity::Unusable),
            "{got:?}"
        );
        assert!((got[0].0 - 1.5).abs() < 1e-9 && (got[17].0 - 5.75).abs() < 1e-9);
        assert_eq!(p.counters.samples, 0);
        assert_eq!((p.assembler.starting, p.assembler.stale), (2, 18));
        assert_eq!(p.assembler.health.count, [20, 0, 20, 0, 0]);
        assert_eq!(p.assembler.health.interval_s(0), Some(0.25));
        let d = p.diagnosis().join("\n");
        assert!(d.contains("GLOBAL_POSITION_INT (latitude"), "{d}");
        // Without AOA_SSA the air data are derived (and then need the ground velocity).
        assert_eq!(p.assembler.air_data_source(), Some(AirDataSource::Derived));
        assert!(!d.contains("AOA_SSA"), "{d}");
        assert!(
            d.contains("ATTITUDE at 4.0 Hz")
                && d.contains("50 grid samples")
                && d.contains("needs it at 50 Hz or more")
                && d.contains("SRn_EXTRA1")
                && d.contains("mavlink stream -d DEVICE -s ATTITUDE -r 50"),
            "{d}"
        );
        assert!(
            d.contains("18 of 20 ATTITUDE messages made no sample"),
            "{d}"
        );
        // Frames from another system only: that is the diagnosis.
        let mut q = Pipeline::new(1, 200.0, 0.5, 0.25);
        q.datagram(
            &frame(MavlinkVersion::V2, 9, &attitude(1000)),
            |_| {},
            |_, _, _| {},
        );
        let d = q.diagnosis().join("\n");
        assert!(
            d.contains("no frame from system 1")
                && d.contains("1 came from other")
                && d.contains("1 ATTITUDE frames came from system 9: is that the autopilot?"),
            "{d}"
        );
        // Set to a ground station's id (255): its HEARTBEATs arrive, the telemetry comes from
        // system 1, and the diagnosis says both.
        let mut g = Pipeline::new(255, 200.0, 0.5, 0.25);
        for i in 0..3 {
            let hb =
                MavMessage::HEARTBEAT(mavlink::dialects::ardupilotmega::HEARTBEAT_DATA::default());
            let mut d = frame(MavlinkVersion::V2, 255, &hb);
            d.extend(frame(MavlinkVersion::V2, 1, &attitude(1000 + 20 * i)));
            g.datagram(&d, |_| {}, |_, _, _| {});
        }
        let d = g.diagnosis().join("\n");
        assert!(
            d.contains(
                "3 frames from system 255 (ingest.autopilot_system_id) but none of ATTITUDE"
            ) && d.contains("3 ATTITUDE frames came from system 1: is that the autopilot?"),
            "{d}"
        );
        // A healthy stream needs no diagnosis.
        let mut enc = crate::replay::AutopilotEncoder::new(1);
        let mut r = Pipeline::new(1, 200.0, 0.5, 0.25);
        for i in 0..50 {
            let mut b = Vec::new();
            enc.encode(10.0 + i as f64 * 0.005, &[1.0; N_CHANNELS], &mut b);
            r.datagram(&b, |_| {}, |_, _, _| {});
        }
        assert!(r.counters.samples > 40);
        assert_eq!(r.diagnosis(), Vec::<String>::new());
    }

    /// Every counter of [`Counters`] is either a rejection kind of [`Reject::ALL`] or one of
    /// the throughput counters: a new rejection counter cannot be left out of the list.
    #[test]
    fn every_rejection_counter_is_in_the_typed_list() {
        let throughput = ["datagrams", "frames", "gaps", "time_jumps", "samples"];
        let c = Counters {
            garbage_bytes: 1,
            bad_signature: 10,
            ..Counters::default()
        };
        let v = serde_json::to_value(c).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        for k in &keys {
            let listed = Reject::ALL.iter().any(|r| r.key() == *k);
            assert!(listed != throughput.contains(k), "{k}: listed {listed}");
        }
        for r in Reject::ALL {
            assert_eq!(v[r.key()].as_u64(), Some(c.rejected(r)), "{}", r.key());
        }
        assert_eq!(c.total_rejected(), 11);
    }
}
