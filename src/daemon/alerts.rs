//! The alert thread: events -> the fsynced alert log -> STATUSTEXT to the autopilot; the
//! latched alert repeated, the service's own HEARTBEAT, probabilities and rate requests.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam::channel::Receiver;
use mavlink::dialects::ardupilotmega::MavSeverity;

use super::Event;
use crate::alert::{self, AlertLog, AlertRecord, Framer};
use crate::link::LinkTx;
use crate::scorer::{Detection, MonitorState};
use crate::shutdown::Shutdown;

#[derive(Debug, Default)]
pub(super) struct AlertStats {
    pub(super) damage_alerts: u64,
    pub(super) statustext_sent: u64,
    pub(super) log_errors: u64,
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn damage_frame(d: &Detection, framer: &mut Framer) -> Vec<u8> {
    framer.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &alert::damage_text(d))
}

/// Where the alert thread's output goes: the durable log, the link, and the frame builder.
pub(super) struct AlertOut {
    pub(super) log: AlertLog,
    pub(super) link: LinkTx,
    pub(super) framer: Framer,
}

pub(super) fn alert_loop(
    out: AlertOut,
    cfg: &crate::config::AlertConfig,
    autopilot: u8,
    request_rate_hz: f64,
    commands: bool,
    rx: &Receiver<Event>,
    shutdown: &Shutdown,
) -> AlertStats {
    let AlertOut {
        mut log,
        link,
        mut framer,
    } = out;
    let mut stats = AlertStats::default();
    let mut latched: Option<(Detection, Instant)> = None;
    let mut last_heartbeat = Instant::now() - Duration::from_secs(2);
    let mut last_request: Option<Instant> = None;
    let mut state = MonitorState::WarmingUp;
    let started = Instant::now();
    let mut buf = Vec::with_capacity(512);
    loop {
        let ev = rx.recv_timeout(Duration::from_millis(50));
        match ev {
            Ok(Event::Damage(d)) => {
                let rec = AlertRecord::damage(&d, unix_now());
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
                link.send(&damage_frame(&d, &mut framer));
                stats.statustext_sent += 1;
                stats.damage_alerts += 1;
                latched = Some((d, Instant::now()));
            }
            Ok(Event::State(s)) => {
                state = s;
                if s != MonitorState::Alert {
                    let rec = AlertRecord::state(s, unix_now());
                    if log.append(&rec).is_err() {
                        stats.log_errors += 1;
                    }
                    tracing::info!(state = %s, "Monitor state changed");
                    link.send(&framer.statustext(alert::state_severity(s), rec.text()));
                    stats.statustext_sent += 1;
                }
                if s == MonitorState::WarmingUp {
                    latched = None;
                }
            }
            Ok(Event::Model(m, grid_hz, first)) => {
                let rec = AlertRecord::model(m, grid_hz, unix_now());
                if log.append(&rec).is_err() {
                    stats.log_errors += 1;
                }
                let severity = if first {
                    tracing::info!(
                        model = m,
                        grid_hz,
                        "Scoring with this model: the first the stream fits"
                    );
                    MavSeverity::MAV_SEVERITY_INFO
                } else {
                    tracing::warn!(
                        model = m,
                        grid_hz,
                        "Scoring with another model: the stream now fits it"
                    );
                    MavSeverity::MAV_SEVERITY_WARNING
                };
                link.send(&framer.statustext(severity, rec.text()));
                stats.statustext_sent += 1;
            }
            Ok(Event::Proba(t, p, ratio, weight)) => {
                buf.clear();
                let ms = (t * 1000.0).round().clamp(0.0, u32::MAX as f64) as u32;
                framer.probabilities(&p, ratio, weight, ms, &mut buf);
                link.send(&buf);
            }
            Err(crossbeam::channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam::channel::RecvTimeoutError::Disconnected) => break,
        }
        // Rate-limited repeat of the latched alert.
        if let Some((d, at)) = &mut latched
            && at.elapsed().as_secs_f64() >= cfg.repeat_interval_s
        {
            *at = Instant::now();
            link.send(&damage_frame(d, &mut framer));
            stats.statustext_sent += 1;
        }
        if last_heartbeat.elapsed() >= Duration::from_secs(1) {
            last_heartbeat = Instant::now();
            link.send(&framer.heartbeat(state));
        }
        // Ask for the message rates once the link is up, and again every minute (the
        // autopilot may have rebooted).
        if request_rate_hz > 0.0
            && started.elapsed() >= Duration::from_secs(1)
            && last_request.is_none_or(|t| t.elapsed() >= Duration::from_secs(60))
        {
            buf.clear();
            framer.message_intervals(autopilot, request_rate_hz, commands, &mut buf);
            if link.send(&buf) > 0 {
                last_request = Some(Instant::now());
                tracing::info!(
                    rate_hz = request_rate_hz,
                    "Asked the autopilot for its telemetry rates"
                );
            }
        }
        if shutdown.is_triggered() && rx.is_empty() {
            break;
        }
    }
    stats
}
