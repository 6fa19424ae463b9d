//! The ingest thread: link -> [`Pipeline`] -> optional recording -> ring; rejected input
//! logged once per kind and then at most once a minute.

use std::time::{Duration, Instant};

use super::Handoff;
use crate::ingest::{AirDataUse, Choice, ChoiceChange, Continuity, Counters, Reject};
use crate::link::LinkRx;
use crate::ring::Ring;
use crate::shutdown::Shutdown;
use crate::tlog::{self, Recorder};

#[derive(Debug, Default)]
pub(super) struct IngestStats {
    pub(super) counters: Counters,
    pub(super) stale: u64,
    pub(super) too_slow: u64,
    pub(super) no_commands: u64,
    pub(super) manual: u64,
    pub(super) wingless: u64,
    pub(super) hover: u64,
    pub(super) diagnosis: Vec<String>,
    pub(super) air_data: AirDataUse,
    pub(super) read_errors: u64,
    pub(super) connections: u64,
    pub(super) recorded: u64,
    pub(super) record_errors: u64,
    pub(super) model_in_use: usize,
    pub(super) model_switches: u64,
    pub(super) held_samples: u64,
}

pub(super) fn ingest_loop(
    mut rx: LinkRx,
    mut choice: Choice,
    mut recorder: Option<Recorder>,
    ring: &Ring<Handoff>,
    shutdown: &Shutdown,
) -> IngestStats {
    let mut rejects = RejectLog::default();
    // A stream break whose sample was dropped (ring full) rides on the next sample instead.
    let mut carry: Option<Continuity> = None;
    let mut restarts = (0u64, 0u64);
    // Unusable telemetry is diagnosed at once, then at most once a minute while it lasts.
    let mut unusable = (0u64, None::<Instant>);
    let mut air_data = AirDataUse::default();
    while !shutdown.is_triggered() {
        let rec = &mut recorder;
        let model = choice.chosen() as u8;
        rx.poll(
            &mut choice,
            |frame| {
                if let Some(r) = rec.as_mut() {
                    r.record(tlog::now_us(), frame);
                }
            },
            |t, s, continuity| {
                let continuity = match continuity {
                    Continuity::Continuous => carry.take().unwrap_or(Continuity::Continuous),
                    // A carried break waits for the next real sample.
                    other => other,
                };
                let h = Handoff {
                    t,
                    sample: *s,
                    continuity,
                    model,
                };
                let restart = matches!(continuity, Continuity::Gap | Continuity::TimeJump);
                if !ring.push(h, shutdown) && restart {
                    carry = Some(continuity);
                }
            },
        );
        let change = choice.update();
        if let Some(ChoiceChange::First(m)) = change {
            tracing::info!(
                model = m,
                grid_hz = choice.pipeline().grid_hz(),
                reads_commands = choice.pipeline().requires_commands(),
                "The telemetry's rates chose the model"
            );
        }
        if let Some(ChoiceChange::First(m) | ChoiceChange::Switch(m)) = change {
            let p = choice.pipeline();
            if matches!(change, Some(ChoiceChange::Switch(_))) {
                tracing::warn!(
                    model = m,
                    grid_hz = p.grid_hz(),
                    switches = choice.switches,
                    "The telemetry's rates fit another model: scoring with it (its window fills again)"
                );
            }
            // The logs count on from the new pipeline's counters (the scorer restarts the
            // window on the new grid).
            let c = &p.counters;
            restarts = (c.gaps, c.time_jumps);
            rejects = RejectLog::from(c);
            unusable.0 =
                p.assembler.stale + p.too_slow + p.no_commands + p.manual + p.wingless + p.hover;
        }
        let pipeline = choice.pipeline();
        let c = &pipeline.counters;
        if (c.gaps, c.time_jumps) != restarts {
            restarts = (c.gaps, c.time_jumps);
            tracing::info!(
                gaps = c.gaps,
                time_jumps = c.time_jumps,
                "Telemetry stream restarted"
            );
        }
        rejects.note(c);
        let air = pipeline.assembler.air_data_use();
        if air != air_data {
            air_data = air;
            tracing::info!(
                source = air.source.map_or("undecided", |s| s.name()),
                wind = air.wind.unwrap_or("none"),
                "Air data source"
            );
        }
        // Samples refused: a message group stale or missing, ATTITUDE too slow for the grid, or
        // the commands a model reads not known.
        let stale = pipeline.assembler.stale
            + pipeline.too_slow
            + pipeline.no_commands
            + pipeline.manual
            + pipeline.wingless
            + pipeline.hover;
        if stale != unusable.0
            && unusable
                .1
                .is_none_or(|t| t.elapsed() >= Duration::from_secs(60))
        {
            let since = stale.saturating_sub(unusable.0);
            unusable = (stale, Some(Instant::now()));
            tracing::warn!(
                total = stale,
                since_last_report = since,
                diagnosis = %choice.diagnosis().join("; "),
                "Telemetry arrives but makes no sample"
            );
        }
    }
    let pipeline = choice.pipeline();
    let mut stats = IngestStats {
        model_in_use: choice.chosen(),
        model_switches: choice.switches,
        held_samples: choice.held(),
        counters: pipeline.counters,
        stale: pipeline.assembler.stale,
        too_slow: pipeline.too_slow,
        no_commands: pipeline.no_commands,
        manual: pipeline.manual,
        wingless: pipeline.wingless,
        hover: pipeline.hover,
        diagnosis: choice.diagnosis(),
        air_data: pipeline.assembler.air_data_use(),
        read_errors: rx.read_errors,
        connections: rx.connections,
        ..IngestStats::default()
    };
    if let Some(mut r) = recorder {
        if let Err(e) = r.sync() {
            r.errors += 1;
            tracing::error!(error = %e, path = %r.path().display(), "Cannot sync the telemetry recording");
        }
        stats.recorded = r.frames;
        stats.record_errors = r.errors;
    }
    stats
}

/// Logs rejected input once per kind, then at most once a minute per kind with the count since.
#[derive(Debug, Default)]
struct RejectLog {
    last: [u64; Reject::ALL.len()],
    logged_at: [Option<Instant>; Reject::ALL.len()],
}

impl RejectLog {
    /// A log that counts on from these counters.
    fn from(c: &Counters) -> RejectLog {
        let mut r = RejectLog::default();
        for (k, (_, now)) in c.rejects().enumerate() {
            r.last[k] = now;
        }
        r
    }

    fn note(&mut self, c: &Counters) {
        for (k, (kind, now)) in c.rejects().enumerate() {
            if now == self.last[k] {
                continue;
            }
            let due = self.logged_at[k].is_none_or(|t| t.elapsed() >= Duration::from_secs(60));
            if due {
                tracing::warn!(
                    total = now,
                    since_last_report = now.saturating_sub(self.last[k]),
                    "Rejected telemetry: {}",
                    kind.describe()
                );
                self.last[k] = now;
                self.logged_at[k] = Some(Instant::now());
            }
        }
    }
}
