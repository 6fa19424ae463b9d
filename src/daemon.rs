//! The onboard service: the I/O shell around the pure core.
//!
//! Three threads, one way:
//!
//! ```text
//! ingest thread:  UDP socket -> decode (MAVLink / native) -> assemble -> resample
//!                   -> ring (bounded lock-free queue, drop-newest when full, counted)
//! scorer thread:  absolute 20 Hz schedule: drain ring -> ScorerCore::tick -> events
//!                   -> event queue (bounded, drop-newest when full, counted)
//! alert thread:   event -> alert log (fsync) -> STATUSTEXT to the autopilot and every peer;
//!                   latched alert repeated; own HEARTBEAT at 1 Hz
//! ```
//!
//! [`Daemon::start`] takes the configuration and the model and returns a handle; [`run`]
//! blocks until its shutdown token is triggered. Both stop the same way: ingest stops, the
//! scorer finishes its tick, the alert thread flushes what it has, and the report comes back.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam::channel::{Receiver, Sender, TrySendError, bounded};
use crossbeam::queue::ArrayQueue;
use mavlink::dialects::ardupilotmega::MavSeverity;

use crate::alert::{self, AlertLog, AlertRecord};
use crate::config::{Config, parse_listen};
use crate::ingest::{self, Assembler, Continuity, Counters, Resampler};
use crate::model::Model;
use crate::scorer::{Detection, MonitorState, ScorerCore};
use crate::telemetry::Sample;

/// A shutdown token: cheap to clone, triggered once.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// A token not yet triggered.
    pub fn new() -> Shutdown {
        Shutdown::default()
    }
    /// Ask everything to stop.
    pub fn trigger(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
    /// Whether a stop was asked for.
    pub fn is_triggered(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
    /// The flag itself, for a signal handler to set.
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.0.clone()
    }
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The configuration is unusable.
    #[error("{0}")]
    Config(String),
    /// A socket or file could not be opened.
    #[error("{what}: {source}")]
    Io {
        /// What was being opened.
        what: String,
        /// The error.
        source: std::io::Error,
    },
}

/// One sample handed from ingest to the scorer.
#[derive(Debug, Clone, Copy)]
struct Handoff {
    t: f64,
    sample: Sample,
    continuity: Continuity,
}

/// Something the scorer tells the alert thread.
#[derive(Debug, Clone, Copy)]
enum Event {
    State(MonitorState),
    Damage(Detection),
}

/// What the daemon did, returned when it stops.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Report {
    /// Ingest counters.
    pub ingest: Counters,
    /// Samples made stale by a missing message group.
    pub stale_samples: u64,
    /// Samples dropped because the ring was full.
    pub ring_drops: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks whose compute exceeded the tick period.
    pub overruns: u64,
    /// Ticks skipped because the scorer woke too late for them.
    pub skipped_ticks: u64,
    /// Ticks that woke more than 1 ms late.
    pub late_ticks: u64,
    /// Tick compute time, microseconds: median, 99th percentile, maximum.
    pub tick_compute_us: [f64; 3],
    /// Tick lateness, microseconds: median, 99th percentile, maximum.
    pub tick_lateness_us: [f64; 3],
    /// Events dropped because the alert queue was full.
    pub event_drops: u64,
    /// Damage alerts written and sent (first sends, not repeats).
    pub damage_alerts: u64,
    /// STATUSTEXT frames sent (alerts, repeats, state changes).
    pub statustext_sent: u64,
    /// Alert-log writes that failed.
    pub alert_log_errors: u64,
    /// Final state.
    pub state: Option<MonitorState>,
    /// Latched detection at the end.
    pub detection: Option<(String, f32, f64)>,
}

/// A running daemon.
#[derive(Debug)]
pub struct Daemon {
    local: SocketAddr,
    shutdown: Shutdown,
    ingest: Option<JoinHandle<(Counters, u64)>>,
    scorer: Option<JoinHandle<ScorerStats>>,
    alerts: Option<JoinHandle<AlertStats>>,
    ring_drops: Arc<AtomicU64>,
}

#[derive(Debug, Default)]
struct ScorerStats {
    ticks: u64,
    overruns: u64,
    skipped: u64,
    late: u64,
    compute_us: Vec<f64>,
    lateness_us: Vec<f64>,
    event_drops: u64,
    state: Option<MonitorState>,
    detection: Option<Detection>,
}

#[derive(Debug, Default)]
struct AlertStats {
    damage_alerts: u64,
    statustext_sent: u64,
    log_errors: u64,
}

/// Median, 99th percentile and maximum (sorts in place, unstable: no allocation).
fn percentiles(v: &mut [f64]) -> [f64; 3] {
    v.sort_unstable_by(f64::total_cmp);
    let q = |p: f64| {
        if v.is_empty() {
            f64::NAN
        } else {
            v[((v.len() - 1) as f64 * p).round() as usize]
        }
    };
    [q(0.5), q(0.99), v.last().copied().unwrap_or(f64::NAN)]
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl Daemon {
    /// Bind, open the alert log and start the threads.
    ///
    /// # Errors
    /// [`DaemonError::Config`] for a bad configuration, [`DaemonError::Io`] if the socket or the
    /// alert log cannot be opened.
    pub fn start(config: &Config, model: Arc<Model>) -> Result<Daemon, DaemonError> {
        let problems = config.problems();
        if !problems.is_empty() {
            return Err(DaemonError::Config(problems.join("; ")));
        }
        let addr = parse_listen(&config.ingest.listen).map_err(DaemonError::Config)?;
        let socket = UdpSocket::bind(addr).map_err(|source| DaemonError::Io {
            what: format!("cannot bind {addr}"),
            source,
        })?;
        if !addr.ip().is_loopback() {
            tracing::warn!(%addr, "Listening on a non-loopback address: telemetry from the network is accepted");
        }
        socket
            .set_read_timeout(Some(Duration::from_millis(20)))
            .map_err(|source| DaemonError::Io {
                what: "socket timeout".into(),
                source,
            })?;
        let local = socket.local_addr().map_err(|source| DaemonError::Io {
            what: "socket address".into(),
            source,
        })?;
        let send_socket = socket.try_clone().map_err(|source| DaemonError::Io {
            what: "socket clone".into(),
            source,
        })?;
        let log = AlertLog::open(&config.alerts.file).map_err(|source| DaemonError::Io {
            what: format!("cannot open the alert log {}", config.alerts.file.display()),
            source,
        })?;

        let shutdown = Shutdown::new();
        let ring = Arc::new(ArrayQueue::<Handoff>::new(config.ingest.queue_capacity));
        let ring_drops = Arc::new(AtomicU64::new(0));
        let peers: Arc<Mutex<Vec<SocketAddr>>> = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = bounded::<Event>(256);

        let ingest = {
            let (ring, drops, peers, sd) = (
                ring.clone(),
                ring_drops.clone(),
                peers.clone(),
                shutdown.clone(),
            );
            let cfg = config.ingest.clone();
            let rate = model.sample_rate_hz;
            std::thread::Builder::new()
                .name("ingest".into())
                .spawn(move || ingest_loop(socket, &cfg, rate, &ring, &drops, &peers, &sd))
                .map_err(|source| DaemonError::Io {
                    what: "ingest thread".into(),
                    source,
                })?
        };
        let scorer = {
            let (ring, drops, sd) = (ring.clone(), ring_drops.clone(), shutdown.clone());
            let max_age = config.scorer.max_age_s;
            let summary = config.scorer.summary_interval_s;
            let model = model.clone();
            std::thread::Builder::new()
                .name("scorer".into())
                .spawn(move || scorer_loop(model, max_age, summary, &ring, &drops, &tx, &sd))
                .map_err(|source| DaemonError::Io {
                    what: "scorer thread".into(),
                    source,
                })?
        };
        let alerts = {
            let cfg = config.alerts.clone();
            let autopilot_sys = config.ingest.autopilot_system_id;
            let sd = shutdown.clone();
            std::thread::Builder::new()
                .name("alerts".into())
                .spawn(move || alert_loop(log, send_socket, &cfg, autopilot_sys, &rx, &peers, &sd))
                .map_err(|source| DaemonError::Io {
                    what: "alert thread".into(),
                    source,
                })?
        };
        tracing::info!(%local, window = model.window_samples(), rate_hz = model.sample_rate_hz, "Monitoring started");
        Ok(Daemon {
            local,
            shutdown,
            ingest: Some(ingest),
            scorer: Some(scorer),
            alerts: Some(alerts),
            ring_drops,
        })
    }

    /// The address telemetry goes to.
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
        let (ingest, stale) = self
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
            ingest,
            stale_samples: stale,
            ring_drops: self.ring_drops.load(Ordering::SeqCst),
            ticks: s.ticks,
            overruns: s.overruns,
            skipped_ticks: s.skipped,
            late_ticks: s.late,
            tick_compute_us: percentiles(&mut s.compute_us),
            tick_lateness_us: percentiles(&mut s.lateness_us),
            event_drops: s.event_drops,
            damage_alerts: a.damage_alerts,
            statustext_sent: a.statustext_sent,
            alert_log_errors: a.log_errors,
            state: s.state,
            detection: s
                .detection
                .map(|d| (d.class.name().to_string(), d.probability, d.telemetry_t_s)),
        }
    }
}

/// Run until `shutdown` is triggered, calling `ready` once the socket is bound and the threads
/// run, and `alive` every 20 ms while running (the service's watchdog ping).
///
/// # Errors
/// As [`Daemon::start`].
pub fn run(
    config: &Config,
    model: Arc<Model>,
    shutdown: Shutdown,
    ready: impl FnOnce(SocketAddr),
    mut alive: impl FnMut(),
) -> Result<Report, DaemonError> {
    let d = Daemon::start(config, model)?;
    ready(d.local_addr());
    while !shutdown.is_triggered() {
        std::thread::sleep(Duration::from_millis(20));
        alive();
    }
    Ok(d.stop())
}

fn ingest_loop(
    socket: UdpSocket,
    cfg: &crate::config::IngestConfig,
    rate_hz: f64,
    ring: &ArrayQueue<Handoff>,
    drops: &AtomicU64,
    peers: &Mutex<Vec<SocketAddr>>,
    shutdown: &Shutdown,
) -> (Counters, u64) {
    let mut counters = Counters::default();
    let mut assembler = Assembler::new(cfg.stale_s);
    let mut resampler = Resampler::new(rate_hz, cfg.max_gap_s);
    let mut buf = [0u8; 2048];
    let mut seen: Vec<SocketAddr> = Vec::new();
    let mut rejects = RejectLog::default();
    // A stream break whose sample was dropped (ring full) rides on the next sample instead.
    let mut carry: Option<Continuity> = None;
    let mut push = |t: f64, s: &Sample, counters: &mut Counters| {
        let c = resampler.push(t, s, |gt, gs, continuity| {
            let continuity = match continuity {
                Continuity::Continuous => carry.take().unwrap_or(Continuity::Continuous),
                other => other,
            };
            let h = Handoff {
                t: gt,
                sample: *gs,
                continuity,
            };
            if ring.push(h).is_err() {
                drops.fetch_add(1, Ordering::Relaxed);
                if continuity != Continuity::Continuous {
                    carry = Some(continuity);
                }
            } else {
                counters.samples += 1;
            }
        });
        match c {
            Continuity::Dropped => counters.out_of_order += 1,
            Continuity::Gap | Continuity::TimeJump => {
                tracing::info!(?c, t, "Telemetry stream restarted")
            }
            Continuity::Continuous => {}
        }
    };
    while !shutdown.is_triggered() {
        let (n, from) = match socket.recv_from(&mut buf) {
            Ok(x) => x,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => {
                tracing::warn!(error = %e, "UDP receive failed");
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        if !seen.contains(&from) && seen.len() < 16 {
            seen.push(from);
            if let Ok(mut p) = peers.lock() {
                *p = seen.clone();
            }
        }
        let d = &buf[..n];
        if d.starts_with(&ingest::NATIVE_MAGIC) {
            if let Some((t, s)) = ingest::decode_native(d, &mut counters) {
                push(t, &s, &mut counters);
            }
        } else {
            // Whole samples completed by this datagram (several ATTITUDE frames at most).
            let mut samples: [Option<(f64, Sample)>; 8] = [None; 8];
            let mut k = 0;
            let mut values = Counters::default();
            ingest::decode_mavlink(d, cfg.autopilot_system_id, &mut counters, |_, m| {
                if let Some(x) = ingest::update_of(&m, &mut values).and_then(|u| assembler.push(u))
                    && k < samples.len()
                {
                    samples[k] = Some(x);
                    k += 1;
                }
            });
            counters.non_finite += values.non_finite;
            for (t, s) in samples.iter().flatten() {
                push(*t, s, &mut counters);
            }
        }
        rejects.note(&counters, from);
    }
    (counters, assembler.stale)
}

/// Logs rejected input once per kind, then at most once a minute per kind with the count since.
#[derive(Debug, Default)]
struct RejectLog {
    last: [u64; 9],
    logged_at: [Option<Instant>; 9],
}

impl RejectLog {
    fn note(&mut self, c: &Counters, from: SocketAddr) {
        let now = [
            c.garbage_bytes,
            c.truncated,
            c.bad_crc,
            c.unknown_message,
            c.parse_error,
            c.wrong_system,
            c.non_finite,
            c.bad_native,
            c.out_of_order,
        ];
        const KIND: [&str; 9] = [
            "garbage bytes",
            "truncated frames",
            "frames with a bad CRC",
            "unknown messages",
            "unparsable payloads",
            "frames from another system",
            "non-finite values",
            "bad native frames",
            "out-of-order or duplicated samples",
        ];
        for k in 0..9 {
            if now[k] == self.last[k] {
                continue;
            }
            let due = self.logged_at[k].is_none_or(|t| t.elapsed() >= Duration::from_secs(60));
            if due {
                tracing::warn!(%from, total = now[k], since_last_report = now[k] - self.last[k], "Rejected telemetry: {}", KIND[k]);
                self.last[k] = now[k];
                self.logged_at[k] = Some(Instant::now());
            }
        }
    }
}

fn scorer_loop(
    model: Arc<Model>,
    max_age_s: f64,
    summary_interval_s: f64,
    ring: &ArrayQueue<Handoff>,
    ring_drops: &AtomicU64,
    tx: &Sender<Event>,
    shutdown: &Shutdown,
) -> ScorerStats {
    let period = Duration::from_secs_f64(model.tick_period_s);
    let mut core = ScorerCore::new(model, max_age_s);
    let mut stats = ScorerStats::default();
    // Bounded statistics: the last hour of ticks, overwritten in a ring.
    let keep = ((3600.0 / period.as_secs_f64()) as usize).clamp(1, 1 << 20);
    stats.compute_us.reserve(keep);
    stats.lateness_us.reserve(keep);
    // The summary interval's ticks, and scratch to take their percentiles without allocating.
    let per_summary =
        ((summary_interval_s / period.as_secs_f64()).ceil() as usize).clamp(1, 1 << 20);
    let mut window_compute: Vec<f64> = Vec::with_capacity(per_summary);
    let mut window_late: Vec<f64> = Vec::with_capacity(per_summary);
    let period_ns = period.as_nanos().max(1) as u64;
    let start = Instant::now();
    let mut k: u64 = 1;
    let mut last_push: Option<Instant> = None;
    let mut last_summary = Instant::now();
    let send = |e: Event, stats: &mut ScorerStats| {
        if let Err(TrySendError::Full(_)) = tx.try_send(e) {
            stats.event_drops += 1;
        }
    };
    while !shutdown.is_triggered() {
        let due = start + Duration::from_nanos(period_ns.saturating_mul(k));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let woke = Instant::now();
        let late = woke.saturating_duration_since(due);
        // Skip, never burst: ticks whose time has passed entirely are counted and dropped.
        let behind = (late.as_secs_f64() / period.as_secs_f64()).floor() as u64;
        if behind > 0 {
            stats.skipped += behind;
            k += behind;
        }
        k += 1;
        let t0 = Instant::now();
        while let Some(h) = ring.pop() {
            core.push(h.t, &h.sample, h.continuity);
            last_push = Some(t0);
        }
        // Telemetry clock: the newest sample's time plus the wall time since it arrived.
        let now_t = match (core.last_sample_t(), last_push) {
            (Some(t), Some(p)) => t + t0.duration_since(p).as_secs_f64(),
            _ => 0.0,
        };
        let out = core.tick(now_t);
        let compute = t0.elapsed();
        stats.ticks += 1;
        let cu = compute.as_secs_f64() * 1e6;
        let lu = late.as_secs_f64() * 1e6;
        if stats.compute_us.len() < keep {
            stats.compute_us.push(cu);
            stats.lateness_us.push(lu);
        } else {
            let i = (stats.ticks as usize) % keep;
            stats.compute_us[i] = cu;
            stats.lateness_us[i] = lu;
        }
        if window_compute.len() < per_summary {
            window_compute.push(cu);
            window_late.push(lu);
        }
        if late > Duration::from_millis(1) {
            stats.late += 1;
        }
        if compute > period {
            stats.overruns += 1;
            tracing::warn!(
                tick = stats.ticks,
                compute_us = cu,
                lateness_us = lu,
                "Tick overran its deadline"
            );
        }
        if out.changed_from.is_some() {
            send(Event::State(out.state), &mut stats);
        }
        if let Some(d) = out.detection {
            send(Event::Damage(d), &mut stats);
        }
        stats.state = Some(out.state);
        stats.detection = core.latched();
        if last_summary.elapsed().as_secs_f64() >= summary_interval_s {
            last_summary = Instant::now();
            let [c50, c99, _] = percentiles(&mut window_compute);
            let [_, l99, _] = percentiles(&mut window_late);
            tracing::info!(
                ticks = stats.ticks,
                overruns = stats.overruns,
                skipped = stats.skipped,
                compute_p50_us = c50,
                compute_p99_us = c99,
                lateness_p99_us = l99,
                ring_drops = ring_drops.load(Ordering::Relaxed),
                event_drops = stats.event_drops,
                samples = core.samples,
                breaks = core.breaks,
                state = %out.state,
                "Scorer summary"
            );
            window_compute.clear();
            window_late.clear();
        }
    }
    stats
}

fn alert_loop(
    mut log: AlertLog,
    socket: UdpSocket,
    cfg: &crate::config::AlertConfig,
    _autopilot_sys: u8,
    rx: &Receiver<Event>,
    peers: &Mutex<Vec<SocketAddr>>,
    shutdown: &Shutdown,
) -> AlertStats {
    let mut stats = AlertStats::default();
    let mut seq: u8 = 0;
    let mut latched: Option<(Detection, Instant)> = None;
    let mut last_heartbeat = Instant::now() - Duration::from_secs(2);
    let mut state = MonitorState::WarmingUp;
    let send = |frame: &[u8], stats: &mut AlertStats| {
        let to = peers.lock().map(|p| p.clone()).unwrap_or_default();
        for a in to {
            let _ = socket.send_to(frame, a);
        }
        stats.statustext_sent += 1;
    };
    loop {
        let ev = rx.recv_timeout(Duration::from_millis(50));
        match ev {
            Ok(Event::Damage(d)) => {
                let text = alert::damage_text(&d);
                let rec = AlertRecord {
                    time_unix_s: unix_now(),
                    kind: "damage",
                    state: MonitorState::Alert.name(),
                    class: Some(d.class.name()),
                    probability: Some(d.probability),
                    telemetry_t_s: Some(d.telemetry_t_s),
                    text: text.clone(),
                };
                // Durable first: the alert counts as sent once it is on disk.
                if let Err(e) = log.append(&rec) {
                    stats.log_errors += 1;
                    tracing::error!(error = %e, path = %log.path().display(), "Cannot write the alert log");
                }
                tracing::error!(
                    class = d.class.name(),
                    p = d.probability,
                    t = d.telemetry_t_s,
                    "DAMAGE detected"
                );
                seq = seq.wrapping_add(1);
                send(
                    &alert::statustext_frame(
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        &text,
                        cfg.system_id,
                        seq,
                    ),
                    &mut stats,
                );
                stats.damage_alerts += 1;
                latched = Some((d, Instant::now()));
            }
            Ok(Event::State(s)) => {
                state = s;
                if s != MonitorState::Alert {
                    let text = alert::state_text(s);
                    let rec = AlertRecord {
                        time_unix_s: unix_now(),
                        kind: "state",
                        state: s.name(),
                        class: None,
                        probability: None,
                        telemetry_t_s: None,
                        text: text.clone(),
                    };
                    if log.append(&rec).is_err() {
                        stats.log_errors += 1;
                    }
                    tracing::info!(state = %s, "Monitor state changed");
                    seq = seq.wrapping_add(1);
                    send(
                        &alert::statustext_frame(
                            alert::state_severity(s),
                            &text,
                            cfg.system_id,
                            seq,
                        ),
                        &mut stats,
                    );
                }
                if s == MonitorState::WarmingUp {
                    latched = None;
                }
            }
            Err(crossbeam::channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam::channel::RecvTimeoutError::Disconnected) => break,
        }
        if let Some((d, at)) = &mut latched
            && at.elapsed().as_secs_f64() >= cfg.repeat_interval_s
        {
            *at = Instant::now();
            seq = seq.wrapping_add(1);
            send(
                &alert::statustext_frame(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    &alert::damage_text(d),
                    cfg.system_id,
                    seq,
                ),
                &mut stats,
            );
        }
        if last_heartbeat.elapsed() >= Duration::from_secs(1) {
            last_heartbeat = Instant::now();
            seq = seq.wrapping_add(1);
            let hb = alert::heartbeat_frame(cfg.system_id, seq, state);
            let to = peers.lock().map(|p| p.clone()).unwrap_or_default();
            for a in to {
                let _ = socket.send_to(&hb, a);
            }
        }
        if shutdown.is_triggered() && rx.is_empty() {
            break;
        }
    }
    stats
}
