//! The scorer thread and its two clocks: the wall clock's absolute 20 Hz schedule and the
//! telemetry clock; the tick bookkeeping both share.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam::channel::{Sender, TrySendError};

use super::{Event, Handoff};
use crate::ingest::Continuity;
use crate::model::Model;
use crate::ring::Ring;
use crate::scorer::{Detection, MonitorState, ScorerCore, TelemetryClock, TickOutcome};
use crate::shutdown::Shutdown;
use crate::stats::percentiles;

#[derive(Debug, Default)]
pub(super) struct ScorerStats {
    pub(super) ticks: u64,
    pub(super) windows_scored: u64,
    pub(super) lagged_windows: u64,
    pub(super) outside_windows: u64,
    pub(super) out_of_envelope_entries: u64,
    pub(super) rough_windows: u64,
    pub(super) member_switches: u64,
    pub(super) weight_outside_windows: u64,
    pub(super) catch_up_ticks: u64,
    pub(super) overruns: u64,
    pub(super) skipped: u64,
    pub(super) late: u64,
    pub(super) compute_us: Vec<f64>,
    pub(super) lateness_us: Vec<f64>,
    /// Ticks that scored exactly one window, and their compute times (a ring as `compute_us`).
    pub(super) one_window_ticks: u64,
    pub(super) one_window_compute_us: Vec<f64>,
    pub(super) event_drops: u64,
    pub(super) state: Option<MonitorState>,
    pub(super) detection: Option<Detection>,
    pub(super) alerts: Vec<Detection>,
}

/// Tick bookkeeping shared by both clocks: bounded statistics, the summary line and the
/// events for the alert thread. Nothing here allocates after construction.
struct Book<'a> {
    stats: ScorerStats,
    keep: usize,
    window_compute: Vec<f64>,
    window_late: Vec<f64>,
    per_summary: usize,
    period: Duration,
    tx: &'a Sender<Event>,
    proba: bool,
    ring: &'a Ring<Handoff>,
    summary_interval_s: f64,
    last_summary: Instant,
}

impl<'a> Book<'a> {
    fn new(
        period: Duration,
        summary_interval_s: f64,
        proba: bool,
        tx: &'a Sender<Event>,
        ring: &'a Ring<Handoff>,
    ) -> Book<'a> {
        // Bounded statistics: the last hour of ticks, overwritten in a ring.
        let keep = ((3600.0 / period.as_secs_f64()) as usize).clamp(1, 1 << 20);
        let per_summary =
            ((summary_interval_s / period.as_secs_f64()).ceil() as usize).clamp(1, 1 << 20);
        let mut stats = ScorerStats::default();
        stats.compute_us.reserve(keep);
        stats.lateness_us.reserve(keep);
        stats.one_window_compute_us.reserve(keep);
        // Room for every alert of a long run without reallocating on the tick path.
        stats.alerts.reserve(4096);
        Book {
            stats,
            keep,
            window_compute: Vec::with_capacity(per_summary),
            window_late: Vec::with_capacity(per_summary),
            per_summary,
            period,
            tx,
            proba,
            ring,
            summary_interval_s,
            last_summary: Instant::now(),
        }
    }

    /// The state a change of model leaves the monitor in, passed on when it differs.
    fn state(&mut self, state: MonitorState) {
        if self.stats.state != Some(state) {
            self.send(Event::State(state));
        }
        self.stats.state = Some(state);
    }

    fn send(&mut self, e: Event) {
        if let Err(TrySendError::Full(_)) = self.tx.try_send(e) {
            self.stats.event_drops += 1;
        }
    }

    /// Account for one tick of `core` and pass on what it decided; `others` are the window
    /// counters of the other models' cores ([`Cores::others`]), added to its own.
    fn tick(
        &mut self,
        core: &ScorerCore,
        others: [u64; 7],
        out: &TickOutcome,
        compute: Duration,
        late: Duration,
    ) {
        let st = &mut self.stats;
        st.ticks += 1;
        let now = [
            core.windows_scored,
            core.lagged_windows,
            core.outside_windows,
            core.out_of_envelope_entries,
            core.rough_windows,
            core.member_switches,
            core.weight_outside_windows,
        ];
        let total = |k: usize| others[k] + now[k];
        st.windows_scored = total(0);
        st.lagged_windows = total(1);
        st.outside_windows = total(2);
        st.out_of_envelope_entries = total(3);
        st.rough_windows = total(4);
        st.member_switches = total(5);
        st.weight_outside_windows = total(6);
        st.catch_up_ticks += u64::from(out.scored[1].is_some());
        let cu = compute.as_secs_f64() * 1e6;
        let lu = late.as_secs_f64() * 1e6;
        if st.compute_us.len() < self.keep {
            st.compute_us.push(cu);
            st.lateness_us.push(lu);
        } else {
            let i = (st.ticks as usize) % self.keep;
            st.compute_us[i] = cu;
            st.lateness_us[i] = lu;
        }
        if out.scored[0].is_some() && out.scored[1].is_none() {
            st.one_window_ticks += 1;
            if st.one_window_compute_us.len() < self.keep {
                st.one_window_compute_us.push(cu);
            } else {
                let i = (st.one_window_ticks as usize) % self.keep;
                st.one_window_compute_us[i] = cu;
            }
        }
        if self.window_compute.len() < self.per_summary {
            self.window_compute.push(cu);
            self.window_late.push(lu);
        }
        if late > Duration::from_millis(1) {
            st.late += 1;
        }
        if compute > self.period {
            st.overruns += 1;
            tracing::warn!(
                tick = st.ticks,
                compute_us = cu,
                lateness_us = lu,
                "Tick overran its deadline"
            );
        }
        st.state = Some(out.state);
        st.detection = core.latched();
        if out.changed_from.is_some() {
            self.send(Event::State(out.state));
        }
        if let Some(d) = out.detection {
            if self.stats.alerts.len() < self.stats.alerts.capacity() {
                self.stats.alerts.push(d);
            }
            self.send(Event::Damage(d));
        }
        if self.proba {
            for w in out.scored.iter().flatten() {
                let ratio = core
                    .model()
                    .member(w.member)
                    .envelope
                    .as_ref()
                    .zip(w.envelope.as_ref())
                    .map(|(e, st)| e.ratio(st) as f32);
                let weight = w.implied_weight_lb.map(|lb| lb as f32);
                self.send(Event::Proba(w.end_t_s, w.proba, ratio, weight));
            }
        }
        if self.last_summary.elapsed().as_secs_f64() >= self.summary_interval_s {
            self.last_summary = Instant::now();
            let compute = percentiles(&mut self.window_compute);
            let late = percentiles(&mut self.window_late);
            tracing::info!(
                ticks = self.stats.ticks,
                overruns = self.stats.overruns,
                skipped = self.stats.skipped,
                compute_p50_us = compute.median,
                compute_p99_us = compute.p99,
                lateness_p99_us = late.p99,
                ring_drops = self.ring.drops(),
                event_drops = self.stats.event_drops,
                samples = core.samples,
                windows_scored = core.windows_scored,
                lagged_windows = core.lagged_windows,
                outside_windows = core.outside_windows,
                weight_outside_windows = core.weight_outside_windows,
                rough_windows = core.rough_windows,
                member_switches = core.member_switches,
                breaks = core.breaks,
                state = %out.state,
                "Scorer summary"
            );
            self.window_compute.clear();
            self.window_late.clear();
        }
    }
}

/// One scorer core per model, built before the first tick; the one scoring is the model of
/// the samples ingest hands over ([`Handoff::model`]).
struct Cores {
    cores: Vec<ScorerCore>,
    current: usize,
    /// After a change of model, the new core's window begins again at its next grid sample.
    restart: bool,
    /// Telemetry time last heard by the core scoring before the change.
    heard_before: Option<f64>,
    /// Whether a sample has been taken (both clocks pass each through [`Cores::continuity`]): a
    /// change of model before one is the first choice.
    pushed_any: bool,
}

impl Cores {
    fn new(models: Vec<Arc<Model>>, max_age_s: f64) -> Cores {
        Cores {
            cores: models
                .into_iter()
                .map(|m| ScorerCore::new(m, max_age_s))
                .collect(),
            current: 0,
            restart: false,
            heard_before: None,
            pushed_any: false,
        }
    }

    fn core(&mut self) -> &mut ScorerCore {
        &mut self.cores[self.current]
    }

    /// The model a sample is for.
    fn model_of(&self, h: &Handoff) -> usize {
        usize::from(h.model).min(self.cores.len() - 1)
    }

    /// Go over to model `m`: its core takes the current one's latched alert and state, and
    /// its window begins again. Returns the new state when the model changed.
    fn switch_to(&mut self, m: usize) -> Option<MonitorState> {
        if m == self.current {
            return None;
        }
        let latched = self.cores[self.current].latched();
        self.heard_before = self.cores[self.current].last_heard_t();
        let to = &mut self.cores[m];
        to.take_latch(latched);
        self.current = m;
        self.restart = true;
        Some(to.state())
    }

    /// The continuity to push a sample with: the first grid sample after a change of model
    /// restarts the window (a break or a time jump already does; an unusable or dropped
    /// sample passes on as it is and the restart waits).
    fn continuity(&mut self, h: &Handoff) -> Continuity {
        self.pushed_any = true;
        if !self.restart {
            return h.continuity;
        }
        match h.continuity {
            Continuity::Continuous => {
                self.restart = false;
                crate::scorer::switch_restart(self.heard_before, h.t)
            }
            c @ (Continuity::Gap | Continuity::TimeJump) => {
                self.restart = false;
                c
            }
            c => c,
        }
    }

    /// Push a sample into the current core.
    fn push(&mut self, h: &Handoff) {
        let c = self.continuity(h);
        self.cores[self.current].push(h.t, &h.sample, c);
    }

    /// Windows scored, lagged and outside the envelope, out-of-envelope entries, windows of a
    /// gated model's rough-air member, its changes of member, and windows outside by the
    /// implied weight, over every model's core but the current one.
    fn others(&self) -> [u64; 7] {
        let mut t = [0; 7];
        for (_, c) in self
            .cores
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != self.current)
        {
            t[0] += c.windows_scored;
            t[1] += c.lagged_windows;
            t[2] += c.outside_windows;
            t[3] += c.out_of_envelope_entries;
            t[4] += c.rough_windows;
            t[5] += c.member_switches;
            t[6] += c.weight_outside_windows;
        }
        t
    }

    fn period(&self) -> Duration {
        Duration::from_secs_f64(self.cores[self.current].model().tick_period_s)
    }
}

/// The flight clock: an absolute schedule (tick k is due at start + k periods, no drift);
/// ticks whose time has passed entirely are counted as skipped, never run in a burst. A change
/// of model restarts the schedule on its tick period.
pub(super) fn wall_loop(
    models: Vec<Arc<Model>>,
    cfg: &crate::config::ScorerConfig,
    proba: bool,
    ring: &Ring<Handoff>,
    tx: &Sender<Event>,
    shutdown: &Shutdown,
) -> ScorerStats {
    let mut cores = Cores::new(models, cfg.max_age_s);
    let mut period = cores.period();
    let mut book = Book::new(period, cfg.summary_interval_s, proba, tx, ring);
    let mut period_ns = period.as_nanos().max(1) as u64;
    let mut start = Instant::now();
    let mut k: u64 = 1;
    let mut last_push: Option<Instant> = None;
    let prewarm = Duration::from_secs_f64(cfg.prewarm_us * 1e-6);
    while !shutdown.is_triggered() {
        let due = start + Duration::from_nanos(period_ns.saturating_mul(k));
        if !prewarm.is_zero() {
            let warm_at = due.checked_sub(prewarm).unwrap_or(due);
            let now = Instant::now();
            if warm_at > now {
                std::thread::sleep(warm_at - now);
                // Re-score until the next pass would run past the due time. One pass brings
                // the data back after the sleep, but the tick only runs at full speed after
                // a few (examples in docs/performance.md).
                let mut pass = Duration::ZERO;
                loop {
                    let t = Instant::now();
                    if t + pass >= due {
                        break;
                    }
                    cores.core().prewarm();
                    pass = t.elapsed();
                }
                // Spin the rest of the way: a sleep this short lets the core idle and lose
                // what the prewarm brought in.
                while Instant::now() < due {
                    std::hint::spin_loop();
                }
            }
        }
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let woke = Instant::now();
        let late = woke.saturating_duration_since(due);
        let behind = (late.as_secs_f64() / period.as_secs_f64()).floor() as u64;
        if behind > 0 {
            book.stats.skipped += behind;
            k += behind;
        }
        k += 1;
        let t0 = Instant::now();
        let mut switched = false;
        while let Some(h) = ring.pop() {
            let m = cores.model_of(&h);
            if m != cores.current {
                // The old model's windows first, every one its samples completed (a tick
                // scores two at most).
                let others = cores.others();
                let core = cores.core();
                let at = core.last_heard_t().unwrap_or(0.0);
                for _ in 0..=crate::scorer::MAX_PENDING_WINDOWS.div_ceil(2) {
                    let out = core.tick(at);
                    book.tick(core, others, &out, t0.elapsed(), late);
                    if core.pending_windows() == 0 {
                        break;
                    }
                }
                let first = !cores.pushed_any;
                if let Some(state) = cores.switch_to(m) {
                    book.send(Event::Model(m, cores.core().model().sample_rate_hz, first));
                    book.state(state);
                }
                switched = true;
            }
            cores.push(&h);
            last_push = Some(t0);
        }
        let others = cores.others();
        let core = cores.core();
        // Telemetry time now: the newest sample's time plus the wall time since it arrived.
        let now_t = match (core.last_heard_t(), last_push) {
            (Some(t), Some(p)) => t + t0.duration_since(p).as_secs_f64(),
            _ => 0.0,
        };
        let out = core.tick(now_t);
        let compute = t0.elapsed();
        book.tick(core, others, &out, compute, late);
        if switched {
            period = cores.period();
            period_ns = period.as_nanos().max(1) as u64;
            book.period = period;
            (start, k) = (Instant::now(), 1);
        }
    }
    book.stats
}

/// The telemetry clock: ticks fall on telemetry time (see [`TelemetryClock`]); ingest blocks
/// instead of dropping, so every sample is scored whatever the replay speed.
pub(super) fn telemetry_loop(
    models: Vec<Arc<Model>>,
    cfg: &crate::config::ScorerConfig,
    proba: bool,
    ring: &Ring<Handoff>,
    tx: &Sender<Event>,
    shutdown: &Shutdown,
) -> ScorerStats {
    let mut cores = Cores::new(models, cfg.max_age_s);
    let mut clock = TelemetryClock::new(cores.period().as_secs_f64());
    let mut book = Book::new(cores.period(), cfg.summary_interval_s, proba, tx, ring);
    loop {
        let Some(h) = ring.pop() else {
            // Drain what ingest handed over before stopping.
            if shutdown.is_triggered() {
                break;
            }
            std::thread::sleep(Duration::from_micros(500));
            continue;
        };
        // Every tick goes to the book as it runs (the clock lends the core for it), so none is
        // lost however many one sample brings (a silence brings up to max_age_s of them).
        let mut since = Instant::now();
        let m = cores.model_of(&h);
        if m != cores.current {
            // The old model's last windows first, then the new model's ticks on its own
            // period from its window's start.
            let others = cores.others();
            if let Some(t) = cores.core().last_sample_t() {
                let before = clock.skipped;
                clock.finish(cores.core(), t, |_, o, core| {
                    book.tick(core, others, o, since.elapsed(), Duration::ZERO);
                    since = Instant::now();
                });
                book.stats.skipped += clock.skipped - before;
            }
            let first = !cores.pushed_any;
            if let Some(state) = cores.switch_to(m) {
                book.send(Event::Model(m, cores.core().model().sample_rate_hz, first));
                book.state(state);
            }
            clock = TelemetryClock::new(cores.period().as_secs_f64());
            book.period = cores.period();
        }
        let continuity = cores.continuity(&h);
        let others = cores.others();
        let before = clock.skipped;
        clock.push(cores.core(), h.t, &h.sample, continuity, |_, o, core| {
            book.tick(core, others, o, since.elapsed(), Duration::ZERO);
            since = Instant::now();
        });
        book.stats.skipped += clock.skipped - before;
    }
    book.stats
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::{DamageCase, N_CHANNELS};

    #[test]
    fn a_change_of_model_keeps_a_reported_alert_and_restarts_the_window() {
        let m = Arc::new(crate::model::anytime_model().unwrap());
        let mut cores = Cores::new(vec![m.clone(), m], 0.5);
        let d = Detection {
            class: DamageCase::Wing,
            probability: 0.9,
            telemetry_t_s: 5.0,
        };
        cores.cores[0].take_latch(Some(d));
        assert_eq!(cores.switch_to(0), None);
        // The new core takes the alert: ALERT, the same detection.
        assert_eq!(cores.switch_to(1), Some(MonitorState::Alert));
        assert_eq!(cores.cores[1].latched(), Some(d));
        // Its window restarts at the first grid sample, past unusable ones.
        let h = |continuity| Handoff {
            t: 1.0,
            sample: [0.0; N_CHANNELS],
            continuity,
            model: 1,
        };
        assert_eq!(cores.model_of(&h(Continuity::Continuous)), 1);
        assert_eq!(
            cores.continuity(&h(Continuity::Unusable)),
            Continuity::Unusable
        );
        assert_eq!(
            cores.continuity(&h(Continuity::Continuous)),
            Continuity::Gap
        );
        assert_eq!(
            cores.continuity(&h(Continuity::Continuous)),
            Continuity::Continuous
        );
        // A time jump stays one (it releases the latch in the core).
        cores.cores[1].take_latch(None);
        assert_eq!(cores.switch_to(0), Some(MonitorState::WarmingUp));
        assert_eq!(
            cores.cores[0].latched(),
            None,
            "core 0's old alert is forgotten"
        );
        assert_eq!(
            cores.continuity(&h(Continuity::TimeJump)),
            Continuity::TimeJump
        );
        assert_eq!(
            cores.continuity(&h(Continuity::Continuous)),
            Continuity::Continuous
        );
        // A first sample well before what the old core last heard is a new flight: a time
        // jump, which releases the latch; a few grid periods behind it is the same stream.
        use crate::scorer::switch_restart;
        assert_eq!(switch_restart(Some(100.0), 2.0), Continuity::TimeJump);
        assert_eq!(switch_restart(Some(100.0), 99.6), Continuity::Gap);
        assert_eq!(switch_restart(None, 2.0), Continuity::Gap);
        // The others' counters: every core but the current one.
        cores.cores[1].windows_scored = 7;
        assert_eq!(cores.others(), [7, 0, 0, 0, 0, 0, 0]);
    }
}
