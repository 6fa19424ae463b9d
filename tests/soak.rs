//! The soak: `damage-monitor soak` as a user runs it, for at least ten minutes of live flights
//! (DAMAGE_MONITOR_SOAK_S overrides, e.g. for a quick local run) and ten hours of nominal
//! flight on the telemetry clock; the report is kept in the tests' scratch folder,
//! `CARGO_TARGET_TMPDIR` (`target/tmp/soak-report.json`, wherever `CARGO_TARGET_DIR` points).

use crate::util::{run, stderr, stdout};

#[test]
fn the_daemon_holds_its_deadline_and_detects_every_damage_event_for_ten_minutes() {
    let secs = std::env::var("DAMAGE_MONITOR_SOAK_S").unwrap_or_else(|_| "600".into());
    let hours = std::env::var("DAMAGE_MONITOR_SOAK_NOMINAL_H").unwrap_or_else(|_| "10".into());
    let report = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("soak-report.json");
    let o = run(&[
        "soak",
        "--duration-s",
        &secs,
        "--nominal-hours",
        &hours,
        "--report",
        report.to_str().unwrap(),
    ]);
    println!("{}", stdout(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for k in [
        "flights",
        "damage_events",
        "detected",
        "missed",
        "misclassified",
        "false_alarms",
        "ticks",
        "overruns",
        "datagrams_sent",
        "datagrams_received",
        "ring_drops",
    ] {
        assert!(v[k].is_u64(), "{k} missing: {v}");
    }
    for k in [
        "tick_compute_us",
        "tick_compute_one_window_us",
        "tick_lateness_us",
    ] {
        assert!(v[k]["median"].is_f64() && v[k]["p99"].is_f64() && v[k]["max"].is_f64());
    }
    // A tick that scored one window did work, and it is one of all the ticks.
    let one = &v["tick_compute_one_window_us"];
    assert!(
        one["median"].as_f64().unwrap() > 0.0
            && one["max"].as_f64().unwrap() <= v["tick_compute_us"]["max"].as_f64().unwrap(),
        "{one}"
    );
    assert!(v["rss_kib"]["start"].as_u64().unwrap() > 0);
    assert!(v["rss_kib"]["end"].as_u64().unwrap() > 0);
    assert!(v["damage_events"].as_u64().unwrap() > 0);
    let failures = v["failures"].as_array().unwrap();
    assert!(
        failures.is_empty() && o.status.success(),
        "soak failed: {failures:?}\n{}",
        stderr(&o)
    );
    assert_eq!(v["missed"], 0);
    assert_eq!(v["false_alarms"], 0);
    assert_eq!(v["ring_drops"], 0);
    assert_eq!(v["datagrams_sent"], v["datagrams_received"]);
    // A bound too (a false alarm there is a failure, named with the commands that fly it again).
    assert_eq!(
        v["nominal"]["false_alarms"], 0,
        "{}",
        v["nominal"]["alarms"]
    );
    assert_eq!(
        v["nominal"]["failed_flights"], 0,
        "{}",
        v["nominal"]["errors"]
    );
    assert!(v["nominal"]["false_alarms_per_flight_hour"].is_f64());
    // The envelope's counts of the nominal windows, which the report gives for its model.
    let scored = v["nominal"]["windows_scored"].as_u64().unwrap();
    assert!(
        scored >= v["nominal"]["ticks"].as_u64().unwrap() / 2,
        "{}",
        v["nominal"]
    );
    for k in [
        "outside_windows",
        "weight_outside_windows",
        "out_of_envelope_flights",
    ] {
        assert!(v["nominal"][k].as_u64().unwrap() <= scored, "{k}");
    }
    assert!(
        v["nominal"]["monitored_hours"].as_f64().unwrap() >= hours.parse::<f64>().unwrap() - 1e-9
    );
}
