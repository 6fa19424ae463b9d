//! Recorded flights: .tlog written by the simulator, replayed over UDP into the daemon on both
//! clocks, recorded by the daemon, scored offline; and the alert log surviving a kill -9.
#![cfg_attr(not(feature = "sim"), allow(unused_imports, dead_code))]

use std::io::Read;
use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use damage_monitor::config::{Clock, Config};
use damage_monitor::daemon::{Daemon, Report};
use damage_monitor::model::Model;
use damage_monitor::model::anytime_model as default_model;
use damage_monitor::replay::{self, OfflineAlert, Rates};
use damage_monitor::tlog;

use crate::util::{Dir, run, stderr, stdout};

const BIN: &str = env!("CARGO_BIN_EXE_damage-monitor");

fn daemon(dir: &Dir, clock: Clock, record: bool) -> Daemon {
    let mut cfg = Config::default();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    cfg.scorer.clock = clock;
    if record {
        cfg.record.path = Some(dir.join("ingest.tlog"));
    }
    Daemon::start_choosing(&cfg, default_models()).unwrap()
}

/// The daemon's embedded defaults, in its order (the flight model, the anytime model, the 10 Hz
/// flight model).
fn default_models() -> Vec<Arc<Model>> {
    damage_monitor::model::load_set(None, &[])
        .unwrap()
        .into_iter()
        .map(|(m, _)| Arc::new(m))
        .collect()
}

/// `sim` a closed-loop flight of 40 s losing its left wingtip at 20 s (design seed 5) into
/// `out`: a .tlog with ATTITUDE at 50 Hz, or a 50 Hz .csv; with `extra` options.
#[cfg(feature = "sim")]
fn closed_loop_wing_loss(out: &std::path::Path, extra: &[&str]) {
    closed_loop_loss("wing", out, extra);
}

/// [`closed_loop_wing_loss`] for any class (`nominal`: no damage).
#[cfg(feature = "sim")]
fn closed_loop_loss(class: &str, out: &std::path::Path, extra: &[&str]) {
    closed_loop_loss_at(class, out, "50", extra)
}

/// Seed 5's `class` loss in MIL light turbulence with sensor noise, every message at `hz`, sent
/// the `autopilot` way (ArduPilot's with AOA_SSA left out) into a .tlog in `dir`.
#[cfg(feature = "sim")]
fn light_air_loss(dir: &Dir, class: &str, autopilot: &str, hz: &str) -> std::path::PathBuf {
    let tl = dir.join(&format!("{class}-{autopilot}.tlog"));
    let mut args = vec![
        "--turbulence",
        "light",
        "--sensor-noise",
        "--autopilot",
        autopilot,
    ];
    if autopilot == "ardupilot" {
        args.extend(["--air-data-hz", "0"]);
    }
    closed_loop_loss_at(class, &tl, hz, &args);
    tl
}

/// [`closed_loop_loss`] with every message at `hz` (a .tlog).
#[cfg(feature = "sim")]
fn closed_loop_loss_at(class: &str, out: &std::path::Path, hz: &str, extra: &[&str]) {
    let csv = out.extension().is_some_and(|e| e == "csv");
    let mut args = vec![
        "sim",
        "--scenario",
        "closed-loop",
        "--damage",
        class,
        "--seed",
        "5",
        "--duration-s",
        "40",
        "--onset-s",
        "20",
    ];
    if csv {
        args.extend(["--rate-hz", "50", "--out", out.to_str().unwrap()]);
    } else {
        args.extend(["--attitude-hz", hz, "--tlog", out.to_str().unwrap()]);
    }
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "{}", stderr(&o));
}

fn replay_into(file: &std::path::Path, d: &Daemon, speed: &str) -> String {
    let to = format!("udpout:{}", d.local_addr());
    let o = run(&[
        "replay",
        file.to_str().unwrap(),
        "--to",
        &to,
        "--speed",
        speed,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    stdout(&o)
}

#[cfg(feature = "sim")]
fn offline(file: &std::path::Path) -> Vec<OfflineAlert> {
    let rec = replay::read_recording(file, 1, &Rates::default()).unwrap();
    replay::score_frames_choosing(
        rec.frames.iter().map(|f| f.1.as_slice()),
        &default_models(),
        &Config::default(),
    )
    .unwrap()
    .alerts
}

fn settle_and_stop(d: Daemon) -> Report {
    std::thread::sleep(Duration::from_millis(300));
    d.stop()
}

#[test]
#[cfg(feature = "sim")]
fn a_replayed_tlog_gets_the_offline_decision_on_both_clocks_and_its_recording_too() {
    let dir = Dir::new("replay");
    let tl = dir.join("wing.tlog");
    // 12 s flight, damage at 7 s, as an autopilot sends it (HEARTBEAT, four messages and
    // SERVO_OUTPUT_RAW at 200 Hz).
    let o = run(&[
        "sim",
        "--damage",
        "wing",
        "--seed",
        "31",
        "--duration-s",
        "12",
        "--onset-s",
        "7",
        "--tlog",
        tl.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let t = tlog::read(&tl).unwrap();
    assert_eq!(t.truncated_tail_bytes, 0);
    // 2401 samples x 5 messages + 13 heartbeats.
    assert_eq!(t.frames.len(), 2401 * 5 + 13);
    let want = offline(&tl);
    assert_eq!(want.len(), 1, "{want:?}");
    assert_eq!(want[0].class.name(), "wing");
    assert!(want[0].telemetry_t_s > 7.0 && want[0].telemetry_t_s < 7.5);
    // The CLI's offline score says the same.
    let o = run(&["score", tl.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["alerts"][0]["class"], "wing");
    assert_eq!(
        v["alerts"][0]["telemetry_t_s"].as_f64(),
        Some(want[0].telemetry_t_s)
    );

    // Wall clock, real time, recording what it ingests.
    let d = daemon(&dir, Clock::Wall, true);
    let out = replay_into(&tl, &d, "1");
    assert!(out.contains(&format!("sent {}", t.frames.len())), "{out}");
    let r = settle_and_stop(d);
    assert_eq!(r.ingest.datagrams as usize, t.frames.len());
    assert_eq!(r.alerts.len(), 1, "{r:?}");
    assert_eq!(r.alerts[0].class.name(), "wing");
    let dt = (r.alerts[0].telemetry_t_s - want[0].telemetry_t_s).abs();
    assert!(
        dt <= 0.05 + 1e-6,
        "wall {} vs offline {}",
        r.alerts[0].telemetry_t_s,
        want[0].telemetry_t_s
    );
    // The recording holds every frame, and scores exactly as the original.
    assert_eq!(r.recorded_frames as usize, t.frames.len());
    let recorded = tlog::read(&dir.join("ingest.tlog")).unwrap();
    assert_eq!(recorded.frames.len(), t.frames.len());
    assert!(
        recorded
            .frames
            .iter()
            .zip(&t.frames)
            .all(|(a, b)| a.1 == b.1)
    );
    assert_eq!(offline(&dir.join("ingest.tlog")), want);

    // Telemetry clock, 10x real time: exactly the offline decision.
    std::fs::remove_file(dir.join("alerts.jsonl")).unwrap();
    let d = daemon(&dir, Clock::Telemetry, false);
    let started = Instant::now();
    replay_into(&tl, &d, "10");
    assert!(started.elapsed() < Duration::from_secs(4));
    let r = settle_and_stop(d);
    assert_eq!(
        (r.ring_drops, r.ingest.datagrams as usize),
        (0, t.frames.len())
    );
    assert_eq!(r.alerts.len(), 1);
    assert_eq!(r.alerts[0].class.name(), "wing");
    assert!((r.alerts[0].telemetry_t_s - want[0].telemetry_t_s).abs() < 1e-9);
    let log = std::fs::read_to_string(dir.join("alerts.jsonl")).unwrap();
    assert!(log.contains("\"class\":\"wing\""), "{log}");
}

#[test]
#[cfg(feature = "sim")]
fn a_csv_flight_replays_and_a_looping_replay_restarts_the_monitor_each_pass() {
    let dir = Dir::new("replay-loop");
    let csv = dir.join("tail.csv");
    let o = run(&[
        "sim",
        "--damage",
        "tail",
        "--seed",
        "8",
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let d = daemon(&dir, Clock::Telemetry, false);
    let mut child = Command::new(BIN)
        .args([
            "replay",
            csv.to_str().unwrap(),
            "--to",
            &format!("udpout:{}", d.local_addr()),
            "--speed",
            "16",
            "--loop",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Three passes of an 8 s flight at 16x: about 1.5 s.
    std::thread::sleep(Duration::from_millis(1700));
    let _ = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(err.contains("pass 2 done"), "{err}");
    let r = settle_and_stop(d);
    // Each pass starts again at t = 0: a time jump, a fresh window, a fresh alert.
    assert!(r.ingest.time_jumps >= 2, "{r:?}");
    assert!(r.alerts.len() >= 2, "{r:?}");
    assert!(r.alerts.iter().all(|a| a.class.name() == "tail"), "{r:?}");
    // One alert per pass; the pass cut short by the interrupt may not have reached its onset.
    let (a, j) = (r.alerts.len() as u64, r.ingest.time_jumps);
    assert!(a == j || a == j + 1, "{a} alerts, {j} time jumps");
}

#[test]
#[cfg(feature = "sim")]
fn bad_recordings_are_refused_naming_the_file_and_a_cut_tail_is_a_warning() {
    let dir = Dir::new("replay-bad");
    let junk = dir.join("junk.tlog");
    std::fs::write(
        &junk,
        b"\x00\x00\x00\x00\x00\x00\x00\x01this is not mavlink",
    )
    .unwrap();
    for cmd in ["replay", "score"] {
        let mut args = vec![cmd, junk.to_str().unwrap()];
        if cmd == "replay" {
            args.extend(["--to", "udpout:127.0.0.1:9"]);
        }
        let o = run(&args);
        assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
        assert!(
            stderr(&o).contains("junk.tlog") && stderr(&o).contains("byte 8"),
            "{}",
            stderr(&o)
        );
    }
    let o = run(&[
        "replay",
        junk.to_str().unwrap(),
        "--to",
        "tcpout:127.0.0.1:9",
    ]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("udpout"), "{}", stderr(&o));
    // A recording cut off mid-frame (a crash) still replays, with a warning.
    let tl = dir.join("cut.tlog");
    let o = run(&["sim", "--duration-s", "1", "--tlog", tl.to_str().unwrap()]);
    assert!(o.status.success());
    let mut b = std::fs::read(&tl).unwrap();
    b.truncate(b.len() - 7);
    std::fs::write(&tl, &b).unwrap();
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    let o = run(&[
        "replay",
        tl.to_str().unwrap(),
        "--to",
        &format!("udpout:{}", sink.local_addr().unwrap()),
        "--speed",
        "100",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("hold no whole record"),
        "{}",
        stderr(&o)
    );
}

/// An autopilot's own uneven rates (ATTITUDE 50 Hz, position 5 Hz, airspeed 10 Hz, air data
/// 25 Hz): scored to a reported state, no crash; too slow a position stream is reported stale.
#[test]
#[cfg(feature = "sim")]
fn uneven_message_rates_end_in_a_reported_state() {
    let dir = Dir::new("uneven");
    let tl = dir.join("uneven.tlog");
    let o = run(&[
        "sim",
        "--damage",
        "elevator",
        "--seed",
        "12",
        "--duration-s",
        "12",
        "--onset-s",
        "8",
        "--attitude-hz",
        "50",
        "--position-hz",
        "5",
        "--airspeed-hz",
        "10",
        "--air-data-hz",
        "25",
        "--tlog",
        tl.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["score", tl.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v["final_state"].is_string(), "{v}");
    assert!(v["ingest"]["samples"].as_u64().unwrap() > 1000, "{v}");
    // Position at 1 Hz is older than stale_s (0.5 s) most of the time: samples are dropped as
    // stale and counted, the monitor never leaves warm-up, and nothing is alerted.
    let slow = dir.join("slow.tlog");
    let o = run(&[
        "sim",
        "--seed",
        "12",
        "--duration-s",
        "12",
        "--position-hz",
        "1",
        "--tlog",
        slow.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["score", slow.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v["stale_samples"].as_u64().unwrap() > 1000, "{v}");
    assert!(v["alerts"].as_array().unwrap().is_empty());
    assert_ne!(v["final_state"], "Monitoring", "{v}");
    assert_ne!(v["final_state"], "Alert", "{v}");
    // A rate that does not divide the flight's is refused, naming it.
    let o = run(&[
        "sim",
        "--attitude-hz",
        "30",
        "--tlog",
        slow.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("ATTITUDE rate 30"), "{}", stderr(&o));
}

/// A real autopilot's telemetry (tests/data/README.md): ArduPilot at its own uneven rates,
/// `time_boot_ms` jumping, a ground station's frames mixed in, and no AOA_SSA. Offline and
/// replayed live into the daemon, the air data are derived (no AOA_SSA, no WIND: still air,
/// which the diagnosis says); its samples are refused as a submarine's (its HEARTBEAT), and
/// the 4 Hz ATTITUDE is named too slow for the models, with the rate each needs: DEGRADED,
/// nothing alerted, every frame accounted for.
#[test]
fn a_real_ardupilot_log_derives_its_air_data_and_is_refused_as_too_slow() {
    let log = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/ardupilot-mavproxy.tlog"
    );
    let o = run(&["score", log, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    for s in ["Monitoring", "Alert"] {
        assert_ne!(v["final_state"], s, "{v}");
        assert!(
            v["states"]
                .as_array()
                .unwrap()
                .iter()
                .all(|x| x["state"] != s),
            "{v}"
        );
    }
    assert!(v["alerts"].as_array().unwrap().is_empty(), "{v}");
    assert_eq!(v["ingest"]["frames"], 1426, "{v}");
    // The ground station's PARAM_REQUEST_READ etc. (system 255) are not the autopilot's.
    assert_eq!(v["ingest"]["wrong_system"], 290, "{v}");
    assert_eq!(v["ingest"]["bad_crc"], 0, "{v}");
    assert_eq!(v["health"]["count"][0], 36, "{v}");
    assert_eq!(v["air_data"]["source"], "derived", "{v}");
    assert!(v["air_data"]["wind"].is_null(), "{v}");
    assert_eq!(v["ingest"]["samples"], 0, "{v}");
    // Every ATTITUDE that made a sample was refused, as a submarine's before its rate is
    // judged (36 arrived, 3 stale or starting, the first passes with no interval measured
    // yet).
    assert_eq!(v["wingless_samples"], 32, "{v}");
    assert_eq!(v["too_slow_samples"], 0, "{v}");
    // It fits no embedded model: the first (the flight model) is chosen and says what it
    // needs, and each model's need is named.
    assert_eq!(v["model_in_use"], 0, "{v}");
    let diag = v["diagnosis"].to_string();
    assert!(!diag.contains("AOA_SSA"), "{diag}");
    assert!(
        diag.contains("ATTITUDE at 4.0 Hz")
            && diag.contains("needs it at 25 Hz or more")
            && diag.contains("SRn_EXTRA1"),
        "{diag}"
    );
    assert!(
        diag.contains("fits none of the 3 models")
            && diag.contains("model 0 needs ATTITUDE and SERVO_OUTPUT_RAW at 25 Hz or more")
            && diag.contains("model 1 needs ATTITUDE at 50 Hz or more")
            && diag.contains("model 2 needs ATTITUDE and SERVO_OUTPUT_RAW at 10 Hz or more"),
        "{diag}"
    );
    // And it is no aircraft: its HEARTBEAT says a submarine (ArduSub, tests/data/README.md).
    assert!(
        diag.contains("the vehicle is not an aircraft on wings (MAV_TYPE 12; 32 samples refused)"),
        "{diag}"
    );
    assert!(
        diag.contains("no WIND (ArduPilot) or WIND_COV (PX4)"),
        "{diag}"
    );
    // The human-readable report says the same.
    let o = run(&["score", log]);
    let out = stdout(&o);
    assert!(
        out.contains("air data: derived") && out.contains("needs it at 25 Hz"),
        "{out}"
    );

    // Replayed live at 4x into the wall-clock daemon.
    let dir = Dir::new("ardupilot");
    // Set to the ground station's id, the diagnosis counts its frames and names the system
    // that sends ATTITUDE.
    let gcs = dir.join("gcs.toml");
    std::fs::write(&gcs, "[ingest]\nautopilot_system_id = 255\n").unwrap();
    let o = run(&["score", log, "--config", gcs.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let diag = v["diagnosis"].to_string();
    assert!(
        diag.contains(
            "290 frames from system 255 (ingest.autopilot_system_id) but none of ATTITUDE"
        ) && diag.contains("36 ATTITUDE frames came from system 1: is that the autopilot?"),
        "{diag}"
    );
    let d = daemon(&dir, Clock::Wall, false);
    let sent = replay_into(std::path::Path::new(log), &d, "4");
    assert!(sent.contains("1426"), "{sent}");
    let r = settle_and_stop(d);
    assert_eq!(r.ingest.frames, 1426, "{r:?}");
    assert_eq!(r.ingest.wrong_system, 290, "{r:?}");
    assert_eq!(
        r.state,
        Some(damage_monitor::scorer::MonitorState::Degraded),
        "{r:?}"
    );
    assert!(r.alerts.is_empty() && r.damage_alerts == 0, "{r:?}");
    assert_eq!((r.wingless_samples, r.too_slow_samples), (32, 0), "{r:?}");
    assert_eq!(
        r.air_data.source,
        Some(damage_monitor::ingest::AirDataSource::Derived)
    );
    assert!(
        r.diagnosis.iter().any(|d| d.contains("needs it at 25 Hz"))
            && r.diagnosis
                .iter()
                .any(|d| d.contains("fits none of the 3 models")),
        "{:?}",
        r.diagnosis
    );
}

/// A closed-loop wing loss sent the PX4 way (ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
/// WIND_COV, no AOA_SSA) and the ArduPilot way with AOA_SSA left out, at 50 Hz: with the
/// default configuration the air data are derived from ground velocity, attitude and the
/// autopilot's wind, and `score` and `serve` both alert the wing within half a second.
#[test]
#[cfg(feature = "sim")]
fn closed_loop_streams_without_aoa_ssa_are_scored_on_derived_air_data() {
    let dir = Dir::new("no-aoa");
    for (autopilot, wind) in [("px4", "WIND_COV"), ("ardupilot", "WIND")] {
        let tl = dir.join(&format!("{autopilot}.tlog"));
        closed_loop_wing_loss(&tl, &["--autopilot", autopilot, "--air-data-hz", "0"]);
        let t = tlog::read(&tl).unwrap();
        let ids: std::collections::BTreeSet<u32> = t
            .frames
            .iter()
            .map(|f| u32::from(f.1[7]) | u32::from(f.1[8]) << 8 | u32::from(f.1[9]) << 16)
            .collect();
        // No AOA_SSA (11020) either way; PX4's attitude is ATTITUDE_QUATERNION (31).
        assert!(!ids.contains(&11020), "{autopilot}: {ids:?}");
        assert_eq!(ids.contains(&31), autopilot == "px4", "{ids:?}");
        assert_eq!(ids.contains(&30), autopilot == "ardupilot", "{ids:?}");
        let o = run(&["score", tl.to_str().unwrap(), "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(v["air_data"]["source"], "derived", "{v}");
        assert_eq!(v["air_data"]["wind"], wind, "{v}");
        assert_eq!(v["diagnosis"], serde_json::json!([]), "{v}");
        let alerts = v["alerts"].as_array().unwrap();
        assert_eq!(alerts.len(), 1, "{autopilot}: {v}");
        assert_eq!(alerts[0]["class"], "wing", "{v}");
        let at = alerts[0]["telemetry_t_s"].as_f64().unwrap();
        assert!(at > 20.0 && at <= 20.5, "{autopilot}: alert at {at} s");
        // Live, on the telemetry clock: the same decision.
        let d = daemon(&dir, Clock::Telemetry, false);
        replay_into(&tl, &d, "10");
        let r = settle_and_stop(d);
        assert_eq!(r.ring_drops, 0);
        assert_eq!(r.alerts.len(), 1, "{autopilot}: {r:?}");
        assert_eq!(r.alerts[0].class.name(), "wing");
        assert!((r.alerts[0].telemetry_t_s - at).abs() < 1e-9);
        assert_eq!(r.air_data.wind, Some(wind));
    }
}

/// The alert line is fsynced before the STATUSTEXT goes out: once the autopilot side has the
/// alert, a kill -9 cannot take the line back.
#[test]
#[cfg(feature = "sim")]
fn a_kill_9_right_after_an_alert_loses_no_alert_line() {
    let dir = Dir::new("kill9");
    let port = {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.local_addr().unwrap().port()
    };
    let cfg = dir.join("c.toml");
    let log = dir.join("alerts.jsonl");
    std::fs::write(
        &cfg,
        format!(
            "[ingest]\nlisten = \"udpin:127.0.0.1:{port}\"\n[alerts]\nfile = \"{}\"\n",
            log.display()
        ),
    )
    .unwrap();
    let mut child = Command::new(BIN)
        .args(["serve", "--config", cfg.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let f = damage_monitor::sim::simulate(&damage_monitor::sim::FlightSpec::paper(
        damage_monitor::sim::DesignPoint::from_seed(41),
        damage_monitor::sim::DamageCase::Stabilizer,
    ))
    .unwrap()
    .flight;
    let frames =
        replay::group_by_time(&replay::autopilot_frames(&f, &Rates::default(), 1, 0.0).unwrap());
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(2)))
        .unwrap();
    let to: std::net::SocketAddr = ([127, 0, 0, 1], port).into();
    let start = Instant::now();
    let mut killed = false;
    let mut buf = [0u8; 1024];
    'send: for (t, fr) in &frames {
        let due = start + Duration::from_secs_f64(*t);
        while Instant::now() < due {
            if let Ok((n, _)) = sock.recv_from(&mut buf)
                && buf[..n].windows(13).any(|w| w == b"DAMAGE stabil")
            {
                child.kill().unwrap(); // SIGKILL
                killed = true;
                break 'send;
            }
        }
        sock.send_to(fr, to).unwrap();
    }
    let _ = child.wait();
    assert!(killed, "no alert reached the autopilot side");
    let text = std::fs::read_to_string(&log).unwrap();
    let damage: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("\"kind\":\"damage\""))
        .collect();
    assert_eq!(damage.len(), 1, "{text}");
    assert!(damage[0].contains("\"class\":\"stabilizer\""));
    // Every line is whole JSON.
    assert!(
        text.lines()
            .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
    );
}

/// A model that reads the autopilot's commands (issue 15): trained closed loop on them, it
/// scores a closed-loop wing loss from its SERVO_OUTPUT_RAW, `score` and `serve` alike; a
/// stream without SERVO_OUTPUT_RAW leaves it DEGRADED, and the diagnosis says which message
/// and which autopilot setting it needs.
#[test]
#[cfg(all(feature = "sim", feature = "train"))]
fn a_model_that_reads_the_commands_scores_servo_outputs_and_refuses_a_stream_without_them() {
    let dir = Dir::new("commands");
    let model = dir.join("commands.bin");
    let o = run(&[
        "train",
        "--scenario",
        "closed-loop",
        "--rate-hz",
        "50",
        "--flights-per-class",
        "20",
        "--train-duration-s",
        "40",
        "--train-onset-range-s",
        "10:35",
        "--features",
        "flight",
        "--channels",
        "with-commands",
        "--recent-reference",
        "mean",
        "--trees",
        "50",
        "--long-period-s",
        "0.1",
        "--out",
        model.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let card = std::fs::read_to_string(model.with_extension("json")).unwrap();
    assert!(card.contains("aileron_cmd_pct") && card.contains("\"format_version\": 5"));
    let tl = dir.join("wing.tlog");
    closed_loop_wing_loss(&tl, &[]);
    let o = run(&[
        "score",
        tl.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["no_commands_samples"], 0, "{v}");
    assert_eq!(v["diagnosis"], serde_json::json!([]), "{v}");
    let alerts = v["alerts"].as_array().unwrap();
    assert_eq!(alerts.len(), 1, "{v}");
    assert_eq!(alerts[0]["class"], "wing", "{v}");
    let at = alerts[0]["telemetry_t_s"].as_f64().unwrap();
    assert!(at > 20.0 && at <= 21.0, "alert at {at} s");
    // Live, on the telemetry clock: the same decision.
    let mut cfg = Config::default();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    cfg.scorer.clock = Clock::Telemetry;
    let m = damage_monitor::model::Model::load(&model).unwrap();
    let d = Daemon::start(&cfg, Arc::new(m)).unwrap();
    replay_into(&tl, &d, "10");
    let r = settle_and_stop(d);
    assert_eq!((r.ring_drops, r.no_commands_samples), (0, 0));
    assert_eq!(r.alerts.len(), 1, "{r:?}");
    assert_eq!(r.alerts[0].class.name(), "wing");
    assert!((r.alerts[0].telemetry_t_s - at).abs() < 1e-9);
    // A flight CSV with the command columns is sent with SERVO_OUTPUT_RAW beside its ATTITUDE.
    let csv = dir.join("wing.csv");
    closed_loop_wing_loss(&csv, &[]);
    let o = run(&[
        "score",
        csv.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["no_commands_samples"], 0, "{v}");
    assert_eq!(v["alerts"][0]["class"], "wing", "{v}");
    // The paper's open-loop recording carries no SERVO_OUTPUT_RAW.
    let paper = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/sim-wing-seed3.tlog"
    );
    let o = run(&["score", paper, "--model", model.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["final_state"], "Degraded", "{v}");
    assert_eq!(v["alerts"], serde_json::json!([]), "{v}");
    assert!(v["no_commands_samples"].as_u64().unwrap() > 1000, "{v}");
    let d = v["diagnosis"].to_string();
    assert!(
        d.contains(
            "SERVO_OUTPUT_RAW (the aileron, elevator, rudder and throttle commands) never received"
        ) && d.contains("SRn_RC_CHAN"),
        "{d}"
    );
}

/// Issue 16: a stream too slow for the preferred model's grid is scored by the configured
/// alternative whose grid it fits, `score` and `serve` alike; `validate` names the rate each
/// model needs; with the preferred model alone the stream stays DEGRADED.
#[test]
#[cfg(feature = "sim")]
fn a_slow_stream_is_scored_by_the_alternative_model_its_rate_fits() {
    let dir = Dir::new("choice");
    let tl = dir.join("wing20.tlog");
    let o = run(&[
        "sim",
        "--damage",
        "wing",
        "--seed",
        "3",
        "--attitude-hz",
        "20",
        "--tlog",
        tl.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let alt = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45-50hz.bin");
    let first = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45-anytime.bin");
    let cfg_path = dir.join("two.toml");
    std::fs::write(
        &cfg_path,
        format!(
            "[model]\npath = {first:?}\nalternatives = [{alt:?}]\n[alerts]\nfile = {:?}\n",
            dir.join("a.jsonl")
        ),
    )
    .unwrap();
    let cfg_s = cfg_path.to_str().unwrap();
    let o = run(&["validate", "--config", cfg_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    let so = stdout(&o);
    assert!(
        so.contains("gtm-bank45-anytime.bin): for ATTITUDE at 50 Hz or more (preferred)")
            && so.contains("gtm-bank45-50hz.bin): for ATTITUDE at 13 Hz or more"),
        "{so}"
    );
    let score = |extra: &[&str]| -> serde_json::Value {
        let mut a = vec!["score", tl.to_str().unwrap(), "--json"];
        a.extend_from_slice(extra);
        let o = run(&a);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_str(&stdout(&o)).unwrap()
    };
    // Chosen as soon as the rate is measured: no change of model.
    let v = score(&["--config", cfg_s]);
    assert_eq!(
        (v["model_in_use"].as_u64(), v["model_switches"].as_u64()),
        (Some(1), Some(0)),
        "{v}"
    );
    assert_eq!(v["final_state"], "Alert", "{v}");
    assert_eq!(v["alerts"].as_array().map(Vec::len), Some(1), "{v}");
    assert_eq!(v["alerts"][0]["class"], "wing", "{v}");
    assert_eq!(v["diagnosis"], serde_json::json!([]), "{v}");
    let at = v["alerts"][0]["telemetry_t_s"].as_f64().unwrap();
    // The preferred model alone refuses the stream, naming the rate.
    let alone = score(&["--model", first]);
    assert_eq!(alone["final_state"], "Degraded", "{alone}");
    assert!(
        alone["diagnosis"].to_string().contains("needs it at 50 Hz"),
        "{alone}"
    );
    // Live, on the telemetry clock: the same choice and the same alert.
    let mut cfg = Config::load(&cfg_path).unwrap();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.scorer.clock = Clock::Telemetry;
    let models = vec![
        Arc::new(default_model().unwrap()),
        Arc::new(damage_monitor::model::Model::load(alt.as_ref()).unwrap()),
    ];
    let d = Daemon::start_choosing(&cfg, models.clone()).unwrap();
    replay_into(&tl, &d, "10");
    let r = settle_and_stop(d);
    assert_eq!(
        (r.model_in_use, r.model_switches, r.ring_drops),
        (1, 0, 0),
        "{r:?}"
    );
    // The samples before the choice, as many as `score` dropped.
    assert!(r.held_samples > 0, "{r:?}");
    assert_eq!(Some(r.held_samples), v["held_samples"].as_u64(), "{r:?}");
    assert_eq!(r.alerts.len(), 1, "{r:?}");
    assert_eq!(r.alerts[0].class.name(), "wing");
    assert!((r.alerts[0].telemetry_t_s - at).abs() < 1e-9, "{r:?}");
    // The choice is a line of the alert log (and an INFO STATUSTEXT), before the alert.
    let text = std::fs::read_to_string(dir.join("a.jsonl")).unwrap();
    let log: Vec<_> = damage_monitor::alert::read_log(&text)
        .map(Result::unwrap)
        .collect();
    let at_model = log.iter().position(|l| {
        matches!(l, damage_monitor::alert::AlertRecord::Model { model: 1, grid_hz, .. } if *grid_hz == 50.0)
    });
    let at_damage = log
        .iter()
        .position(|l| matches!(l, damage_monitor::alert::AlertRecord::Damage { .. }));
    assert!(at_model.is_some() && at_model < at_damage, "{text}");
    assert_eq!(log[at_model.unwrap()].text(), "DMGMON MODEL 1 50HZ");
    // And on the wall clock in real time: the schedule restarts on the chosen model's ticks.
    cfg.scorer.clock = Clock::Wall;
    let d = Daemon::start_choosing(&cfg, models).unwrap();
    replay_into(&tl, &d, "1");
    let r = settle_and_stop(d);
    assert_eq!((r.model_in_use, r.model_switches), (1, 0), "{r:?}");
    assert_eq!(r.alerts.len(), 1, "{r:?}");
    assert_eq!(r.alerts[0].class.name(), "wing");
    assert!((r.alerts[0].telemetry_t_s - at).abs() < 0.2, "{r:?}");
}

/// `score` a recorded flight with the default configuration and with `model` named alone:
/// the default's JSON, once it is checked that embedded model `expect` scored it with no change
/// of model, with the named model's alerts, on derived air data, with nothing to diagnose.
fn score_by_default_as_named(
    tl: &std::path::Path,
    model: &str,
    expect: u64,
    what: &str,
) -> serde_json::Value {
    let o = run(&["score", tl.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let what = format!("{what}: {v}");
    assert_eq!(v["model_in_use"], expect, "{what}");
    assert_eq!(v["model_switches"], 0, "{what}");
    let o = run(&["score", tl.to_str().unwrap(), "--model", model, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let named: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["alerts"], named["alerts"], "{what}");
    assert_eq!(v["air_data"]["source"], "derived", "{what}");
    assert_eq!(v["diagnosis"], serde_json::json!([]), "{what}");
    assert_eq!(v["no_commands_samples"], 0, "{what}");
    v
}

/// `serve` with the default configuration on the telemetry clock, the flight replayed into
/// it: embedded model `expect` with no change, no ring drop, and the one alert `score` gave.
fn serve_alerts_as_scored(
    dir: &Dir,
    tl: &std::path::Path,
    expect: usize,
    scored: &serde_json::Value,
) {
    let d = daemon(dir, Clock::Telemetry, false);
    replay_into(tl, &d, "10");
    let r = settle_and_stop(d);
    assert_eq!((r.model_in_use, r.model_switches), (expect, 0), "{r:?}");
    assert_eq!(r.ring_drops, 0);
    assert_eq!(r.alerts.len(), 1, "{r:?}");
    assert_eq!(r.alerts[0].class.name(), scored["class"], "{r:?}");
    let at = scored["telemetry_t_s"].as_f64().unwrap();
    assert!((r.alerts[0].telemetry_t_s - at).abs() < 1e-9, "{r:?}");
}

/// Issue 16's end: with the default configuration the daemon's embedded flight model
/// (`models/gtm-flight.bin`, trained on derived air data) monitors a closed-loop flight in MIL light turbulence with sensor noise sent the PX4
/// way (no AOA_SSA: air data derived with WIND_COV) and the ArduPilot way with AOA_SSA left out
/// (derived with WIND), at 50 Hz, its rough-air member scoring. The wing loss of seed 5 is
/// alerted with its class within issue 15's 0.5 s of the onset (the short-change block's
/// doing: the model before it alerted this flight at 1.2 s), the tail loss within 2 s; the
/// stabilizer, elevator and rudder losses, which it detects in 74, 60 and 8 of 100 such
/// flights sent the PX4 way within 2 s (docs/validation.md; this stabilizer loss is not one of
/// them, the model before the block's 86), raise no wrong class; the nominal flight raises
/// nothing; `serve` on the telemetry clock makes `score`'s decision.
#[test]
#[cfg(feature = "sim")]
fn the_flight_model_monitors_px4_and_ardupilot_streams_without_aoa_ssa() {
    let dir = Dir::new("flight-px4");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-flight.bin");
    for class in [
        "wing",
        "stabilizer",
        "tail",
        "elevator",
        "rudder",
        "nominal",
    ] {
        for autopilot in ["px4", "ardupilot"] {
            let tl = light_air_loss(&dir, class, autopilot, "50");
            // The default configuration: the daemon's embedded models, of which the stream
            // (under the autopilot, with its commands at 50 Hz) gets the flight model, the
            // same decisions as the flight model named alone.
            let v = score_by_default_as_named(&tl, model, 0, &format!("{class} {autopilot}"));
            let what = format!("{class} {autopilot}: {v}");
            // Light air: the gated model's rough-air member scores nearly every window of the
            // nominal flight, and most of a damaged one's (a damage that saturates the
            // elevator can quiet its activity and hand a stretch back to the calm member).
            let (rough, scored) = (
                v["rough_windows"].as_u64().unwrap(),
                v["windows_scored"].as_u64().unwrap(),
            );
            if class == "nominal" {
                assert!(rough * 10 > scored * 9, "{what}");
            } else {
                assert!(rough * 2 > scored, "{what}");
            }
            let alerts = v["alerts"].as_array().unwrap();
            match class {
                "wing" | "tail" => {
                    assert_eq!(alerts.len(), 1, "{what}");
                    assert_eq!(alerts[0]["class"], class, "{what}");
                    let at = alerts[0]["telemetry_t_s"].as_f64().unwrap();
                    let within = if class == "wing" { 0.5 } else { 2.0 };
                    assert!(at > 20.0 && at <= 20.0 + within, "{what}");
                }
                "nominal" => assert!(alerts.is_empty(), "{what}"),
                _ => assert!(alerts.iter().all(|a| a["class"] == class), "{what}"),
            }
            if (class, autopilot) == ("wing", "px4") {
                serve_alerts_as_scored(&dir, &tl, 0, &alerts[0]);
            }
        }
    }
}

/// Issue 16's telemetry radio: a closed-loop flight in MIL light turbulence with sensor noise
/// sent at 10 Hz (ATTITUDE, SERVO_OUTPUT_RAW and the rest: what a telemetry radio's link
/// carries), the PX4 way and the ArduPilot way without AOA_SSA. Too slow for the 50 Hz flight
/// model and the anytime model, it gets the embedded 10 Hz flight model (model 2) with the
/// default configuration, whose decisions are those of the model named alone. Seed 5's wing
/// and tail losses are alerted within 2 s of the onset (the wing at 0.3 s and the tail at 1.5 s,
/// both ways), with their class; the elevator, stabilizer and rudder losses, which it detects
/// in 49, 64 and 14 of 100 such flights (docs/validation.md), raise no wrong class; the nominal flight raises nothing; `serve` on the telemetry clock makes
/// `score`'s decision.
#[test]
#[cfg(feature = "sim")]
fn a_telemetry_radio_stream_at_10_hz_gets_the_10_hz_flight_model() {
    let dir = Dir::new("radio");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-flight-10hz.bin");
    for class in [
        "wing",
        "tail",
        "elevator",
        "stabilizer",
        "rudder",
        "nominal",
    ] {
        for autopilot in ["px4", "ardupilot"] {
            let tl = light_air_loss(&dir, class, autopilot, "10");
            let v = score_by_default_as_named(&tl, model, 2, &format!("{class} {autopilot}"));
            let what = format!("{class} {autopilot}: {v}");
            let alerts = v["alerts"].as_array().unwrap();
            match class {
                "wing" | "tail" => {
                    assert_eq!(alerts.len(), 1, "{what}");
                    assert_eq!(alerts[0]["class"], class, "{what}");
                    let at = alerts[0]["telemetry_t_s"].as_f64().unwrap();
                    assert!(at > 20.0 && at <= 22.0, "{what}");
                }
                "nominal" => assert!(alerts.is_empty(), "{what}"),
                _ => assert!(alerts.iter().all(|a| a["class"] == class), "{what}"),
            }
            if (class, autopilot) == ("tail", "px4") {
                serve_alerts_as_scored(&dir, &tl, 2, &alerts[0]);
            }
        }
    }
    // At 5 Hz the commands are too far apart even for the 10 Hz model (it interpolates across
    // at most 0.1 s): the stream fits none, and the diagnosis says what each needs.
    let tl = dir.join("wing-5hz.tlog");
    closed_loop_loss_at("wing", &tl, "5", &["--autopilot", "px4"]);
    let o = run(&["score", tl.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v["alerts"].as_array().unwrap().is_empty(), "{v}");
    assert_eq!(v["final_state"], "Degraded", "{v}");
    let diag = v["diagnosis"].to_string();
    assert!(
        diag.contains("fits none of the 3 models")
            && diag.contains("model 2 needs ATTITUDE and SERVO_OUTPUT_RAW at 10 Hz or more"),
        "{diag}"
    );
}

/// A QuadPlane hovering on its lift motors is scored by no model (every model here knows the
/// GTM on its wings only): the closed-loop wing loss at 20 s, flown on its wings, is told; the
/// same frames with the autopilot's HEARTBEAT saying QLOITER (ArduPlane mode 19) from 15 s on
/// give no alert, every sample from then refused as a hover, and the diagnosis says why.
#[test]
#[cfg(feature = "sim")]
fn a_hovering_quadplane_is_scored_by_no_model() {
    use damage_monitor::ingest::{Counters, decode_mavlink};
    use mavlink::MavlinkVersion;
    use mavlink::dialects::ardupilotmega::MavMessage;
    let dir = Dir::new("hover");
    let tl = dir.join("wing.tlog");
    closed_loop_wing_loss(&tl, &["--air-data-hz", "0"]);
    let rec = replay::read_recording(&tl, 1, &Rates::default()).unwrap();
    let score = |frames: &[(f64, Vec<u8>)]| {
        replay::score_frames_choosing(
            frames.iter().map(|f| f.1.as_slice()),
            &default_models(),
            &Config::default(),
        )
        .unwrap()
    };
    let flown = score(&rec.frames);
    assert_eq!(flown.alerts.len(), 1, "{:?}", flown.alerts);
    assert_eq!(flown.alerts[0].class.name(), "wing");
    assert_eq!(flown.hover_samples, 0);
    let t0 = rec.frames[0].0;
    let (mut beats, mut rewritten) = (0, 0);
    let hovering: Vec<(f64, Vec<u8>)> = rec
        .frames
        .iter()
        .map(|(t, f)| {
            let mut out = f.clone();
            decode_mavlink(f, 1, &mut Counters::default(), |h, m| {
                if let MavMessage::HEARTBEAT(mut b) = m {
                    beats += 1;
                    if t - t0 >= 15.0 {
                        b.custom_mode = 19;
                        out.clear();
                        mavlink::write_versioned_msg(
                            &mut out,
                            MavlinkVersion::V2,
                            h,
                            &MavMessage::HEARTBEAT(b),
                        )
                        .unwrap();
                        rewritten += 1;
                    }
                }
            });
            (*t, out)
        })
        .collect();
    assert!(beats >= 39 && rewritten >= 24, "{beats} {rewritten}");
    let hovered = score(&hovering);
    assert!(hovered.alerts.is_empty(), "{:?}", hovered.alerts);
    // 50 Hz for the 25 s from the first QLOITER HEARTBEAT (within a second of 15 s).
    assert!(
        (1200..=1260).contains(&hovered.hover_samples),
        "{}",
        hovered.hover_samples
    );
    let d = hovered.diagnosis.join(" | ");
    assert!(d.contains("ArduPlane Q mode 19"), "{d}");
}
