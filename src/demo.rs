//! `damage-monitor demo`: the main job on embedded defaults. The daemon runs in-process on a
//! loopback UDP port with its embedded models (it chooses the anytime model for these
//! open-loop flights, flown as in MANUAL); one simulated 8 s flight per class is
//! streamed to it as an autopilot would (MAVLink 2 at 200 Hz, damage at 5 s); the daemon's
//! STATUSTEXT alerts are printed as they arrive on the autopilot's socket; the report is the
//! table of class, alert and detection time after onset on the wall clock.

use std::fmt;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;
use serde::Serialize;

use crate::config::Config;
use crate::daemon::{Daemon, DaemonError, Report};
use crate::model::Model;
use crate::replay::{AutopilotEncoder, Pacing, WireFormat, send_flight};
use crate::sim::{self, DesignPoint, FlightSpec, SimError};
use crate::telemetry::DamageCase;

/// Damage onset of every demo flight, s.
const ONSET_S: f64 = 5.0;

/// How to run the demo.
#[derive(Debug, Clone, Copy)]
pub struct DemoOptions {
    /// Times real time, in (0, 20].
    pub speed: f64,
    /// Design point seed.
    pub seed: u64,
}

/// Why the demo could not run.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The options are out of range (exit 64).
    #[error("{0}")]
    Options(String),
    /// A flight could not be simulated.
    #[error("cannot simulate a demo flight: {0}")]
    Sim(#[from] SimError),
    /// The daemon did not start.
    #[error(transparent)]
    Daemon(#[from] DaemonError),
    /// A socket or the scratch folder.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

/// One flight of the demo.
#[derive(Debug, Clone, Serialize)]
pub struct DemoRow {
    /// The class flown.
    pub class: DamageCase,
    /// The first damage STATUSTEXT after the onset, if any.
    pub alert: Option<String>,
    /// Its wall-clock delay after the onset, s.
    pub detection_s: Option<f64>,
}

/// What the demo saw.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// One row per class.
    pub rows: Vec<DemoRow>,
    /// The model the daemon chose for the stream (the paper's open-loop flights, their
    /// surfaces held as in MANUAL: the anytime model).
    pub model: String,
    /// The daemon's own report.
    pub daemon: Report,
    /// Where the alert log is.
    pub alert_log: std::path::PathBuf,
}

/// Run the demo, writing progress (each STATUSTEXT as it arrives) to `out`. Once `out` fails
/// (a closed pipe) no further flight is flown: the report holds the rows so far.
///
/// # Errors
/// [`DemoError::Options`] for a speed out of range; otherwise what stopped it.
pub fn run(
    models: Vec<(Arc<Model>, String)>,
    o: &DemoOptions,
    out: &Mutex<dyn Write + Send>,
) -> Result<DemoReport, DemoError> {
    if !(o.speed.is_finite() && o.speed > 0.0 && o.speed <= 20.0) {
        return Err(DemoError::Options(format!(
            "--speed {} must be in (0, 20]",
            o.speed
        )));
    }
    let io = |what: &'static str| move |source| DemoError::Io { what, source };
    // Whether the line was written.
    let say = |line: String| match out.lock() {
        Ok(mut w) => writeln!(w, "{line}").is_ok(),
        Err(_) => false,
    };
    let design = DesignPoint::from_seed(o.seed);
    let dir = std::env::temp_dir().join(format!("damage-monitor-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(io("cannot create the demo folder"))?;
    let mut cfg = Config::default();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    let (models, names): (Vec<Arc<Model>>, Vec<String>) = models.into_iter().unzip();
    let daemon = Daemon::start_choosing(&cfg, models.clone())?;
    let to = daemon.local_addr();
    say(format!(
        "daemon listening on udpin:{to} with its models, the first the stream fits scoring: {}",
        names
            .iter()
            .zip(&models)
            .map(|(n, m)| format!(
                "{n} ({} Hz, {} components, {} trees{})",
                m.sample_rate_hz,
                m.projection.n_components(),
                m.forest.n_trees(),
                if m.features.channels.commands() {
                    ", for a stream under the autopilot with its commands"
                } else {
                    ""
                }
            ))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    say(format!(
        "streaming one 8 s flight per class as MAVLink at {}x real time; damage at {ONSET_S} s:",
        o.speed
    ));
    let sock =
        std::net::UdpSocket::bind("127.0.0.1:0").map_err(io("cannot bind the autopilot socket"))?;
    sock.set_read_timeout(Some(Duration::from_millis(5)))
        .map_err(io("cannot set the socket's timeout"))?;
    let rx = sock.try_clone().map_err(io("cannot clone the socket"))?;
    let stop = AtomicBool::new(false);
    let onset_at: Mutex<Option<Instant>> = Mutex::new(None);
    let first_alert: Mutex<Option<(String, f64)>> = Mutex::new(None);
    let flown = std::thread::scope(|scope| {
        scope.spawn(|| listen(&rx, &stop, &onset_at, &first_alert, &say));
        let flown = fly(&sock, to, design, o.speed, &onset_at, &first_alert, &say);
        stop.store(true, Ordering::SeqCst);
        flown
    });
    let report = daemon.stop();
    Ok(DemoReport {
        rows: flown?,
        model: names.get(report.model_in_use).cloned().unwrap_or_default(),
        daemon: report,
        alert_log: cfg.alerts.file,
    })
}

/// Stream one flight per class, noting the first alert after each onset; stop where the
/// output fails.
fn fly(
    sock: &std::net::UdpSocket,
    to: std::net::SocketAddr,
    design: DesignPoint,
    speed: f64,
    onset_at: &Mutex<Option<Instant>>,
    first_alert: &Mutex<Option<(String, f64)>>,
    say: &impl Fn(String) -> bool,
) -> Result<Vec<DemoRow>, DemoError> {
    let mut rows = Vec::new();
    for d in DamageCase::ALL {
        let f = sim::simulate(&FlightSpec::paper(design, d))?.flight;
        if !say(format!("  flight: {d}")) {
            break;
        }
        if let Ok(mut f) = first_alert.lock() {
            *f = None;
        }
        let start = Instant::now();
        if let Ok(mut o) = onset_at.lock() {
            *o = Some(start + Duration::from_secs_f64(ONSET_S / speed));
        }
        send_flight(
            sock,
            to,
            &f,
            WireFormat::Mavlink,
            Pacing {
                every: 1,
                speed,
                t_offset_s: 0.0,
            },
            // The paper's open-loop flight, its surfaces held: MANUAL.
            &mut AutopilotEncoder::new(1).in_mode(crate::replay::FlightMode::of(&f)),
        )
        .map_err(|source| DemoError::Io {
            what: "cannot send a flight",
            source,
        })?;
        std::thread::sleep(Duration::from_millis(400));
        let alert = first_alert.lock().ok().and_then(|f| f.clone());
        rows.push(DemoRow {
            class: d,
            detection_s: alert.as_ref().map(|a| a.1),
            alert: alert.map(|a| a.0),
        });
    }
    Ok(rows)
}

/// The autopilot's side: print every STATUSTEXT, and note the first damage alert after onset.
fn listen(
    rx: &std::net::UdpSocket,
    stop: &AtomicBool,
    onset_at: &Mutex<Option<Instant>>,
    first_alert: &Mutex<Option<(String, f64)>>,
    say: &impl Fn(String) -> bool,
) {
    let mut buf = [0u8; 1024];
    while !stop.load(Ordering::SeqCst) {
        let Ok((n, _)) = rx.recv_from(&mut buf) else {
            continue;
        };
        let mut r = mavlink::MavlinkReader::new(&buf[..n]);
        while let Ok((_, MavMessage::STATUSTEXT(s))) = r.read_any_message::<MavMessage>() {
            let text = s
                .text
                .to_str()
                .unwrap_or("")
                .trim_end_matches('\0')
                .to_string();
            let since = onset_at
                .lock()
                .ok()
                .and_then(|o| *o)
                .map(|o| o.elapsed().as_secs_f64());
            match since {
                Some(dt) if text.starts_with("DAMAGE") => {
                    say(format!(
                        "    STATUSTEXT {:?}: {text}  ({dt:.2} s after onset, wall clock)",
                        s.severity
                    ));
                    if let Ok(mut f) = first_alert.lock() {
                        f.get_or_insert((text.clone(), dt));
                    }
                }
                _ => {
                    say(format!("    STATUSTEXT {:?}: {text}", s.severity));
                }
            }
        }
    }
}

impl fmt::Display for DemoReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "\n{:<11} {:<28} {:>26}",
            "class", "alert", "detection after onset (s)"
        )?;
        for r in &self.rows {
            match (&r.alert, r.detection_s) {
                (Some(text), Some(dt)) => {
                    writeln!(f, "{:<11} {:<28} {:>26.2}", r.class.name(), text, dt)?
                }
                _ => writeln!(f, "{:<11} {:<28} {:>26}", r.class.name(), "none", "-")?,
            }
        }
        let d = &self.daemon;
        writeln!(
            f,
            "\nscored by {} ({} change(s) of model)",
            self.model, d.model_switches
        )?;
        writeln!(
            f,
            "ticks {}, overruns {}, skipped {}, tick compute median/p99/max {:.0}/{:.0}/{:.0} us, samples {}, ring drops {}",
            d.ticks,
            d.overruns,
            d.skipped_ticks,
            d.tick_compute_us.median,
            d.tick_compute_us.p99,
            d.tick_compute_us.max,
            d.ingest.samples,
            d.ring_drops
        )?;
        write!(f, "alert log: {}", self.alert_log.display())
    }
}
