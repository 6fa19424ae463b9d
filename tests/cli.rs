// The lean build runs fewer tests, so some helpers go unused there.
#![cfg_attr(not(feature = "sim"), allow(unused_imports, dead_code))]

use damage_monitor::telemetry::{Flight, csv_header_with_commands};

use crate::util::{Dir, run, stderr, stdout};

#[test]
#[cfg(feature = "sim")]
fn sim_writes_1601_samples_with_the_documented_header_and_prints_the_design_point() {
    let dir = Dir::new("sim-out");
    let out = dir.join("flight.csv");
    let o = run(&[
        "sim",
        "--damage",
        "wing",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(text.lines().next().unwrap(), csv_header_with_commands());
    let f = Flight::read_csv(text.as_bytes()).unwrap();
    assert_eq!(f.samples.len(), 1601);
    assert!((f.rate_hz - 200.0).abs() < 1e-6);
    let s = stdout(&o);
    assert!(s.contains("weight_lb") && s.contains("trim:"), "{s}");
    // No temporary file left behind.
    assert_eq!(dir.files(), vec!["flight.csv".to_string()]);
}

#[test]
#[cfg(feature = "sim")]
fn an_output_that_is_a_pipe_is_written_into_not_replaced() {
    use std::io::Read;
    use std::os::unix::fs::FileTypeExt;
    // `--out /dev/null` run as root once replaced /dev/null with a regular file: a rename onto
    // a device or a pipe destroys it. A FIFO stands for both here.
    let dir = Dir::new("sim-fifo");
    let fifo = dir.join("flight.csv");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    // The reader waits for a writer; a rename would leave it waiting, so it reports by channel.
    let (tx, rx) = std::sync::mpsc::channel();
    {
        let fifo = fifo.clone();
        std::thread::spawn(move || {
            let mut text = String::new();
            let read = std::fs::File::open(&fifo).and_then(|mut f| f.read_to_string(&mut text));
            let _ = tx.send(read.map(|_| text));
        });
    }
    let o = run(&["sim", "--seed", "3", "--out", fifo.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = rx
        .recv_timeout(std::time::Duration::from_secs(60))
        .expect("nothing was written into the pipe")
        .unwrap();
    assert_eq!(text.lines().next().unwrap(), csv_header_with_commands());
    assert_eq!(
        Flight::read_csv(text.as_bytes()).unwrap().samples.len(),
        1601
    );
    assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
    assert_eq!(dir.files(), vec!["flight.csv".to_string()]);
}

#[test]
#[cfg(feature = "sim")]
fn same_seed_gives_the_same_file_bit_for_bit() {
    let dir = Dir::new("sim-det");
    let a = dir.join("a.csv");
    let b = dir.join("b.csv");
    for p in [&a, &b] {
        let o = run(&[
            "sim",
            "--damage",
            "tail",
            "--seed",
            "9",
            "--turbulence",
            "light",
            "--sensor-noise",
            "--out",
            p.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
#[cfg(feature = "sim")]
fn bad_input_names_the_problem_exits_non_zero_and_writes_nothing() {
    let dir = Dir::new("sim-bad");
    let out = dir.join("f.csv");
    let o = out.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["sim", "--damage", "wingtip", "--out", o],
            "unknown damage class `wingtip`",
        ),
        (&["sim", "--duration-s", "-1", "--out", o], "duration"),
        (
            &["sim", "--damage", "rudder", "--onset-s", "9", "--out", o],
            "after the end",
        ),
        (
            &["sim", "--onset-s", "NaN", "--damage", "wing", "--out", o],
            "onset",
        ),
        (&["sim", "--duration-s", "inf", "--out", o], "duration"),
        (&["sim", "--rate-hz", "30", "--out", o], "must divide"),
        (
            &["sim", "--turbulence", "gusty", "--out", o],
            "unknown turbulence",
        ),
        (&["sim", "--seed", "-4", "--out", o], "-4"),
        (&["sim"], "nothing to do"),
    ];
    for (args, needle) in cases {
        let r = run(args);
        let e = stderr(&r);
        assert_eq!(r.status.code(), Some(64), "{args:?}: {e}");
        assert!(
            e.contains(needle),
            "{args:?}: stderr `{e}` lacks `{needle}`"
        );
        assert!(!e.contains("panicked"), "{args:?}: {e}");
        assert!(dir.files().is_empty(), "{args:?} left {:?}", dir.files());
    }
    // An unwritable output path: a runtime error, not a panic, and nothing half-written.
    let r = run(&["sim", "--out", "/nonexistent-dir/x.csv"]);
    assert_eq!(r.status.code(), Some(1));
    assert!(
        stderr(&r).contains("/nonexistent-dir/x.csv"),
        "{}",
        stderr(&r)
    );
}

#[test]
#[cfg(feature = "sim")]
fn plot_draws_figure_one_as_a_png() {
    let dir = Dir::new("sim-plot");
    let png = dir.join("fig1.png");
    let o = run(&["sim", "--seed", "2", "--plot", png.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.len() > 10_000, "{} bytes", bytes.len());
    assert_eq!(dir.files(), vec!["fig1.png".to_string()]);
}

#[test]
fn validate_and_serve_exit_64_on_a_bad_config_or_model_naming_the_file() {
    let dir = Dir::new("validate");
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[ingest]\nlisten = \"udpin:127.0.0.1:0\"\nlisten_port = 1\n",
    )
    .unwrap();
    for cmd in ["validate", "serve"] {
        let r = run(&[cmd, "--config", bad.to_str().unwrap()]);
        assert_eq!(r.status.code(), Some(64), "{cmd}: {}", stderr(&r));
        assert!(
            stderr(&r).contains("bad.toml") && stderr(&r).contains("listen_port"),
            "{}",
            stderr(&r)
        );
    }
    let model = dir.join("model.toml");
    let corrupt = dir.join("corrupt.bin");
    std::fs::write(&corrupt, b"DMGMODEL garbage").unwrap();
    std::fs::write(
        &model,
        format!("[model]\npath = {:?}\n", corrupt.to_str().unwrap()),
    )
    .unwrap();
    let r = run(&["validate", "--config", model.to_str().unwrap()]);
    assert_eq!(r.status.code(), Some(64));
    assert!(
        stderr(&r).contains("corrupt.bin") && stderr(&r).contains("truncated"),
        "{}",
        stderr(&r)
    );
    let r = run(&["validate", "--config", "/nonexistent/x.toml"]);
    assert_eq!(r.status.code(), Some(64));
    assert!(stderr(&r).contains("/nonexistent/x.toml"));
    let good = run(&[
        "validate",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/damage-monitor.toml"),
    ]);
    assert!(good.status.success(), "{}", stderr(&good));
}

#[test]
fn serve_stops_cleanly_on_sigterm_within_a_second() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let dir = Dir::new("serve");
    let cfg = dir.join("c.toml");
    std::fs::write(
        &cfg,
        format!(
            "[ingest]\nlisten = \"udpin:127.0.0.1:0\"\n[alerts]\nfile = {:?}\n",
            dir.join("alerts.jsonl").to_str().unwrap()
        ),
    )
    .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_damage-monitor"))
        .args(["serve", "--config", cfg.to_str().unwrap()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    for _ in 0..20 {
        line.clear();
        err.read_line(&mut line).unwrap();
        if line.contains("listening on") {
            break;
        }
    }
    assert!(line.contains("listening on udpin:127.0.0.1:"), "{line}");
    let t0 = std::time::Instant::now();
    let k = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let status = child.wait().unwrap();
    assert!(
        t0.elapsed() < std::time::Duration::from_secs(1),
        "{:?}",
        t0.elapsed()
    );
    assert_eq!(status.code(), Some(0));
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut err, &mut rest).unwrap();
    assert!(rest.contains("stopped"), "{rest}");
}

/// `bench` as a user runs it on a target computer, shortened: the scorer alone allocates
/// nothing per tick, the live part ingests and ticks, and the CPU-gap count is consistent.
#[test]
#[cfg(feature = "sim")]
fn bench_reports_the_tick_the_live_daemon_and_the_cpus_gaps() {
    let o = run(&[
        "bench",
        "--ticks",
        "200",
        "--seconds",
        "2",
        "--gap-seconds",
        "0.2",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let alone = &v["scorer_alone"];
    assert_eq!(alone["ticks"], 200);
    assert_eq!(alone["allocations_per_tick"], 0.0);
    assert!(alone["median_us"].as_f64().unwrap() > 0.0);
    let live = &v["daemon_live"];
    assert!(live["ticks"].as_u64().unwrap() >= 30, "{live}");
    assert_eq!(live["ring_drops"], 0);
    assert!(live["samples"].as_u64().unwrap() > 0, "{live}");
    let gaps = &v["cpu_gaps"];
    assert!(gaps["seconds"].as_f64().unwrap() >= 0.2, "{gaps}");
    let counts: Vec<u64> = serde_json::from_value(gaps["counts"].clone()).unwrap();
    assert_eq!(counts.len(), 5);
    assert!(counts.windows(2).all(|w| w[0] >= w[1]), "{gaps}");
    let bad = run(&["bench", "--gap-seconds=-1"]);
    assert_eq!(bad.status.code(), Some(64), "{}", stderr(&bad));
    assert!(stderr(&bad).contains("--gap-seconds"), "{}", stderr(&bad));
}

/// `sim --scenario closed-loop` as a user runs it: the autopilot flies the seed's mission, the
/// CSV keeps its 13-channel header, the same seed gives the same file, the onset is drawn
/// inside the flight, and a bad scenario or duration exits 64 naming it. `survey --scenario
/// closed-loop` prints the holds and each class's outcome.
#[test]
#[cfg(feature = "sim")]
fn sim_and_survey_fly_the_closed_loop_scenario() {
    let dir = Dir::new("sim-closed");
    let (a, b) = (dir.join("a.csv"), dir.join("b.csv"));
    for p in [&a, &b] {
        let o = run(&[
            "sim",
            "--scenario",
            "closed-loop",
            "--damage",
            "elevator",
            "--seed",
            "5",
            "--duration-s",
            "90",
            "--rate-hz",
            "50",
            "--out",
            p.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let s = stdout(&o);
        assert!(s.contains("mission:") && s.contains("damage at"), "{s}");
        let onset: f64 = s
            .split("damage at ")
            .nth(1)
            .and_then(|r| r.split(" s").next())
            .and_then(|v| v.parse().ok())
            .unwrap();
        assert!((18.0..=81.0).contains(&onset), "{onset}");
    }
    let text = std::fs::read_to_string(&a).unwrap();
    assert_eq!(text, std::fs::read_to_string(&b).unwrap());
    assert_eq!(text.lines().next().unwrap(), csv_header_with_commands());
    let f = Flight::read_csv(text.as_bytes()).unwrap();
    assert_eq!(f.samples.len(), 90 * 50 + 1);
    // Bad input is refused, named, with exit 64.
    let o = run(&[
        "sim",
        "--scenario",
        "closed-loop",
        "--duration-s",
        "0",
        "--out",
        a.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("duration"), "{}", stderr(&o));
    let o = run(&["sim", "--noise-scale", "7", "--out", a.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("noise scale"), "{}", stderr(&o));
    let o = run(&["sim", "--scenario", "open", "--out", a.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("closed-loop"), "{}", stderr(&o));
    let o = run(&["survey", "--scenario", "closed-loop", "--points", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains("undamaged: worst bank error") && s.contains("stabilizer"),
        "{s}"
    );
}

/// A closed-loop `sim --plot` draws the bank against the autopilot's demand beside the
/// trajectories, and its `--tlog` is a companion computer's stream that carries the autopilot's
/// commands as SERVO_OUTPUT_RAW, which `score` reads without a rejection.
#[test]
#[cfg(feature = "sim")]
fn a_closed_loop_sim_plots_its_bank_demand_and_records_the_servo_outputs() {
    let dir = Dir::new("sim-closed-tlog");
    let (png, tlog) = (dir.join("fig.png"), dir.join("f.tlog"));
    let o = run(&[
        "sim",
        "--scenario",
        "closed-loop",
        "--damage",
        "wing",
        "--seed",
        "5",
        "--duration-s",
        "20",
        "--onset-s",
        "12",
        "--plot",
        png.to_str().unwrap(),
        "--tlog",
        tlog.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for p in [png.clone(), dir.join("fig-bank.png")] {
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..4], b"\x89PNG", "{}", p.display());
    }
    let bytes = std::fs::read(&tlog).unwrap();
    let mut servo = 0;
    let mut off = 0;
    while off + 8 < bytes.len() {
        // .tlog: 8-byte timestamp, then one MAVLink 2 frame (0xFD, payload length, ..., id).
        let f = &bytes[off + 8..];
        let len = f[1] as usize;
        let id = u32::from(f[7]) | u32::from(f[8]) << 8 | u32::from(f[9]) << 16;
        servo += usize::from(id == 36);
        off += 8 + 12 + len + 13 * usize::from(f[2] & 1 == 1);
    }
    assert!(servo > 3000, "{servo} SERVO_OUTPUT_RAW frames");
    let o = run(&["score", tlog.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(r["diagnosis"], serde_json::json!([]), "{r}");
    // Under the autopilot with its commands, the default configuration scores with the
    // embedded flight model, on its 50 Hz grid.
    assert_eq!(r["model_in_use"], 0, "{r}");
    assert!(r["ingest"]["samples"].as_u64().unwrap() > 990, "{r}");
}

/// `evaluate --scenario closed-loop` scores the shipped default model on closed-loop test
/// flights (each with its own mission, damage at a random time, MIL-F-8785C light turbulence
/// and sensor noise) and writes the same metrics.json as on the paper's flights; an unknown
/// turbulence level exits 64.
#[test]
#[cfg(feature = "train")]
fn evaluate_scores_a_model_on_closed_loop_flights() {
    let dir = Dir::new("evaluate-closed");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45-anytime.bin");
    let out = dir.join("ev");
    let o = run(&[
        "evaluate",
        "--model",
        model,
        "--scenario",
        "closed-loop",
        "--seed",
        "31",
        "--flights-per-class",
        "2",
        "--duration-s",
        "40",
        "--onset-range-s",
        "15:35",
        "--turbulence",
        "light",
        "--sensor-noise",
        "--rule",
        "0.6:3,tail=0.65:4",
        "--rule",
        "0.05:1",
        "--rule",
        "0.6:3,wing=0.05:1",
        "--horizon-s",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["flights"], 12, "{m}");
    // The report is the first rule's; the second gets its line on the same traces, with at
    // least as many false alarms as the stricter rule.
    assert_eq!(m["thresholds"]["steps"], 3, "{m}");
    assert_eq!(m["thresholds"]["classes"]["tail"]["steps"], 4, "{m}");
    assert_eq!(m["horizon_s"], 3.0, "{m}");
    assert!(
        stdout(&o).contains("rule p > 0.600 for 3 ticks; wing p > 0.050 for 1 ticks: accuracy "),
        "{}",
        stdout(&o)
    );
    assert!(
        (m["thresholds"]["probability"].as_f64().unwrap() - 0.6).abs() < 1e-6,
        "{m}"
    );
    let so = stdout(&o);
    let line = so
        .lines()
        .find(|l| l.starts_with("rule p > 0.050 for 1 ticks: accuracy "))
        .unwrap_or_else(|| panic!("{so}"));
    let fa = |l: &str| -> usize {
        let rest = &l[l.find("false alarms ").unwrap() + 13..];
        rest[..rest.find(|c: char| !c.is_ascii_digit()).unwrap()]
            .parse()
            .unwrap()
    };
    assert!(
        fa(line) >= m["false_alarms"].as_u64().unwrap() as usize,
        "{so}"
    );
    let acc = m["accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&acc), "{m}");
    assert!(
        stdout(&o).contains("12 flights (seed 31)"),
        "{}",
        stdout(&o)
    );
    // Bad values exit 64 naming what is wrong.
    for (flag, value, says) in [
        ("--turbulence", "gale", "gale"),
        ("--rule", "0.5", "--rule 0.5: expected PROBABILITY:STEPS"),
        ("--rule", "0.5:2,fin=0.6:2", "\"fin\" is not a damage class"),
        ("--horizon-s", "0", "--horizon-s 0 must be positive"),
    ] {
        let o = run(&[
            "evaluate",
            "--model",
            model,
            "--seed",
            "1",
            flag,
            value,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
        assert!(stderr(&o).contains(says), "{}", stderr(&o));
    }
}

/// `evaluate --attitude-hz` receives each test flight as a companion computer does (its own
/// message rates and jitter, through the daemon's ingest onto the model's grid), with the
/// turbulence, noise and latency drawn per flight; a bad range exits 64 naming its flag, and a
/// link option without `--attitude-hz` is a usage error.
#[test]
#[cfg(feature = "train")]
fn evaluate_receives_flights_as_a_companion_computer_does() {
    let dir = Dir::new("evaluate-companion");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45-anytime.bin");
    let out = dir.join("ev");
    let out_s = out.to_str().unwrap();
    let args = |extra: &[&'static str]| {
        let mut v = vec![
            "evaluate",
            "--model",
            model,
            "--scenario",
            "closed-loop",
            "--seed",
            "33",
            "--flights-per-class",
            "2",
            "--duration-s",
            "30",
            "--onset-range-s",
            "12:25",
        ];
        v.extend_from_slice(extra);
        v.extend_from_slice(&["--out", out_s]);
        v
    };
    let a = args(&[
        "--attitude-hz",
        "25",
        "--position-hz",
        "10",
        "--mix-w20-kt",
        "0:30",
        "--mix-noise",
        "0:2",
        "--mix-latency-ms",
        "0:40",
    ]);
    let o = run(&a);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["flights"], 12, "{m}");
    let a = args(&["--mix-noise", "3:1"]);
    let o = run(&a);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("--mix-noise `3:1`"), "{}", stderr(&o));
    let a = args(&["--attitude-hz", "500"]);
    let o = run(&a);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("ATTITUDE rate 500 Hz"),
        "{}",
        stderr(&o)
    );
    let a = args(&["--jitter-ms", "3"]);
    let o = run(&a);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--attitude-hz"), "{}", stderr(&o));
}

/// A tick rate whose period does not divide the 5 s window is refused before any flight is
/// simulated (evaluation labels the k-th window by window + k periods), with exit 64.
#[test]
#[cfg(feature = "train")]
fn train_refuses_a_tick_rate_that_does_not_divide_the_window() {
    let dir = Dir::new("train-tick");
    let out = dir.join("m.bin");
    let o = run(&["train", "--tick-hz", "3.3", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("whole number") && stderr(&o).contains("--tick-hz"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

/// Bad forest and rule-search options are refused by name, before any flight is simulated,
/// with exit 64: a forest that may split nodes of no sample, a rule grid outside [0.05, 0.9], a
/// still-air share without the nominal hours it shares, or of sets with no MIL-F-8785C W20.
#[test]
#[cfg(feature = "train")]
fn train_refuses_bad_forest_and_rule_search_options_by_name() {
    let dir = Dir::new("train-node");
    let out = dir.join("m.bin");
    let out_s = out.to_str().unwrap();
    for (args, named) in [
        (vec!["--min-node-size", "0"], "--min-node-size"),
        (
            vec!["--validation-flights-per-class", "0"],
            "--validation-flights-per-class must be at least 1",
        ),
        (vec!["--rule-grid-from", "0.95"], "--rule-grid-from"),
        (vec!["--rule-grid-from", "0"], "--rule-grid-from"),
        (
            vec!["--rule-sum-drift-from", "0.5"],
            "--rule-sum-drift-from needs --rule-sums",
        ),
        (
            vec![
                "--rule-nominal-hours",
                "1",
                "--rule-sums",
                "--rule-sum-drift-from",
                "0.8",
            ],
            "--rule-sum-drift-from 0.8 must be in [0.2, 0.7]",
        ),
        (
            vec!["--rule-nominal-still-share", "0.5"],
            "--rule-nominal-still-share and --rule-nominal-top-share need --rule-nominal-hours",
        ),
        (
            vec!["--rule-nominal-top-share", "0.5"],
            "--rule-nominal-top-share need --rule-nominal-hours",
        ),
        (
            vec!["--rule-nominal-hours", "1", "--rule-nominal-top-share", "1"],
            "--rule-nominal-top-share 1 must be at least 0 and below 1",
        ),
        (
            vec!["--rule-margin", "held-out"],
            "--rule-margin needs --rule-nominal-hours",
        ),
        (
            vec!["--rule-nominal-hours", "1", "--rule-margin", "0.6"],
            "--rule-margin \"0.6\" must be a number in [0, 0.5] or held-out",
        ),
        (
            vec!["--rule-nominal-hours", "1", "--rule-margin", "wide"],
            "--rule-margin \"wide\" must be a number in [0, 0.5] or held-out",
        ),
        (
            vec![
                "--rule-nominal-hours",
                "1",
                "--rule-nominal-still-share",
                "0.5",
                "--rule-nominal-top-share",
                "0.5",
            ],
            "their sum below 1",
        ),
        (
            vec![
                "--rule-nominal-hours",
                "1",
                "--rule-nominal-top-share",
                "0.5",
                "--turbulence",
                "nasa-light",
            ],
            "still-air or top-of-range share",
        ),
        (
            vec![
                "--rule-nominal-hours",
                "1",
                "--rule-nominal-still-share",
                "1",
            ],
            "--rule-nominal-still-share",
        ),
        (
            vec![
                "--rule-nominal-hours",
                "1",
                "--rule-nominal-still-share",
                "0.5",
                "--turbulence",
                "nasa-light",
            ],
            "needs a MIL-F-8785C W20",
        ),
        (
            vec!["--mix-w20-kt", "0:20", "--mix-still-share", "1"],
            "--mix-still-share 1 must be",
        ),
        (
            vec!["--response-airflow"],
            "--response-airflow needs a response block",
        ),
        (
            vec![
                "--response-airflow",
                "--response-weight",
                "5",
                "--recent-s",
                "0",
            ],
            "--response-airflow needs a response block",
        ),
        (
            vec![
                "--response-airflow",
                "--response-weight",
                "5",
                "--response-s",
                "0.01",
            ],
            "5 samples or more at 200 Hz",
        ),
        (
            vec!["--short-lags", "6", "--short-step-s", "0.1"],
            "a short block of 6 lags 0.1 s apart",
        ),
        (
            vec!["--short-lags", "2", "--short-step-s", "0"],
            "--short-step-s 0",
        ),
    ] {
        let mut all = vec!["train", "--out", out_s];
        all.extend(&args);
        let o = run(&all);
        assert_eq!(o.status.code(), Some(64), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(named), "{args:?}: {}", stderr(&o));
        assert!(!out.exists());
    }
}

/// `score` on a .tlog cut off mid-record (issue 16): read up to the cut, with the warning
/// `replay` gives on stderr and the bytes left over in its JSON.
#[test]
fn score_reads_a_cut_tlog_up_to_the_cut_and_warns() {
    let src = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/sim-wing-seed3.tlog"
    );
    let whole = std::fs::read(src).unwrap();
    let t = damage_monitor::tlog::parse(&whole, src.as_ref()).unwrap();
    assert_eq!(t.truncated_tail_bytes, 0);
    // The last record (timestamp and frame) loses its last 7 bytes: the rest of it is left over.
    let left_over = 8 + t.frames.last().unwrap().1.len() - 7;
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("score-cut-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cut = dir.join("cut.tlog");
    std::fs::write(&cut, &whole[..whole.len() - 7]).unwrap();
    let cut = cut.to_str().unwrap();
    let text = run(&["score", cut]);
    let json = run(&["score", cut, "--json"]);
    let full = run(&["score", src, "--json"]);
    let _ = std::fs::remove_dir_all(&dir);

    for o in [&text, &json] {
        assert!(o.status.success(), "{}", stderr(o));
        let e = stderr(o);
        assert!(
            e.contains("warning: ")
                && e.contains("cut.tlog")
                && e.contains(&format!("the last {left_over} bytes hold no whole record")),
            "{e}"
        );
    }
    assert!(full.status.success(), "{}", stderr(&full));
    assert!(!stderr(&full).contains("warning"), "{}", stderr(&full));
    let (r, w): (serde_json::Value, serde_json::Value) = (
        serde_json::from_str(&stdout(&json)).unwrap(),
        serde_json::from_str(&stdout(&full)).unwrap(),
    );
    assert_eq!(r["truncated_tail_bytes"], left_over, "{r}");
    assert_eq!(w["truncated_tail_bytes"], 0, "{w}");
    // Read up to the cut: every frame but the last.
    assert_eq!(
        r["ingest"]["frames"].as_u64().unwrap() + 1,
        w["ingest"]["frames"].as_u64().unwrap()
    );
}

/// `score` on a .tlog with a corrupt stretch inside it: the bytes up to where records start
/// again are skipped, counted and warned of, and the flight is scored on either side of them.
#[test]
fn score_skips_a_corrupt_stretch_of_a_tlog_and_counts_it() {
    let src = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/sim-wing-seed3.tlog"
    );
    let mut bytes = std::fs::read(src).unwrap();
    let n = bytes.len();
    // 300 bytes a tenth of the way in, as a bad radio link or a ground station's crash leaves.
    bytes[n / 10..n / 10 + 300].fill(0x42);
    let dir = Dir::new("score-corrupt");
    let bad = dir.join("bad.tlog");
    std::fs::write(&bad, &bytes).unwrap();
    let bad = bad.to_str().unwrap();
    let json = run(&["score", bad, "--json"]);
    let full = run(&["score", src, "--json"]);
    assert!(json.status.success(), "{}", stderr(&json));
    let e = stderr(&json);
    assert!(
        e.contains("warning: ") && e.contains("bad.tlog") && e.contains("held no record (corrupt)"),
        "{e}"
    );
    let (r, w): (serde_json::Value, serde_json::Value) = (
        serde_json::from_str(&stdout(&json)).unwrap(),
        serde_json::from_str(&stdout(&full)).unwrap(),
    );
    // Less than the stretch where a record's head survives it (a frame whose CRC then fails,
    // counted by ingest), more where the next record's timestamp is hit.
    let skipped = r["skipped_bytes"].as_u64().unwrap();
    assert!((200..400).contains(&skipped), "{r}");
    assert_eq!(w["skipped_bytes"], 0, "{w}");
    // The frames lost are the few the stretch held; the wing is still told.
    let lost = w["ingest"]["frames"].as_u64().unwrap() - r["ingest"]["frames"].as_u64().unwrap();
    assert!((1..=12).contains(&lost), "{lost} frames lost");
    let class = |v: &serde_json::Value| v["alerts"][0]["class"].clone();
    assert_eq!(class(&r), "wing", "{r}");
    assert_eq!(class(&r), class(&w));
}

/// Output into a closed pipe (`damage-monitor score F | head`, issue 16): each command stops
/// quietly, with exit 0 as ripgrep does, never a panic (exit 101).
#[test]
fn commands_stop_quietly_when_stdout_is_a_closed_pipe() {
    let tlog = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/sim-wing-seed3.tlog"
    );
    let dir = Dir::new("closed-pipe");
    let csv = dir.join("f.csv");
    let mut cases: Vec<Vec<&str>> = vec![
        vec!["score", tlog],
        vec!["score", tlog, "--json"],
        vec!["validate"],
    ];
    if cfg!(feature = "sim") {
        cases.push(vec![
            "sim",
            "--duration-s",
            "1",
            "--out",
            csv.to_str().unwrap(),
        ]);
    }
    for args in &cases {
        // The read end is closed before the command starts: its first write fails.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_damage-monitor"))
            .args(args)
            .stdout(writer)
            .output()
            .unwrap();
        let e = stderr(&o);
        assert!(!e.contains("panicked"), "{args:?}: {e}");
        assert_eq!(o.status.code(), Some(0), "{args:?}: {e}");
        assert_eq!(e, "", "{args:?}");
    }
}

/// Warnings and errors into a closed pipe on stderr (`damage-monitor score F 2>&1 | head`, where
/// the pipe closes first): the command keeps its own exit code, never a panic (exit 101).
#[test]
fn commands_keep_their_exit_code_when_stderr_is_a_closed_pipe() {
    let dir = Dir::new("closed-stderr");
    // A recording cut mid-record: `score` warns on stderr and scores it (exit 0).
    let whole = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/sim-wing-seed3.tlog"
    ))
    .unwrap();
    let cut = dir.join("cut.tlog");
    std::fs::write(&cut, &whole[..whole.len() - 5]).unwrap();
    let missing = dir.join("missing.tlog");
    for (args, code) in [
        (vec!["score", cut.to_str().unwrap()], 0),
        (vec!["score", missing.to_str().unwrap()], 64),
    ] {
        let open = run(&args);
        assert_eq!(
            open.status.code(),
            Some(code),
            "{args:?}: {}",
            stderr(&open)
        );
        assert!(
            !stderr(&open).is_empty(),
            "{args:?}: nothing on stderr to lose"
        );
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_damage-monitor"))
            .args(&args)
            .stdout(std::process::Stdio::null())
            .stderr(writer)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(code), "{args:?}");
    }
}

/// `soak --report` where the report cannot be written fails at once with exit 64 naming the
/// path, before any flight, not after the soak (issue 16, item 3).
#[test]
#[cfg(feature = "sim")]
fn soak_refuses_a_report_path_it_cannot_write_before_it_starts() {
    let dir = Dir::new("soak-report");
    let folder = dir.path.to_str().unwrap();
    for (report, why) in [
        ("/nonexistent-dir/x.json", "does not exist"),
        (folder, "is a folder"),
    ] {
        let t0 = std::time::Instant::now();
        let o = run(&["soak", "--duration-s", "600", "--report", report]);
        let e = stderr(&o);
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(10),
            "{report}: {:?}",
            t0.elapsed()
        );
        assert_eq!(o.status.code(), Some(64), "{report}: {e}");
        assert!(
            e.contains(&format!("--report {report}")) && e.contains(why),
            "{report}: {e}"
        );
        assert!(!e.contains("panicked"), "{e}");
        assert!(!stdout(&o).contains("soak:"), "{report}: it started");
    }
    assert!(dir.files().is_empty(), "{:?}", dir.files());
}

/// `soak`'s link options are for the closed-loop soak, and PX4's set has no AOA_SSA rate to set:
/// each refused at once with exit 64, naming the option.
#[test]
#[cfg(feature = "sim")]
fn soak_refuses_link_options_that_do_not_apply() {
    let dir = Dir::new("soak-link");
    let report = dir.join("r.json");
    let report = report.to_str().unwrap();
    for (args, named) in [
        (vec!["--autopilot", "px4"], "are for --scenario closed-loop"),
        (vec!["--air-data-hz", "0"], "are for --scenario closed-loop"),
        (
            vec![
                "--scenario",
                "closed-loop",
                "--autopilot",
                "px4",
                "--air-data-hz",
                "0",
            ],
            "PX4 sends no AOA_SSA",
        ),
        (
            vec!["--scenario", "closed-loop", "--air-data-hz", "0.1"],
            "--air-data-hz 0.1 must be 0",
        ),
        // The daemon's defaults give closed-loop flights to the gated flight model.
        (
            vec!["--scenario", "closed-loop", "--rule", "0.5:2"],
            "whose members keep their own rules",
        ),
    ] {
        let mut all = vec!["soak", "--report", report, "--duration-s", "600"];
        all.extend(&args);
        let o = run(&all);
        assert_eq!(o.status.code(), Some(64), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(named), "{args:?}: {}", stderr(&o));
        assert!(!stdout(&o).contains("soak:"), "{args:?}: it started");
    }
}

/// `score --rule` without `--model`: the rule replaces the embedded anytime model's (the one
/// the paper's flight gets), says that the gated flight model keeps its members' rules, and
/// changes the decision.
#[test]
fn score_rule_applies_to_the_models_that_take_one() {
    let tl = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/sim-wing-seed3.tlog"
    );
    let alerts = |extra: &[&str]| {
        let mut a = vec!["score", tl, "--json"];
        a.extend_from_slice(extra);
        let o = run(&a);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(v["model_in_use"], 1, "{v}");
        (v["alerts"].as_array().unwrap().len(), stderr(&o))
    };
    let (n, err) = alerts(&[]);
    assert_eq!(n, 1, "{err}");
    assert!(!err.contains("--rule"), "{err}");
    let (n, err) = alerts(&["--rule", "0.99:100"]);
    assert_eq!(n, 0, "{err}");
    assert!(
        err.contains("applied to the 1 model(s) that are not gated"),
        "{err}"
    );
}

/// `train` and `evaluate` refuse an output they cannot write before they simulate anything,
/// naming it: the model file's folder must exist, and the report folder must be creatable.
#[test]
#[cfg(feature = "train")]
fn train_and_evaluate_refuse_an_unwritable_output_before_they_start() {
    let o = run(&["train", "--out", "/nonexistent-dir/m.bin"]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(64), "{e}");
    assert!(
        e.contains("--out /nonexistent-dir/m.bin") && e.contains("does not exist"),
        "{e}"
    );
    assert!(stdout(&o).is_empty(), "it started: {}", stdout(&o));
    // A report folder under a file cannot be made.
    let dir = Dir::new("eval-out");
    let file = dir.join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let out = file.join("report");
    let out_s = out.to_str().unwrap();
    let m = dir.join("m.bin");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45.bin");
    // `evaluate --out` and `train --report` alike, before any flight.
    for args in [
        vec!["evaluate", "--model", model, "--seed", "5", "--out", out_s],
        vec!["train", "--out", m.to_str().unwrap(), "--report", out_s],
    ] {
        let o = run(&args);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {e}");
        assert!(
            e.contains(&format!("cannot create {}", out.display())),
            "{e}"
        );
        assert!(stdout(&o).is_empty(), "it started: {}", stdout(&o));
    }
    assert!(!m.exists());
}

/// The soak names each false alarm of its nominal hours, and the command it gives flies the
/// flight again and scores it to the same alert. (A model whose rule fires at p > 0.05 for one
/// tick false-alarms within minutes of nominal flight.)
#[test]
#[cfg(feature = "sim")]
fn a_nominal_false_alarm_is_named_and_its_command_reproduces_it() {
    nominal_false_alarm_reproduces("nominal-fa", damage_monitor::soak::SoakConfig::default());
}

/// The same in a closed-loop soak: its nominal flights fly the soak's turbulence and noise, and
/// the command names them.
#[test]
#[cfg(feature = "sim")]
fn a_closed_loop_nominal_false_alarm_is_named_and_its_command_reproduces_it() {
    use damage_monitor::soak::SoakConfig;
    nominal_false_alarm_reproduces(
        "nominal-fa-closed",
        SoakConfig {
            turbulence: damage_monitor::sim::Intensity::LIGHT,
            sensor_noise: true,
            noise_scale: 1.5,
            ..SoakConfig::closed_loop(50.0)
        },
    );
}

#[cfg(feature = "sim")]
fn nominal_false_alarm_reproduces(name: &str, base: damage_monitor::soak::SoakConfig) {
    use damage_monitor::soak::{self, SoakConfig};
    let dir = Dir::new(name);
    let mut model = damage_monitor::model::anytime_model().unwrap();
    let jumpy = damage_monitor::model::rule::Rule::new(0.05, 1);
    // The paper's soak stores the loosened rule in the file; the closed-loop one passes it as
    // `--rule`, which its command must then give `score` too.
    let closed = base.scenario != soak::SoakScenario::Paper;
    if !closed {
        model.rule = jumpy;
    }
    let path = dir.join("jumpy.bin");
    std::fs::write(&path, model.to_bytes()).unwrap();
    model.rule = jumpy;
    let cfg = SoakConfig {
        nominal_hours: 0.1,
        model_path: Some(path.clone()),
        rule: closed.then_some(jumpy),
        ..base
    };
    let n = soak::nominal_hours(
        &cfg,
        &damage_monitor::config::Config::default(),
        std::sync::Arc::new(model),
    )
    .unwrap();
    assert_eq!(n.failed_flights, 0, "{:?}", n.errors);
    assert_eq!(n.false_alarms as usize, n.alarms.len());
    let a = n.alarms.first().expect("the loosened rule false-alarms");
    assert!(
        a.reproduce.contains(&format!("--model {}", path.display())),
        "{}",
        a.reproduce
    );
    assert_eq!(
        a.reproduce.contains("--rule 0.05:1"),
        closed,
        "{}",
        a.reproduce
    );
    // Fly it again as the report says.
    let tl = dir.join("again.tlog");
    let (sim, score) = a.reproduce.split_once(" && ").unwrap();
    let sim = sim.replace("F.tlog", tl.to_str().unwrap());
    let sim: Vec<&str> = sim.split(' ').skip(1).collect();
    let o = run(&sim);
    assert!(o.status.success(), "{}", stderr(&o));
    let score = score.replace("F.tlog", tl.to_str().unwrap());
    let mut score: Vec<&str> = score.split(' ').skip(1).collect();
    score.push("--json");
    let o = run(&score);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let again = v["alerts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| (x["telemetry_t_s"].as_f64().unwrap() - a.telemetry_t_s).abs() < 1e-9)
        .unwrap_or_else(|| panic!("{a:?} not in {v}"));
    assert_eq!(again["class"], a.class.name());
    // A false alarm in the nominal hours fails the soak, named.
    let r = soak::SoakReport {
        damage_events: 1,
        detected: 1,
        nominal: n.clone(),
        ..soak::SoakReport::default()
    };
    let f = r.failures().join("\n");
    assert!(
        f.contains("false alarm in the nominal hours") && f.contains(&a.reproduce),
        "{f}"
    );
}

/// `gate` refuses what cannot be joined, naming the problem, before it flies a test set; the
/// shipped flight model is gated already, so it may be neither a member nor given a `--rule`.
#[test]
#[cfg(feature = "train")]
fn gate_refuses_members_that_cannot_be_joined_and_a_gated_model_refuses_a_rule() {
    let dir = Dir::new("gate-refusals");
    let root = env!("CARGO_MANIFEST_DIR");
    let flight = format!("{root}/models/gtm-flight.bin");
    let paper = format!("{root}/models/gtm-bank45.bin");
    let out = dir.join("g.bin");
    let o = out.to_str().unwrap();
    let set = [
        "--scenario",
        "closed-loop",
        "--seed",
        "1",
        "--flights-per-class",
        "1",
        "--duration-s",
        "30",
    ];
    // (the two members, what follows `--rise 3`, the reason named)
    let cases: [(&str, &[&str], &str); 6] = [
        (&flight, &[], "gated already"),
        (
            &flight,
            &["--envelope-seed", "0"],
            "(seeds 0 to 2) must not be the test set (1)",
        ),
        (&paper, &[], "must read the autopilot's commands"),
        (
            &flight,
            &["--gate-channel", "q_dps"],
            "not one of the autopilot's commands",
        ),
        (&flight, &["--gate-channel", "flaps"], "is not a channel"),
        (&flight, &["--fall", "4"], "fall <= rise"),
    ];
    for (member, extra, needle) in cases {
        let mut all = vec!["gate", "--calm", member, "--rough", member, "--rise", "3"];
        all.extend(extra);
        all.extend(set);
        all.extend(["--out", o]);
        let r = run(&all);
        let e = stderr(&r);
        assert_eq!(r.status.code(), Some(64), "{all:?}: {e}");
        assert!(e.contains(needle), "{all:?}: {e}");
        assert!(!out.exists(), "{all:?} wrote a model");
    }
    let tl = dir.join("n.tlog");
    let r = run(&[
        "sim",
        "--scenario",
        "closed-loop",
        "--duration-s",
        "10",
        "--attitude-hz",
        "50",
        "--tlog",
        tl.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", stderr(&r));
    let r = run(&[
        "score",
        tl.to_str().unwrap(),
        "--model",
        &flight,
        "--rule",
        "0.5:2",
    ]);
    assert_eq!(r.status.code(), Some(64), "{}", stderr(&r));
    assert!(stderr(&r).contains("gated"), "{}", stderr(&r));
    // `bench` times both members: the still-air flight gives the calm one every window.
    let r = run(&[
        "bench",
        "--model",
        &flight,
        "--ticks",
        "40",
        "--seconds",
        "0",
        "--gap-seconds",
        "0",
        "--json",
    ]);
    assert!(r.status.success(), "{}", stderr(&r));
    let v: serde_json::Value = serde_json::from_str(&stdout(&r)).unwrap();
    let (calm, rough) = (&v["scorer_alone"], &v["scorer_alone_rough"]);
    let counts =
        |a: &serde_json::Value| (a["windows_scored"].as_u64(), a["rough_windows"].as_u64());
    assert_eq!(counts(calm), (Some(40), Some(0)), "{v}");
    assert_eq!(counts(rough), (Some(40), Some(40)), "{v}");
    assert_eq!(rough["allocations_per_tick"], 0.0);
}
