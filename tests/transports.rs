//! The other links: TCP (both directions) and a serial port (a pseudo-terminal), byte streams
//! cut at odd places; a 10x telemetry flood; NAMED_VALUE_FLOAT and SET_MESSAGE_INTERVAL; MAVLink
//! 2 signing both ways.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use damage_monitor::config::Config;
use damage_monitor::daemon::{Daemon, Report};
use damage_monitor::model::shipped_model;
use damage_monitor::replay::{Rates, autopilot_frames, group_by_time, score_frames};
use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec};
use mavlink::dialects::ardupilotmega::MavMessage;

use crate::util::Dir;

fn start(dir: &Dir, listen: &str, tweak: impl FnOnce(&mut Config)) -> Daemon {
    let mut cfg = Config::default();
    cfg.ingest.listen = listen.into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    tweak(&mut cfg);
    Daemon::start(&cfg, Arc::new(shipped_model().unwrap())).unwrap()
}

fn flight_bytes(case: DamageCase, seed: u64) -> Vec<(f64, Vec<u8>)> {
    let f = sim::simulate(&FlightSpec::paper(DesignPoint::from_seed(seed), case))
        .unwrap()
        .flight;
    group_by_time(&autopilot_frames(&f, &Rates::default(), 1, 0.0).unwrap())
}

/// Write the flight in real time, each instant's bytes cut into 37-byte pieces so frames
/// straddle reads.
fn stream_out(w: &mut impl Write, frames: &[(f64, Vec<u8>)]) {
    let start = Instant::now();
    for (t, b) in frames {
        let due = start + Duration::from_secs_f64(*t);
        if let Some(d) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        for piece in b.chunks(37) {
            w.write_all(piece).unwrap();
        }
    }
    w.flush().unwrap();
}

/// Every MAVLink message in `bytes`.
fn messages(bytes: &[u8]) -> Vec<MavMessage> {
    let mut r = mavlink::MavlinkReader::new(bytes);
    let mut out = Vec::new();
    while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
        out.push(m);
    }
    out
}

fn damage_texts(msgs: &[MavMessage]) -> Vec<String> {
    msgs.iter()
        .filter_map(|m| match m {
            MavMessage::STATUSTEXT(s) => Some(
                String::from_utf8_lossy(&s.text[..])
                    .trim_end_matches('\0')
                    .to_string(),
            ),
            _ => None,
        })
        .filter(|t| t.starts_with("DAMAGE"))
        .collect()
}

fn read_all(
    mut r: impl Read + Send + 'static,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut all = Vec::new();
        let mut buf = [0u8; 4096];
        while !stop.load(Ordering::SeqCst) {
            match r.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => all.extend_from_slice(&buf[..n]),
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        all
    })
}

/// Every byte that arrives on `s` until `stop`, datagrams back to back.
fn collect_udp(s: &UdpSocket, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Vec<u8>> {
    let s = s.try_clone().unwrap();
    s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    std::thread::spawn(move || {
        let mut all = Vec::new();
        let mut buf = [0u8; 4096];
        while !stop.load(Ordering::SeqCst) {
            if let Ok((n, _)) = s.recv_from(&mut buf) {
                all.extend_from_slice(&buf[..n]);
            }
        }
        all
    })
}

/// One alert naming `want`, at the very window the telemetry clock alerts on for the same
/// frames (the live scorer shows the rule the same windows however the link bunches them), and
/// no byte lost or rejected.
fn check(r: &Report, want: &str, frames: &[(f64, Vec<u8>)]) {
    assert_eq!(r.alerts.len(), 1, "{r:?}");
    assert_eq!(r.alerts[0].class.name(), want);
    let offline = score_frames(
        frames.iter().map(|f| f.1.as_slice()),
        Arc::new(shipped_model().unwrap()),
        &Config::default(),
    )
    .unwrap();
    assert_eq!(offline.alerts.len(), 1, "{offline:?}");
    // Unless the machine stalled the scorer or ingest for over 8 periods (400 ms), when the
    // oldest windows are dropped and counted: then only the class must agree.
    if r.lagged_windows == 0 {
        assert_eq!(
            (
                offline.alerts[0].class.name(),
                offline.alerts[0].telemetry_t_s
            ),
            (want, r.alerts[0].telemetry_t_s),
            "{r:?}"
        );
    } else {
        eprintln!(
            "{want}: {} windows lagged (a stall of the machine); alert window not compared",
            r.lagged_windows
        );
    }
    let c = &r.ingest;
    assert_eq!(
        (c.truncated, c.bad_crc, c.garbage_bytes),
        (0, 0, 0),
        "{c:?}"
    );
    assert!(c.samples >= 1590, "{c:?}");
}

#[test]
fn tcp_in_and_out_carry_telemetry_in_and_alerts_back() {
    let dir = Dir::new("tcp");
    // tcpin: the daemon listens, the "autopilot" connects.
    let d_in = start(&dir, "tcpin:127.0.0.1:0", |_| {});
    let addr = d_in.local_addr();
    // tcpout: the "autopilot" (SITL) listens, the daemon connects.
    let server = TcpListener::bind("127.0.0.1:0").unwrap();
    let dir2 = Dir::new("tcpout");
    let d_out = start(
        &dir2,
        &format!("tcpout:{}", server.local_addr().unwrap()),
        |_| {},
    );
    let a = std::thread::spawn(move || {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let rx = read_all(s.try_clone().unwrap(), stop.clone());
        stream_out(&mut s, &flight_bytes(DamageCase::Tail, 51));
        std::thread::sleep(Duration::from_millis(300));
        stop.store(true, Ordering::SeqCst);
        rx.join().unwrap()
    });
    let b = std::thread::spawn(move || {
        let (mut s, _) = server.accept().unwrap();
        s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let rx = read_all(s.try_clone().unwrap(), stop.clone());
        stream_out(&mut s, &flight_bytes(DamageCase::Elevator, 52));
        std::thread::sleep(Duration::from_millis(300));
        stop.store(true, Ordering::SeqCst);
        rx.join().unwrap()
    });
    let (back_in, back_out) = (a.join().unwrap(), b.join().unwrap());
    let (r_in, r_out) = (d_in.stop(), d_out.stop());
    check(&r_in, "tail", &flight_bytes(DamageCase::Tail, 51));
    check(&r_out, "elevator", &flight_bytes(DamageCase::Elevator, 52));
    // One connection each while the flight streamed (the tcpout daemon may reconnect once more
    // after the test's server closes its end, before the server socket goes).
    assert_eq!(r_in.link_connections, 1, "{r_in:?}");
    assert!((1..=2).contains(&r_out.link_connections), "{r_out:?}");
    let (m_in, m_out) = (messages(&back_in), messages(&back_out));
    assert!(
        damage_texts(&m_in)
            .iter()
            .any(|t| t.starts_with("DAMAGE tail")),
        "{m_in:?}"
    );
    assert!(
        damage_texts(&m_out)
            .iter()
            .any(|t| t.starts_with("DAMAGE elevator"))
    );
    assert!(m_in.iter().any(|m| matches!(m, MavMessage::HEARTBEAT(_))));
}

#[test]
fn a_serial_port_carries_telemetry_in_and_alerts_back() {
    let dir = Dir::new("serial");
    let (mut master, slave) = serialport::TTYPort::pair().expect("a pseudo-terminal");
    let path = serialport::SerialPort::name(&slave).unwrap();
    drop(slave);
    let d = start(&dir, &format!("serial:{path}:115200"), |_| {});
    let stop = Arc::new(AtomicBool::new(false));
    let rx = read_all(master.try_clone_native().unwrap(), stop.clone());
    stream_out(&mut master, &flight_bytes(DamageCase::Rudder, 53));
    std::thread::sleep(Duration::from_millis(300));
    let r = d.stop();
    stop.store(true, Ordering::SeqCst);
    let back = rx.join().unwrap();
    check(&r, "rudder", &flight_bytes(DamageCase::Rudder, 53));
    assert!(
        damage_texts(&messages(&back))
            .iter()
            .any(|t| t.starts_with("DAMAGE rudder"))
    );
}

/// Every datagram ten times over (2000 datagrams a second): the duplicates are counted, the
/// ring keeps up, the alert is the right one, once.
#[test]
fn a_10x_flood_of_duplicates_is_counted_and_changes_nothing() {
    let dir = Dir::new("flood");
    let d = start(&dir, "udpin:127.0.0.1:0", |_| {});
    let to = d.local_addr();
    let frames = flight_bytes(DamageCase::Wing, 54);
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let start = Instant::now();
    for (t, b) in &frames {
        for k in 0..10 {
            let due = start + Duration::from_secs_f64(t + k as f64 * 0.0005);
            if let Some(w) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(w);
            }
            s.send_to(b, to).unwrap();
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let r = d.stop();
    check(&r, "wing", &frames);
    assert_eq!(r.ingest.datagrams, 10 * frames.len() as u64);
    assert_eq!(r.ingest.out_of_order, 9 * 1601, "{:?}", r.ingest);
    assert_eq!(r.ring_drops, 0);
    assert_eq!(r.overruns, 0);
}

#[test]
fn probabilities_and_message_rate_requests_go_out_when_configured() {
    let dir = Dir::new("nvf");
    let d = start(&dir, "udpin:127.0.0.1:0", |c| {
        c.alerts.named_value_float = true;
        c.ingest.request_message_rate_hz = 50.0;
    });
    let to = d.local_addr();
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let rx = collect_udp(&s, stop.clone());
    let start = Instant::now();
    for (t, b) in flight_bytes(DamageCase::Nominal, 55).iter().take(1400) {
        let due = start + Duration::from_secs_f64(*t);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        s.send_to(b, to).unwrap();
    }
    std::thread::sleep(Duration::from_millis(200));
    let r = d.stop();
    stop.store(true, Ordering::SeqCst);
    let msgs = messages(&rx.join().unwrap());
    assert!(r.alerts.is_empty());
    let nvf: Vec<_> = msgs
        .iter()
        .filter_map(|m| match m {
            MavMessage::NAMED_VALUE_FLOAT(v) => Some(v),
            _ => None,
        })
        .collect();
    // Six per scored tick (the window fills at 5 s; the flight is 7 s long here).
    assert!(nvf.len() >= 6 * 30, "{}", nvf.len());
    let first = String::from_utf8_lossy(&nvf[0].name[..])
        .trim_end_matches('\0')
        .to_string();
    assert_eq!(first, "dm_nominal");
    assert!(nvf.iter().all(|v| (0.0..=1.0).contains(&v.value)));
    let asks: Vec<_> = msgs
        .iter()
        .filter_map(|m| match m {
            MavMessage::COMMAND_LONG(c) => Some(c),
            _ => None,
        })
        .collect();
    assert_eq!(asks.len(), 6, "{asks:?}");
    assert!(asks.iter().all(|c| c.command
        == mavlink::dialects::ardupilotmega::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
        && c.target_system == 1));
    // The telemetry at the configured 50 Hz, the wind estimates (ArduPilot's WIND, PX4's
    // WIND_COV) at 2 Hz.
    let mut ids: Vec<(u32, u32)> = asks
        .iter()
        .map(|c| (c.param1 as u32, c.param2 as u32))
        .collect();
    ids.sort_unstable();
    assert_eq!(
        ids,
        vec![
            (30, 20_000),
            (33, 20_000),
            (74, 20_000),
            (168, 500_000),
            (231, 500_000),
            (11020, 20_000)
        ]
    );
}

/// MAVLink 2 signing both ways: a signed autopilot stream (with an unsigned copy of every
/// hundredth instant mixed in) gives the right alert; every frame the daemon sends back is
/// signed and verifies with the key, and with no other key.
#[test]
fn with_signing_telemetry_must_be_signed_and_every_frame_sent_is() {
    use std::os::unix::fs::PermissionsExt;
    let dir = Dir::new("signed");
    let key = [0x3c_u8; 32];
    let key_file = dir.join("signing.key");
    std::fs::write(&key_file, format!("{}\n", "3c".repeat(32))).unwrap();
    std::fs::set_permissions(&key_file, std::fs::Permissions::from_mode(0o600)).unwrap();
    let kf = key_file.clone();
    let d = start(&dir, "udpin:127.0.0.1:0", move |c| {
        c.ingest.signing_key_file = Some(kf);
    });
    let to = d.local_addr();
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let rx = collect_udp(&s, stop.clone());
    // The autopilot signs with the shared key (link id 1).
    let signer =
        mavlink::SigningData::from_config(mavlink::SigningConfig::new(key, 1, true, false));
    let start = Instant::now();
    let mut unsigned_sent = 0u64;
    for (i, (t, b)) in flight_bytes(DamageCase::Rudder, 41).iter().enumerate() {
        let mut signed = Vec::new();
        let mut r = mavlink::MavlinkReader::new(&b[..]);
        while let Ok((h, m)) = r.read_any_message::<MavMessage>() {
            mavlink::write_versioned_msg_signed(
                &mut signed,
                mavlink::MavlinkVersion::V2,
                h,
                &m,
                Some(&signer),
            )
            .unwrap();
        }
        let due = start + Duration::from_secs_f64(*t);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        s.send_to(&signed, to).unwrap();
        if i % 100 == 7 {
            s.send_to(b, to).unwrap();
            unsigned_sent += messages(b).len() as u64;
        }
    }
    std::thread::sleep(Duration::from_millis(1200));
    let r = d.stop();
    stop.store(true, Ordering::SeqCst);
    let back = rx.join().unwrap();
    check(&r, "rudder", &flight_bytes(DamageCase::Rudder, 41));
    assert_eq!(r.ingest.unsigned, unsigned_sent, "{:?}", r.ingest);
    assert_eq!(r.ingest.bad_signature, 0, "{:?}", r.ingest);
    // What came back: HEARTBEATs, the state changes and the damage alert, all signed.
    let verify = |k: [u8; 32]| {
        let v = mavlink::SigningData::from_config(mavlink::SigningConfig::new(k, 0, false, false));
        let mut c = damage_monitor::ingest::Counters::default();
        let mut msgs = Vec::new();
        damage_monitor::ingest::split_frames_signed(
            &back,
            false,
            1,
            Some(&v),
            &mut c,
            |_, _, m| msgs.push(m),
        );
        (msgs, c)
    };
    let (msgs, c) = verify(key);
    assert_eq!((c.unsigned, c.bad_signature), (0, 0), "{c:?}");
    assert!(
        msgs.iter()
            .filter(|m| matches!(m, MavMessage::HEARTBEAT(_)))
            .count()
            >= 5,
        "{msgs:?}"
    );
    let texts = damage_texts(&msgs);
    assert!(
        !texts.is_empty() && texts.iter().all(|t| t.starts_with("DAMAGE rudder p=")),
        "{texts:?}"
    );
    let (none, c) = verify([0x01; 32]);
    assert!(
        none.is_empty() && c.bad_signature == msgs.len() as u64,
        "{c:?}"
    );
}
