//! Recorded and simulated flights as an autopilot would send them: the 13 channels of a sample
//! encoded as the MAVLink messages ingest reads (ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD,
//! AOA_SSA), and a real-time sender that paces a flight onto a UDP socket on an absolute
//! schedule.

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{
    AOA_SSA_DATA, ATTITUDE_DATA, GLOBAL_POSITION_INT_DATA, MavMessage, VFR_HUD_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};

use crate::telemetry::{Channel, Flight, Sample};

/// Encodes samples as an autopilot's MAVLink 2 stream.
#[derive(Debug, Clone)]
pub struct AutopilotEncoder {
    /// System id the frames carry.
    pub system_id: u8,
    seq: u8,
}

impl AutopilotEncoder {
    /// An encoder for system `system_id` (component 1, the autopilot).
    pub fn new(system_id: u8) -> AutopilotEncoder {
        AutopilotEncoder { system_id, seq: 0 }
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
        let ms = (t_s * 1000.0).round().max(0.0) as u32;
        let c = |ch: Channel| s[ch.index()];
        // Ground velocity from the airspeed and flight-path angle along the heading (the
        // sample carries no ground speed; only the flight-path angle is read back).
        let v = c(Channel::Eas) * 0.514_444 * 100.0;
        let (g, psi) = (c(Channel::Gamma).to_radians(), c(Channel::Yaw).to_radians());
        let vh = v * g.cos();
        self.frame(
            &MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms: ms,
                lat: (c(Channel::Latitude) * 1e7).round() as i32,
                lon: (c(Channel::Longitude) * 1e7).round() as i32,
                alt: (c(Channel::Altitude) * 0.3048 * 1000.0).round() as i32,
                relative_alt: 0,
                vx: (vh * psi.cos()).round().clamp(-32767.0, 32767.0) as i16,
                vy: (vh * psi.sin()).round().clamp(-32767.0, 32767.0) as i16,
                vz: (-v * g.sin()).round().clamp(-32767.0, 32767.0) as i16,
                hdg: (c(Channel::Yaw) * 100.0).round().clamp(0.0, 35999.0) as u16,
            }),
            out,
        );
        self.frame(
            &MavMessage::VFR_HUD(VFR_HUD_DATA {
                airspeed: (c(Channel::Eas) * 0.514_444) as f32,
                groundspeed: (c(Channel::Eas) * 0.514_444) as f32,
                alt: (c(Channel::Altitude) * 0.3048) as f32,
                climb: 0.0,
                heading: c(Channel::Yaw).round() as i16,
                throttle: 0,
            }),
            out,
        );
        self.frame(
            &MavMessage::AOA_SSA(AOA_SSA_DATA {
                time_usec: (t_s * 1e6).round().max(0.0) as u64,
                AOA: c(Channel::Alpha) as f32,
                SSA: c(Channel::Beta) as f32,
            }),
            out,
        );
        let r = |x: f64| x.to_radians() as f32;
        let yaw = c(Channel::Yaw);
        self.frame(
            &MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                roll: r(c(Channel::Roll)),
                pitch: r(c(Channel::Pitch)),
                yaw: r(if yaw > 180.0 { yaw - 360.0 } else { yaw }),
                rollspeed: r(c(Channel::P)),
                pitchspeed: r(c(Channel::Q)),
                yawspeed: r(c(Channel::R)),
            }),
            out,
        );
    }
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

/// Send `flight` to `to` paced by its timestamps on an absolute schedule (no drift). Returns
/// the datagrams sent.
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
    for (i, s) in flight.samples.iter().enumerate().step_by(every.max(1)) {
        let t = flight.time_s(i);
        let due = start + Duration::from_secs_f64(((t - flight.t0_s) / speed).max(0.0));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        buf.clear();
        match format {
            WireFormat::Mavlink => encoder.encode(t + t_offset_s, s, &mut buf),
            WireFormat::Native => {
                buf.extend_from_slice(&crate::ingest::encode_native(t + t_offset_s, s))
            }
        }
        socket.send_to(&buf, to)?;
        sent += 1;
    }
    Ok(sent)
}

#[cfg(test)]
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
        for c in Channel::ALL {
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
