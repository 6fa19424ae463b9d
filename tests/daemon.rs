//! The daemon end to end on ephemeral loopback ports: simulated flights streamed as MAVLink in
//! real time, alerts read back from the wire with the mavlink crate's own reader and from the
//! alert log.

use std::net::UdpSocket;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use damage_monitor::config::Config;
use damage_monitor::daemon::{Daemon, Report};
use damage_monitor::model::shipped_model;
use damage_monitor::replay::{AutopilotEncoder, Pacing, WireFormat, send_flight};
use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec};
use mavlink::dialects::ardupilotmega::{MavMessage, MavSeverity};

use crate::util::Dir;

struct Outcome {
    report: Report,
    log: Vec<serde_json::Value>,
    statustext: Vec<(MavSeverity, String)>,
    onset_unix_s: f64,
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// Start a daemon, stream one flight of `case` to it in real time, stop it.
fn fly(case: DamageCase, seed: u64, format: WireFormat) -> Outcome {
    let dir = Dir::new(&format!("daemon-{}", case.name()));
    let mut cfg = Config::default();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    let model = Arc::new(shipped_model().unwrap());
    let d = Daemon::start(&cfg, model).unwrap();
    let to = d.local_addr();
    let f = sim::simulate(&FlightSpec::paper(DesignPoint::from_seed(seed), case))
        .unwrap()
        .flight;
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(5)))
        .unwrap();
    // Listen for the daemon's frames on the same socket while sending.
    let rx = sock.try_clone().unwrap();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let listener = std::thread::spawn(move || {
        let mut frames = Vec::new();
        let mut buf = [0u8; 1024];
        while !stop2.load(std::sync::atomic::Ordering::SeqCst) {
            if let Ok((n, _)) = rx.recv_from(&mut buf) {
                frames.push(buf[..n].to_vec());
            }
        }
        frames
    });
    let start = unix_now();
    // Every sample (200 Hz) as an autopilot streaming at 200 Hz would.
    let sent = send_flight(
        &sock,
        to,
        &f,
        format,
        Pacing {
            every: 1,
            speed: 1.0,
            t_offset_s: 100.0,
        },
        &mut AutopilotEncoder::new(1),
    )
    .unwrap();
    assert_eq!(sent, 1601);
    std::thread::sleep(Duration::from_millis(300));
    let report = d.stop();
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let frames = listener.join().unwrap();
    let mut statustext = Vec::new();
    for fr in frames {
        let mut r = mavlink::MavlinkReader::new(&fr[..]);
        while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
            if let MavMessage::STATUSTEXT(s) = m {
                statustext.push((
                    s.severity,
                    s.text
                        .to_str()
                        .unwrap_or("")
                        .trim_end_matches('\0')
                        .to_string(),
                ));
            }
        }
    }
    let log = std::fs::read_to_string(dir.join("alerts.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    Outcome {
        report,
        log,
        statustext,
        onset_unix_s: start + 5.0,
    }
}

#[test]
fn every_damage_class_streamed_as_mavlink_gives_one_latched_alert_within_a_second_and_nominal_none()
{
    let t0 = Instant::now();
    let handles: Vec<_> = DamageCase::ALL
        .into_iter()
        .map(|c| std::thread::spawn(move || (c, fly(c, 21, WireFormat::Mavlink))))
        .collect();
    for h in handles {
        let (c, o) = h.join().unwrap();
        let r = &o.report;
        assert_eq!(r.ring_drops, 0, "{c}: {r:?}");
        assert_eq!(
            r.ingest.bad_crc + r.ingest.truncated + r.ingest.garbage_bytes,
            0,
            "{c}: {r:?}"
        );
        assert!(r.ingest.samples >= 1590, "{c}: {r:?}");
        let damage: Vec<_> = o.log.iter().filter(|v| v["kind"] == "damage").collect();
        if c == DamageCase::Nominal {
            assert!(damage.is_empty(), "nominal flight alerted: {damage:?}");
            assert_eq!(r.damage_alerts, 0);
            continue;
        }
        assert_eq!(damage.len(), 1, "{c}: {:?}", o.log);
        assert_eq!(damage[0]["class"], c.name(), "{c}");
        let at = damage[0]["time_unix_s"].as_f64().unwrap();
        assert!(
            at > o.onset_unix_s && at - o.onset_unix_s < 1.0,
            "{c}: alert {:.3} s after onset",
            at - o.onset_unix_s
        );
        // A MAVLink reader we did not write sees the CRITICAL STATUSTEXT naming the class.
        let crit: Vec<_> = o
            .statustext
            .iter()
            .filter(|(s, _)| *s == MavSeverity::MAV_SEVERITY_CRITICAL)
            .collect();
        assert!(!crit.is_empty(), "{c}: {:?}", o.statustext);
        assert!(
            crit[0].1.starts_with(&format!("DAMAGE {} p=", c.name())),
            "{c}: {:?}",
            crit[0]
        );
        assert_eq!(r.overruns, 0, "{c}: {r:?}");
    }
    assert!(t0.elapsed() < Duration::from_secs(30));
}

#[test]
fn the_native_replay_stream_is_scored_too() {
    let o = fly(DamageCase::Tail, 22, WireFormat::Native);
    let damage: Vec<_> = o.log.iter().filter(|v| v["kind"] == "damage").collect();
    assert_eq!(damage.len(), 1, "{:?}", o.log);
    assert_eq!(damage[0]["class"], "tail");
    assert_eq!(o.report.ingest.bad_native, 0);
}

#[test]
fn hostile_input_is_counted_and_never_crashes_or_false_alarms() {
    let dir = Dir::new("daemon-hostile");
    let mut cfg = Config::default();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    let d = Daemon::start(&cfg, Arc::new(shipped_model().unwrap())).unwrap();
    let to = d.local_addr();
    let f = sim::simulate(&FlightSpec::paper(
        DesignPoint::from_seed(23),
        DamageCase::Nominal,
    ))
    .unwrap()
    .flight;
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut enc = AutopilotEncoder::new(1);
    let mut wrong = AutopilotEncoder::new(7);
    let start = Instant::now();
    let mut buf = Vec::new();
    for (i, s) in f.samples.iter().enumerate() {
        let due = start + Duration::from_secs_f64(f.time_s(i));
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        buf.clear();
        enc.encode(f.time_s(i), s, &mut buf);
        sock.send_to(&buf, to).unwrap();
        match i % 10 {
            // Garbage.
            1 => drop(sock.send_to(b"\x00\x01garbage\xfd\x09", to)),
            // A truncated frame and a frame with a bad CRC.
            2 => {
                drop(sock.send_to(&buf[..buf.len() / 2], to));
                let mut bad = buf.clone();
                let n = bad.len();
                bad[n - 5] ^= 0x5a;
                drop(sock.send_to(&bad, to));
            }
            // The same sample again (duplicate), and an older one (out of order).
            3 => {
                drop(sock.send_to(&buf, to));
                let mut old = Vec::new();
                enc.encode(
                    f.time_s(i.saturating_sub(5)),
                    &f.samples[i.saturating_sub(5)],
                    &mut old,
                );
                drop(sock.send_to(&old, to));
            }
            // Another system's telemetry, wildly different.
            4 => {
                let mut other = Vec::new();
                let mut s2 = *s;
                s2[damage_monitor::telemetry::Channel::Roll.index()] = -120.0;
                wrong.encode(f.time_s(i), &s2, &mut other);
                drop(sock.send_to(&other, to));
            }
            // NaN fields.
            5 => {
                let mut s2 = *s;
                s2[damage_monitor::telemetry::Channel::Eas.index()] = f64::NAN;
                let mut nan = Vec::new();
                AutopilotEncoder::new(1).encode(f.time_s(i), &s2, &mut nan);
                drop(sock.send_to(&nan, to));
            }
            _ => {}
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let r = d.stop();
    let log = std::fs::read_to_string(dir.join("alerts.jsonl")).unwrap_or_default();
    assert!(
        !log.contains("\"damage\""),
        "false alarm under hostile input: {log}"
    );
    assert_eq!(r.damage_alerts, 0);
    assert!(r.ingest.garbage_bytes > 0, "{r:?}");
    assert!(r.ingest.truncated > 0, "{r:?}");
    assert!(r.ingest.bad_crc > 0, "{r:?}");
    assert!(r.ingest.wrong_system > 0, "{r:?}");
    assert!(r.ingest.non_finite > 0, "{r:?}");
    assert!(r.ingest.out_of_order > 0, "{r:?}");
    // The genuine stream still got through and was scored.
    assert!(r.ingest.samples >= 1590, "{r:?}");
    assert_eq!(
        r.state,
        Some(damage_monitor::scorer::MonitorState::Monitoring),
        "{r:?}"
    );
}
