//! The onboard service: the I/O shell around the pure core.
//!
//! Three threads, one way:
//!
//! ```text
//! ingest thread:  link (UDP, TCP, serial) -> ingest::Pipeline (decode MAVLink / native,
//!                   assemble, resample) -> optional .tlog recording
//!                   -> ring (bounded lock-free queue; WhenFull::DropNewest on the wall clock,
//!                      WhenFull::Block on the telemetry clock; drops counted)
//! scorer thread:  wall clock: absolute 20 Hz schedule: drain ring -> ScorerCore::tick
//!                 telemetry clock: a tick whenever telemetry time passes the next tick time
//!                   -> event queue (bounded, drop-newest when full, counted)
//! alert thread:   event -> alert log (fsync) -> STATUSTEXT to the autopilot and every peer;
//!                   latched alert repeated; own HEARTBEAT at 1 Hz; optional NAMED_VALUE_FLOAT
//!                   probabilities and MAV_CMD_SET_MESSAGE_INTERVAL requests
//! ```
//!
//! [`Daemon::start`] takes the configuration and the model and returns a handle; [`run`]
//! blocks until its shutdown token is triggered. Both stop the same way: ingest stops, the
//! scorer finishes its tick, the alert thread flushes what it has, and the report comes back.

mod alerts;
mod ingest;
mod os;
mod scorer;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam::channel::bounded;

use crate::alert::{AlertLog, Framer};
use crate::config::{Clock, Config, ConfigError, parse_listen};
use crate::ingest::{Continuity, Counters};
use crate::link;
use crate::model::Model;
use crate::model::rule::MAX_CLASSES;
use crate::ring::{Ring, WhenFull};
use crate::scorer::{Detection, MonitorState};
use crate::shutdown::Shutdown;
use crate::stats::{Spread, percentiles};
use crate::telemetry::Sample;
use crate::tlog::Recorder;
use alerts::{AlertOut, AlertStats, alert_loop};
use ingest::{IngestStats, ingest_loop};
use os::{pin, realtime};
use scorer::{ScorerStats, telemetry_loop, wall_loop};

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A socket or file could not be opened.
    #[error("{what}: {source}")]
    Io {
        /// What was being opened.
        what: String,
        /// The error.
        source: std::io::Error,
    },
}

/// One sample handed from ingest to the scorer, on the grid of the model it is for.
#[derive(Debug, Clone, Copy)]
struct Handoff {
    t: f64,
    sample: Sample,
    continuity: Continuity,
    /// Index of the model (in the configuration's order) whose grid the sample is on.
    model: u8,
}

/// Something the scorer tells the alert thread.
#[derive(Debug, Clone, Copy)]
enum Event {
    State(MonitorState),
    Damage(Detection),
    /// Class probabilities of one scored window (telemetry time of its last sample), its
    /// envelope ratio and the implied weight, lb.
    Proba(f64, [f32; MAX_CLASSES], Option<f32>, Option<f32>),
    /// The scorer went over to this model (index, grid rate in Hz; whether it is the first
    /// choice, made before any sample was scored).
    Model(usize, f64, bool),
}

/// What the daemon did, returned when it stops.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Report {
    /// Ingest counters (with `model.alternatives`, those of the chosen model's pipeline, as
    /// are the stale, too-slow and no-commands counts and the diagnosis).
    pub ingest: Counters,
    /// Samples made stale by a missing message group.
    pub stale_samples: u64,
    /// Samples refused because ATTITUDE came too slowly for the model's grid
    /// (`ingest.max_interpolated_periods`).
    pub too_slow_samples: u64,
    /// Samples refused because their commands were not known, for a model that reads them
    /// (no SERVO_OUTPUT_RAW within `ingest.stale_s`).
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
    /// Where alpha and sideslip came from (`ingest.air_data`).
    pub air_data: crate::ingest::AirDataUse,
    /// The model scoring at the end, by its index in the order the daemon was given (`model.path`
    /// or the embedded three, then `model.alternatives`; [`crate::model::load_set`]).
    pub model_in_use: usize,
    /// Times the stream's rates made the daemon change models.
    pub model_switches: u64,
    /// Grid samples held back while the stream's rates did not yet tell which model fits it
    /// (several models; [`crate::ingest::Choice`]).
    pub held_samples: u64,
    /// Samples dropped because the ring was full.
    pub ring_drops: u64,
    /// Times ingest waited for the scorer (telemetry clock only).
    pub ring_waits: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks whose compute exceeded the tick period.
    pub overruns: u64,
    /// Windows scored: one per tick period of telemetry, whichever tick scored it.
    pub windows_scored: u64,
    /// Windows dropped unscored: the scorer fell more than
    /// [`crate::scorer::MAX_PENDING_WINDOWS`] periods behind the telemetry, or it went stale
    /// while they waited.
    pub lagged_windows: u64,
    /// Windows scored beyond the model's envelope limits (models with an envelope).
    pub outside_windows: u64,
    /// Times the monitor went OUT_OF_ENVELOPE.
    pub out_of_envelope_entries: u64,
    /// Of the windows outside, those whose implied weight was outside the model's weight check
    /// (models with one).
    pub weight_outside_windows: u64,
    /// Windows a gated model scored with its rough-air member.
    pub rough_windows: u64,
    /// Times a gated model changed member (each restarts the rule's streaks).
    pub member_switches: u64,
    /// Ticks that scored two windows, catching up after the telemetry arrived late.
    pub catch_up_ticks: u64,
    /// Ticks skipped because the scorer woke too late for them (wall clock) or inside a long
    /// silence (telemetry clock).
    pub skipped_ticks: u64,
    /// Ticks that woke more than 1 ms late.
    pub late_ticks: u64,
    /// Tick compute time, microseconds: median, 99th percentile, maximum.
    pub tick_compute_us: Spread,
    /// The same over the ticks that scored exactly one window: one window's cost, where
    /// `tick_compute_us` also counts the ticks that scored none (waiting for telemetry) or two
    /// (catching up). NaN (`null` in JSON) when no tick scored one.
    pub tick_compute_one_window_us: Spread,
    /// Tick lateness, microseconds: median, 99th percentile, maximum (0 on the telemetry
    /// clock).
    pub tick_lateness_us: Spread,
    /// Events dropped because the alert queue was full.
    pub event_drops: u64,
    /// Damage alerts written and sent (first sends, not repeats).
    pub damage_alerts: u64,
    /// STATUSTEXT frames sent (alerts, repeats, state changes).
    pub statustext_sent: u64,
    /// Alert-log writes that failed.
    pub alert_log_errors: u64,
    /// Link read errors other than timeouts.
    pub link_read_errors: u64,
    /// TCP connections made or UDP peers first heard from.
    pub link_connections: u64,
    /// Frames recorded to the .tlog.
    pub recorded_frames: u64,
    /// Recording write errors.
    pub record_errors: u64,
    /// Final state.
    pub state: Option<MonitorState>,
    /// Latched detection at the end.
    pub detection: Option<Detection>,
    /// Every damage alert the scorer raised.
    pub alerts: Vec<Detection>,
    /// Why the telemetry could not be (fully) used ([`crate::ingest::Pipeline::diagnosis`]); empty when every
    /// ATTITUDE made a sample.
    pub diagnosis: Vec<String>,
}

/// A running daemon.
#[derive(Debug)]
pub struct Daemon {
    local: SocketAddr,
    shutdown: Shutdown,
    ingest: Option<JoinHandle<IngestStats>>,
    scorer: Option<JoinHandle<ScorerStats>>,
    alerts: Option<JoinHandle<AlertStats>>,
    ring: Arc<Ring<Handoff>>,
}

fn spawn<T: Send + 'static>(
    name: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, DaemonError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|source| DaemonError::Io {
            what: format!("{name} thread"),
            source,
        })
}

impl Daemon {
    /// Open the link and the alert log (and the recording), and start the threads.
    ///
    /// # Errors
    /// [`DaemonError::Config`] for a bad configuration, [`DaemonError::Io`] if the link, the
    /// alert log or the recording cannot be opened.
    pub fn start(config: &Config, model: Arc<Model>) -> Result<Daemon, DaemonError> {
        Daemon::start_choosing(config, vec![model])
    }

    /// [`Daemon::start`] with several models in order of preference
    /// ([`crate::model::load_set`]): the daemon scores with the first the stream fits
    /// ([`crate::ingest::Choice`]: ATTITUDE's rate, and for a model that reads the commands
    /// SERVO_OUTPUT_RAW and the autopilot's mode), nothing until the stream tells which, and
    /// changes when the stream does (the window then fills again on the new grid).
    ///
    /// # Errors
    /// As [`Daemon::start`]; no model, or more than 255, is a configuration error.
    pub fn start_choosing(config: &Config, models: Vec<Arc<Model>>) -> Result<Daemon, DaemonError> {
        if models.is_empty() || models.len() > usize::from(u8::MAX) {
            return Err(DaemonError::Config(ConfigError::Invalid {
                path: PathBuf::new(),
                problems: vec![format!("{} models: 1 to 255 are taken", models.len())],
            }));
        }
        let model = models[0].clone();
        let problems = config.problems();
        if !problems.is_empty() {
            return Err(DaemonError::Config(ConfigError::Invalid {
                path: PathBuf::new(),
                problems,
            }));
        }
        let endpoint = parse_listen(&config.ingest.listen).map_err(|e| {
            DaemonError::Config(ConfigError::Invalid {
                path: PathBuf::new(),
                problems: vec![e],
            })
        })?;
        let (rx, tx, local) = link::open(&endpoint).map_err(|e| DaemonError::Io {
            what: format!("cannot open the telemetry link {}", e.endpoint),
            source: e.source,
        })?;
        if endpoint.is_exposed() {
            tracing::warn!(link = %endpoint, "The telemetry link is not on loopback: telemetry from the network is accepted and alerts go onto it");
        }
        let log = AlertLog::open(&config.alerts.file).map_err(|source| DaemonError::Io {
            what: format!("cannot open the alert log {}", config.alerts.file.display()),
            source,
        })?;
        let recorder = match &config.record.path {
            Some(p) => Some(
                Recorder::open(p, config.record.rotate_bytes, config.record.keep_files).map_err(
                    |source| DaemonError::Io {
                        what: format!("cannot open the telemetry recording {}", p.display()),
                        source,
                    },
                )?,
            ),
            None => None,
        };

        let shutdown = Shutdown::new();
        let when_full = match config.scorer.clock {
            Clock::Wall => WhenFull::DropNewest,
            Clock::Telemetry => WhenFull::Block,
        };
        let ring = Arc::new(Ring::<Handoff>::new(
            config.ingest.queue_capacity,
            when_full,
        ));
        let (etx, erx) = bounded::<Event>(1024);

        let pipelines = models
            .iter()
            .map(|m| config.pipeline(m))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| DaemonError::Config(e.into()))?;
        let signing_key = pipelines[0].signing_key();
        let pipeline = crate::ingest::Choice::new(pipelines);
        let reads_commands = models.iter().any(|m| m.features.channels.commands());
        if let Some(k) = &config.ingest.signing_key_file {
            tracing::info!(key_file = %k.display(), "MAVLink 2 signing: required on the telemetry link, and every frame sent is signed");
        }
        let ingest = {
            let (ring, sd) = (ring.clone(), shutdown.clone());
            let cpu = config.scorer.cpu;
            spawn("ingest", move || {
                if let Some(c) = cpu {
                    pin(c, false);
                }
                ingest_loop(rx, pipeline, recorder, &ring, &sd)
            })?
        };
        let scorer = {
            let (ring, sd) = (ring.clone(), shutdown.clone());
            let cfg = config.scorer.clone();
            let proba = config.alerts.named_value_float;
            let models = models.clone();
            spawn("scorer", move || {
                if let Some(c) = cfg.cpu {
                    pin(c, true);
                }
                if let Some(p) = cfg.realtime_priority {
                    realtime(p);
                }
                match cfg.clock {
                    Clock::Wall => wall_loop(models, &cfg, proba, &ring, &etx, &sd),
                    Clock::Telemetry => telemetry_loop(models, &cfg, proba, &ring, &etx, &sd),
                }
            })?
        };
        let alerts = {
            let cfg = config.alerts.clone();
            let autopilot = config.ingest.autopilot_system_id;
            let rate = config.ingest.request_message_rate_hz;
            let commands = reads_commands;
            let sd = shutdown.clone();
            let cpu = config.scorer.cpu;
            let mut framer = Framer::new(cfg.system_id);
            if let Some(key) = signing_key {
                framer = framer.signed(key);
            }
            spawn("alerts", move || {
                if let Some(c) = cpu {
                    pin(c, false);
                }
                let out = AlertOut {
                    log,
                    link: tx,
                    framer,
                };
                alert_loop(out, &cfg, autopilot, rate, commands, &erx, &sd)
            })?
        };
        tracing::info!(link = %endpoint, %local, clock = ?config.scorer.clock, window = model.window_samples(), rate_hz = model.sample_rate_hz, "Monitoring started");
        Ok(Daemon {
            local,
            shutdown,
            ingest: Some(ingest),
            scorer: Some(scorer),
            alerts: Some(alerts),
            ring,
        })
    }

    /// The local address of the link (UDP: where telemetry goes; TCP listener: where clients
    /// connect; otherwise unspecified).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// A token that stops this daemon.
    pub fn shutdown_token(&self) -> Shutdown {
        self.shutdown.clone()
    }

    /// Stop and report.
    pub fn stop(mut self) -> Report {
        self.shutdown.trigger();
        let i = self
            .ingest
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let mut s = self
            .scorer
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let a = self
            .alerts
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        Report {
            ingest: i.counters,
            stale_samples: i.stale,
            too_slow_samples: i.too_slow,
            no_commands_samples: i.no_commands,
            manual_samples: i.manual,
            wingless_samples: i.wingless,
            hover_samples: i.hover,
            air_data: i.air_data,
            diagnosis: i.diagnosis,
            model_in_use: i.model_in_use,
            model_switches: i.model_switches,
            held_samples: i.held_samples,
            ring_drops: self.ring.drops(),
            ring_waits: self.ring.waits(),
            ticks: s.ticks,
            overruns: s.overruns,
            windows_scored: s.windows_scored,
            lagged_windows: s.lagged_windows,
            outside_windows: s.outside_windows,
            out_of_envelope_entries: s.out_of_envelope_entries,
            weight_outside_windows: s.weight_outside_windows,
            rough_windows: s.rough_windows,
            member_switches: s.member_switches,
            catch_up_ticks: s.catch_up_ticks,
            skipped_ticks: s.skipped,
            late_ticks: s.late,
            tick_compute_us: percentiles(&mut s.compute_us),
            tick_compute_one_window_us: percentiles(&mut s.one_window_compute_us),
            tick_lateness_us: percentiles(&mut s.lateness_us),
            event_drops: s.event_drops,
            damage_alerts: a.damage_alerts,
            statustext_sent: a.statustext_sent,
            alert_log_errors: a.log_errors,
            link_read_errors: i.read_errors,
            link_connections: i.connections,
            recorded_frames: i.recorded,
            record_errors: i.record_errors,
            state: s.state,
            detection: s.detection,
            alerts: s.alerts,
        }
    }
}

/// Run with `models` in order of preference ([`Daemon::start_choosing`]) until `shutdown` is
/// triggered, calling `ready` once the link is open and the threads
/// run, and `alive` every 20 ms while running (the service's watchdog ping).
///
/// # Errors
/// As [`Daemon::start`].
pub fn run(
    config: &Config,
    models: Vec<Arc<Model>>,
    shutdown: Shutdown,
    ready: impl FnOnce(SocketAddr),
    mut alive: impl FnMut(),
) -> Result<Report, DaemonError> {
    let d = Daemon::start_choosing(config, models)?;
    ready(d.local_addr());
    while !shutdown.is_triggered() {
        std::thread::sleep(Duration::from_millis(20));
        alive();
    }
    Ok(d.stop())
}
