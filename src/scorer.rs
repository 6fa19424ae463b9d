//! The scorer: the monitor's state machine and its 20 Hz tick.
//!
//! [`ScorerCore`] is pure and synchronous: samples on the model's grid go in through
//! [`ScorerCore::push`], and [`ScorerCore::tick`] scores the windows completed since the last
//! tick (features -> PCA -> forest -> rule) and returns the monitor's state and any alert.
//! The windows are the ones the rule was learned on: 5 s ending at the sample nearest each
//! whole multiple of the tick period in telemetry time, one period apart, each scored once and in order however the
//! telemetry arrives (late, bunched or not at all for a tick). It keeps its own history in a
//! fixed ring and copies each window out into a buffer sized once, so a tick allocates nothing
//! and takes no lock.
//!
//! States: `WarmingUp` until the first whole window of contiguous samples has been scored;
//! `Monitoring` while fresh samples arrive; `Degraded` when the newest sample is older than
//! the allowed age (telemetry stopped or fell behind, or arrives but makes no sample because a
//! message group is stale or missing) or the stream broke (gap, time jump), which also empties
//! the history; `Alert` once the rule fires, latched with its class until the
//! stream restarts.
//!
//! [`CpuGaps`] measures the floor under any tick's timing: how often the computer takes the
//! CPU away from a thread that only reads the clock.

use std::fmt;

use crate::ingest::Continuity;
use crate::model::envelope::{EnvelopeStats, SampleTrim, WeightAverage, sample_trim};
use crate::model::rule::{MAX_CLASSES, RuleState};
use crate::model::{Model, Scratch};
use crate::telemetry::DamageCase;
use crate::telemetry::Sample;

/// The monitor's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum MonitorState {
    /// Not yet a whole window of telemetry.
    WarmingUp,
    /// Scoring a window every tick period.
    Monitoring,
    /// Telemetry stale or broken: not scoring.
    Degraded,
    /// The rule fired: damage reported, latched.
    Alert,
    /// The model's envelope test failed for its number of windows in a row: the flight is
    /// unlike anything the model was trained on, so its probabilities are not to be trusted.
    /// A warning, not a damage alert; MONITORING again once a window is back inside. Damage
    /// alerts keep priority.
    OutOfEnvelope,
}

impl MonitorState {
    /// Every state.
    pub const ALL: [MonitorState; 5] = [
        MonitorState::WarmingUp,
        MonitorState::Monitoring,
        MonitorState::Degraded,
        MonitorState::Alert,
        MonitorState::OutOfEnvelope,
    ];

    /// Name as logged and alerted.
    pub const fn name(self) -> &'static str {
        match self {
            MonitorState::WarmingUp => "WARMING_UP",
            MonitorState::Monitoring => "MONITORING",
            MonitorState::Degraded => "DEGRADED",
            MonitorState::Alert => "ALERT",
            MonitorState::OutOfEnvelope => "OUT_OF_ENVELOPE",
        }
    }
}

impl fmt::Display for MonitorState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The rule fired.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Detection {
    /// Damage class.
    pub class: DamageCase,
    /// Its probability at the tick that fired.
    pub probability: f32,
    /// Telemetry time of the window's last sample, s.
    pub telemetry_t_s: f64,
}

/// What one tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOutcome {
    /// State after the tick.
    pub state: MonitorState,
    /// The state before, when it changed at this tick.
    pub changed_from: Option<MonitorState>,
    /// Set at the tick the rule fired.
    pub detection: Option<Detection>,
    /// The windows the tick scored, oldest first: none when no new window was complete, two
    /// when catching up.
    pub scored: [Option<ScoredWindow>; 2],
}

/// One window scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoredWindow {
    /// Telemetry time of the window's last sample, s.
    pub end_t_s: f64,
    /// Class probabilities.
    pub proba: [f32; MAX_CLASSES],
    /// The envelope statistics, with a model that has an envelope.
    pub envelope: Option<EnvelopeStats>,
    /// With a model that has a weight check, the running average of the weight the flight
    /// implies, lb, once a whole time constant of windows is in it.
    pub implied_weight_lb: Option<f64>,
    /// Whether the statistics, or the implied weight, are beyond the envelope's limits.
    pub outside: bool,
    /// Whether, after this window, the scorer holds the flight out of its envelope (the
    /// envelope's windows in a row outside, not yet as many back inside).
    pub flagged: bool,
    /// The member that scored it ([`crate::model::gate::CALM`] but for a gated model's
    /// rough-air windows).
    pub member: u8,
}

/// How the first grid sample at `t` after a change of model restarts the window: a time jump
/// when it is more than [`SWITCH_TIME_JUMP_S`] before what the old model's core last heard (a
/// new flight whose jump only the new model's pipeline saw, which releases a latched alert),
/// else a break.
pub fn switch_restart(heard_before: Option<f64>, t: f64) -> Continuity {
    if heard_before.is_some_and(|b| t < b - SWITCH_TIME_JUMP_S) {
        Continuity::TimeJump
    } else {
        Continuity::Gap
    }
}

/// How far before the old model's last telemetry the new model's first sample may fall and
/// still be the same stream, s (its grid trails the newest ATTITUDE by a few periods).
pub const SWITCH_TIME_JUMP_S: f64 = 1.0;

/// Windows a tick may still score after the scorer fell behind the telemetry (a stall of the
/// scorer thread, or telemetry that arrives in bunches): each is one tick period of telemetry
/// time. Older ones are dropped, counted in [`ScorerCore::lagged_windows`], and the rule's
/// streaks restart, since the windows it would join are no longer consecutive.
pub const MAX_PENDING_WINDOWS: usize = 8;

/// Slack on telemetry times that should fall on the sample grid, s.
const GRID_EPS_S: f64 = 1e-6;

/// Index of the first period boundary whose window ends after the sample at `t`: boundaries
/// before `t + dt/2` (less a slack for float rounding) end at or before it. Multiplied from
/// indices, never summed, so hours of telemetry stay on the grid; the cast saturates.
fn boundary_index(period_s: f64, rate_hz: f64, t: f64) -> i64 {
    ((t + 0.5 / rate_hz - GRID_EPS_S) / period_s).ceil() as i64
}

/// Index of the sample that ends the window of telemetry time `t_s`, on a grid of `rate_hz`
/// starting at `t0_s`: the sample nearest `t_s`, the later of two equally near. The scorer
/// ends each period boundary's window so ([`ScorerCore::push`]), and training ends its windows
/// so (`train::dataset`), so the model is trained, evaluated and flown on the same windows.
pub fn window_end_index(t0_s: f64, rate_hz: f64, t_s: f64) -> usize {
    ((t_s - t0_s) * rate_hz + 0.5 + GRID_EPS_S * rate_hz)
        .floor()
        .max(0.0) as usize
}

/// The pure scorer.
///
/// The rule is learned on windows one tick period apart in telemetry time, each ending at the
/// sample nearest a whole multiple of the period, and so is what it sees here, however the
/// telemetry arrives: the sample nearest a period boundary (the later of two equally near)
/// completes that boundary's window, and each tick scores the completed windows in order, each
/// exactly once. So a tick that finds no new window scores nothing (telemetry lagging by a few
/// milliseconds does not repeat a window to the rule), and a tick that finds several (telemetry
/// arriving in a bunch) scores the two oldest, so that one tick's work stays bounded and the
/// scorer catches up within a few ticks. The decisions are then those of the telemetry clock
/// ([`TelemetryClock`]) on the same samples, wall clock or not, unless windows were dropped
/// ([`ScorerCore::lagged_windows`]).
#[derive(Debug)]
pub struct ScorerCore {
    model: std::sync::Arc<Model>,
    /// History: sample `i` since the last break at `i % capacity`.
    ring: Box<[Sample]>,
    ring_t: Box<[f64]>,
    /// Samples pushed since the last break (the next sample's index).
    pushed: u64,
    len: usize,
    window: Box<[Sample]>,
    scratch: Scratch,
    /// The rough-air member's buffers (a gated model).
    rough_scratch: Option<Scratch>,
    /// The member scoring (None: no window of this flight scored yet).
    member: Option<u8>,
    rule: RuleState,
    state: MonitorState,
    latched: Option<Detection>,
    last_sample_t: Option<f64>,
    /// Telemetry time of the newest ATTITUDE that made no sample ([`Continuity::Unusable`]).
    last_unusable_t: Option<f64>,
    /// Index `m` of the next period boundary (telemetry time `m x period`) whose window is
    /// not yet complete.
    next_boundary: Option<i64>,
    /// Indices of the last samples of completed windows not yet scored, oldest first.
    pending: [u64; MAX_PENDING_WINDOWS],
    n_pending: usize,
    /// A window has been scored since the last break.
    scored_since_break: bool,
    /// A window whose newest sample is older than this (telemetry time behind the clock) is
    /// not scored.
    pub max_age_s: f64,
    /// Samples accepted.
    pub samples: u64,
    /// Breaks in the stream (gaps, time jumps).
    pub breaks: u64,
    /// Windows scored.
    pub windows_scored: u64,
    /// Windows scored beyond the model's envelope limits.
    pub outside_windows: u64,
    /// Times the state became OUT_OF_ENVELOPE.
    pub out_of_envelope_entries: u64,
    /// Windows in a row beyond the envelope's limits (while not flagged) or inside them (while
    /// flagged).
    envelope_streak: u32,
    /// The flight is held out of the envelope.
    envelope_flag: bool,
    /// The running average of the implied weight since the last break.
    weight: WeightAverage,
    /// End time of the last window folded into `weight`, s (`None` since a restart).
    weight_last_t_s: Option<f64>,
    /// With a weight check, each held sample's trim terms, beside `ring` (empty without).
    trim: Box<[SampleTrim]>,
    /// Windows whose implied weight was outside the model's weight check.
    pub weight_outside_windows: u64,
    /// Completed windows dropped unscored: the scorer fell more than [`MAX_PENDING_WINDOWS`]
    /// behind, or the telemetry went stale while they waited.
    pub lagged_windows: u64,
    /// Windows scored by a gated model's rough-air member.
    pub rough_windows: u64,
    /// Times a gated model's member changed (each restarts the rule's streaks).
    pub member_switches: u64,
}

impl ScorerCore {
    /// A scorer for `model` that degrades when the newest sample is older than `max_age_s`.
    pub fn new(model: std::sync::Arc<Model>, max_age_s: f64) -> ScorerCore {
        let w = model.window_samples();
        // Room for the pending windows behind the newest sample: each period holds at most
        // ceil(period x rate) samples.
        let per_period = (model.tick_period_s * model.sample_rate_hz).ceil().max(1.0) as usize;
        let cap = w + MAX_PENDING_WINDOWS * per_period + 1;
        ScorerCore {
            ring: vec![[0.0; crate::telemetry::N_CHANNELS]; cap].into_boxed_slice(),
            ring_t: vec![0.0; cap].into_boxed_slice(),
            pushed: 0,
            len: 0,
            window: vec![[0.0; crate::telemetry::N_CHANNELS]; w].into_boxed_slice(),
            scratch: Scratch::new(&model),
            rough_scratch: model.gated.as_ref().map(|g| Scratch::new(&g.rough)),
            member: None,
            rule: RuleState::default(),
            state: MonitorState::WarmingUp,
            latched: None,
            last_sample_t: None,
            last_unusable_t: None,
            next_boundary: None,
            pending: [0; MAX_PENDING_WINDOWS],
            n_pending: 0,
            scored_since_break: false,
            max_age_s,
            samples: 0,
            breaks: 0,
            windows_scored: 0,
            outside_windows: 0,
            out_of_envelope_entries: 0,
            envelope_streak: 0,
            envelope_flag: false,
            weight: WeightAverage::default(),
            weight_last_t_s: None,
            trim: if model.weight_check.is_some() {
                vec![[0.0; 6]; cap].into_boxed_slice()
            } else {
                Box::default()
            },
            weight_outside_windows: 0,
            lagged_windows: 0,
            rough_windows: 0,
            member_switches: 0,
            model,
        }
    }

    /// The member scoring a gated model's windows, once one has been scored in this flight.
    pub fn member(&self) -> Option<u8> {
        self.member
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Current state.
    pub fn state(&self) -> MonitorState {
        self.state
    }

    /// The latched detection, if any.
    pub fn latched(&self) -> Option<Detection> {
        self.latched
    }

    /// Take over another core's latched alert (or its absence, `None`), and the state that
    /// goes with it: when the monitor goes over to this core's model, a damage already
    /// reported stays latched and an old one of this core's is forgotten.
    pub fn take_latch(&mut self, latched: Option<Detection>) {
        self.latched = latched;
        self.state = if self.latched.is_some() {
            MonitorState::Alert
        } else {
            MonitorState::WarmingUp
        };
    }

    /// Telemetry time of the newest sample.
    pub fn last_sample_t(&self) -> Option<f64> {
        self.last_sample_t
    }

    /// Telemetry time of the newest thing heard: a sample or an unusable ATTITUDE.
    pub fn last_heard_t(&self) -> Option<f64> {
        match (self.last_sample_t, self.last_unusable_t) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        }
    }

    /// Completed windows waiting for a tick.
    pub fn pending_windows(&self) -> usize {
        self.n_pending
    }

    /// Add one grid sample. A gap or a time jump empties the history first (and a time jump,
    /// a new flight, also releases a latched alert). An unusable ATTITUDE only notes that
    /// telemetry is arriving: it is not history.
    pub fn push(&mut self, t: f64, s: &Sample, continuity: Continuity) {
        match continuity {
            Continuity::Dropped => return,
            Continuity::Unusable => {
                self.last_unusable_t = Some(t);
                return;
            }
            Continuity::Gap | Continuity::TimeJump => {
                self.breaks += 1;
                self.len = 0;
                self.pushed = 0;
                self.n_pending = 0;
                self.next_boundary = None;
                self.scored_since_break = false;
                self.reset_streaks();
                self.envelope_flag = false;
                self.weight = WeightAverage::default();
                self.weight_last_t_s = None;
                if continuity == Continuity::TimeJump {
                    self.latched = None;
                }
                // The first window after a break chooses its member afresh.
                self.member = None;
            }
            Continuity::Continuous => {}
        }
        let cap = self.ring.len() as u64;
        let i = self.pushed;
        let slot = (i % cap) as usize;
        self.ring[slot] = *s;
        self.ring_t[slot] = t;
        if let Some(x) = self.trim.get_mut(slot) {
            *x = sample_trim(s);
        }
        self.pushed += 1;
        self.len = (self.len + 1).min(cap as usize);
        self.last_sample_t = Some(t);
        self.samples += 1;
        // Each period boundary's window ends at the sample nearest the boundary, the later of
        // two equally near ([`window_end_index`], as training chooses): this sample ends the windows
        // of the boundaries before t + dt/2 not yet ended. At most one at any sample rate of
        // the tick rate or more.
        let b = boundary_index(self.model.tick_period_s, self.model.sample_rate_hz, t);
        let completed = self.next_boundary.is_some_and(|m| b > m);
        self.next_boundary = Some(self.next_boundary.map_or(b, |m| m.max(b)));
        if completed && i + 1 >= self.window.len() as u64 {
            if self.n_pending == MAX_PENDING_WINDOWS {
                self.pending.copy_within(1.., 0);
                self.n_pending -= 1;
                self.lagged_windows += 1;
                self.reset_streaks();
            }
            self.pending[self.n_pending] = i;
            self.n_pending += 1;
        }
    }

    /// Score the newest window without deciding anything (no rule, no state change), to pull
    /// the basis, the forest and the buffers into this core's cache just before a tick. Does
    /// nothing until a whole window has arrived. Allocation-free.
    pub fn prewarm(&mut self) {
        if self.pushed > 0 && self.len >= self.window.len() {
            self.copy_window(self.pushed - 1);
            self.score_copied(self.member.unwrap_or(crate::model::gate::CALM));
        }
    }

    /// Score the copied window with member `k`, into that member's scratch buffers.
    fn score_copied(&mut self, k: u8) -> &Scratch {
        let scratch = match &mut self.rough_scratch {
            Some(s) if k == crate::model::gate::ROUGH => s,
            _ => &mut self.scratch,
        };
        self.model.member(k).score(&self.window, scratch);
        scratch
    }

    /// Windows are no longer consecutive (a break, or windows dropped unscored): the rule's
    /// streaks and the envelope's count restart; the envelope's flag stays as it was.
    fn reset_streaks(&mut self) {
        self.rule.reset();
        self.envelope_streak = 0;
    }

    /// Copy the window whose last sample is `end` (still in the history) out, oldest first.
    fn copy_window(&mut self, end: u64) {
        let cap = self.ring.len();
        let w = self.window.len();
        let start = ((end + 1 - w as u64) % cap as u64) as usize;
        let first = (cap - start).min(w);
        self.window[..first].copy_from_slice(&self.ring[start..start + first]);
        self.window[first..].copy_from_slice(&self.ring[..w - first]);
    }

    /// Score the window ending at sample `end` and put it to the rule.
    fn score(&mut self, end: u64) -> (ScoredWindow, Option<Detection>) {
        let end_t_s = self.ring_t[(end % self.ring.len() as u64) as usize];
        self.copy_window(end);
        let k = match &self.model.gated {
            Some(g) => g.gate.choose(self.member, g.gate.activity(&self.window)),
            None => crate::model::gate::CALM,
        };
        if self.member.is_some_and(|m| m != k) {
            // The two members' rules and envelopes count different things: their streaks do
            // not add. The envelope's flag stays until the new member's windows in a row say
            // otherwise.
            self.member_switches += 1;
            self.reset_streaks();
        }
        self.member = Some(k);
        if k != crate::model::gate::CALM {
            self.rough_windows += 1;
        }
        let scratch = self.score_copied(k);
        let mut p = [0.0f32; MAX_CLASSES];
        let n = scratch.proba.len().min(MAX_CLASSES);
        p[..n].copy_from_slice(&scratch.proba[..n]);
        let envelope = scratch.envelope;
        self.windows_scored += 1;
        self.scored_since_break = true;
        let m = self.model.member(k);
        let outside = match (&m.envelope, &envelope) {
            (Some(e), Some(st)) => e.exceeded(st),
            _ => false,
        };
        // The weight the flight implies, averaged whichever member scores.
        let mut implied_weight_lb = None;
        let mut heavy = false;
        if let Some(c) = &self.model.weight_check {
            // The window's samples' terms, oldest first, as `copy_window` takes the samples.
            let cap = self.trim.len();
            let w = self.window.len();
            let start = ((end + 1 - w as u64) % cap as u64) as usize;
            let first = (cap - start).min(w);
            let terms = self.trim[start..start + first]
                .iter()
                .chain(&self.trim[..w - first])
                .copied();
            if let Some(w) = c.terms_weight_lb(terms) {
                let dt = weight_dt_s(self.weight_last_t_s, end_t_s, self.model.tick_period_s);
                self.weight.update(w, dt, c.time_constant_s);
                self.weight_last_t_s = Some(end_t_s);
            }
            implied_weight_lb = self.weight.ready(c.time_constant_s);
            heavy = implied_weight_lb.is_some_and(|w| c.exceeded(w));
            if heavy {
                self.weight_outside_windows += 1;
            }
        }
        let outside = outside || heavy;
        if outside {
            self.outside_windows += 1;
        }
        // A weight check is part of an envelope (`Model::validate`), whose persistence it takes.
        if let Some(ticks) = m.envelope.as_ref().map(|e| e.ticks) {
            // Count the windows that would change the flag; flip it after `ticks` in a row.
            if outside != self.envelope_flag {
                self.envelope_streak = self.envelope_streak.saturating_add(1);
                if self.envelope_streak >= ticks {
                    self.envelope_flag = outside;
                    self.envelope_streak = 0;
                }
            } else {
                self.envelope_streak = 0;
            }
        }
        let fired = self.rule.update(&m.rule, &p[..n]);
        let mut detection = None;
        if let (Some(k), None) = (fired, self.latched) {
            let d = Detection {
                class: DamageCase::ALL
                    .get(k)
                    .copied()
                    .unwrap_or(DamageCase::Nominal),
                probability: p[k],
                telemetry_t_s: end_t_s,
            };
            self.latched = Some(d);
            detection = Some(d);
        }
        (
            ScoredWindow {
                end_t_s,
                proba: p,
                envelope,
                implied_weight_lb,
                outside,
                flagged: self.envelope_flag,
                member: k,
            },
            detection,
        )
    }

    /// One tick at telemetry-clock time `now_t` (the time the newest sample should have by
    /// now): score the oldest completed window (the two oldest when two or more wait), apply
    /// the rule, update the state. Allocation-free.
    pub fn tick(&mut self, now_t: f64) -> TickOutcome {
        let before = self.state;
        let mut detection = None;
        let mut scored = [None; 2];
        let fresh = self
            .last_sample_t
            .is_some_and(|t| now_t - t <= self.max_age_s);
        // Heard from the autopilot (a sample, or an ATTITUDE that made none) but nothing fresh
        // to score: DEGRADED. WARMING_UP is only for a fresh stream still filling its window.
        let heard = self.last_sample_t.is_some() || self.last_unusable_t.is_some();
        let next = if !fresh && heard {
            // Windows still waiting are older than the allowed age: never scored.
            self.reset_streaks();
            self.lagged_windows += self.n_pending as u64;
            self.n_pending = 0;
            MonitorState::Degraded
        } else {
            let take = self.n_pending.min(2);
            for slot in scored.iter_mut().take(take) {
                let end = self.pending[0];
                self.pending.copy_within(1.., 0);
                self.n_pending -= 1;
                // Always still held (the history has room for every pending window); checked
                // so that a broken invariant skips a window rather than scoring a wrong one.
                let oldest = self.pushed - self.len as u64;
                if end + 1 < oldest + self.window.len() as u64 {
                    self.lagged_windows += 1;
                    self.reset_streaks();
                    continue;
                }
                let (window, d) = self.score(end);
                *slot = Some(window);
                detection = detection.or(d);
            }
            if self.latched.is_some() {
                MonitorState::Alert
            } else if self.scored_since_break && self.envelope_flag {
                MonitorState::OutOfEnvelope
            } else if self.scored_since_break {
                MonitorState::Monitoring
            } else {
                MonitorState::WarmingUp
            }
        };
        // A latched alert stays the state while telemetry flows.
        let next = if self.latched.is_some() && next != MonitorState::Degraded {
            MonitorState::Alert
        } else {
            next
        };
        if next == MonitorState::OutOfEnvelope && before != next {
            self.out_of_envelope_entries += 1;
        }
        self.state = next;
        TickOutcome {
            state: next,
            changed_from: (next != before).then_some(before),
            detection,
            scored,
        }
    }
}

/// The time a window ending at `end_t_s` adds to the weight average whose last window ended at
/// `last_t_s`: whole tick periods, so that consecutive windows add exactly one (their end
/// samples sit up to half a sample off the boundaries) and windows lagged unscored, or without
/// an estimate, between the two add theirs.
fn weight_dt_s(last_t_s: Option<f64>, end_t_s: f64, tick_period_s: f64) -> f64 {
    match last_t_s {
        Some(t) => ((end_t_s - t) / tick_period_s).round().max(1.0) * tick_period_s,
        None => tick_period_s,
    }
}

/// A clock driven by telemetry time instead of the wall clock: ticks fall on whole multiples
/// of the tick period in telemetry time, and the tick at time T runs once the window of T has
/// ended (at the sample nearest T) and before any later sample. So each tick scores exactly the
/// window of its boundary, and a recorded hour is scored in seconds with the decisions the wall
/// clock gives on the same samples: the same windows in the same order (only the wall-clock
/// time at which each is scored differs).
#[derive(Debug, Clone)]
pub struct TelemetryClock {
    period_s: f64,
    /// Index of the next tick: it falls at `next_k x period_s`.
    next_k: Option<i64>,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks not run inside a long silence (after the one that saw it go stale).
    pub skipped: u64,
}

impl TelemetryClock {
    /// A clock ticking every `period_s` of telemetry time.
    pub fn new(period_s: f64) -> TelemetryClock {
        TelemetryClock {
            period_s,
            next_k: None,
            ticks: 0,
            skipped: 0,
        }
    }

    /// Feed one grid sample: first run the ticks due before it (those whose windows ended at
    /// an earlier sample, calling `on_tick` with each tick's time and outcome), then push the
    /// sample. A time jump restarts the schedule at the sample. In a silence longer than the
    /// allowed sample age only the ticks up to the first that saw it go stale run; the rest are
    /// counted as skipped.
    pub fn push(
        &mut self,
        core: &mut ScorerCore,
        t: f64,
        s: &Sample,
        continuity: Continuity,
        mut on_tick: impl FnMut(f64, &TickOutcome, &ScorerCore),
    ) {
        if continuity == Continuity::Dropped {
            return;
        }
        if continuity == Continuity::TimeJump {
            self.next_k = None;
        }
        let p = self.period_s;
        let rate = core.model().sample_rate_hz;
        // Ticks before this one: the windows they score ended at the previous sample or before.
        let mut due = boundary_index(p, rate, t - 1.0 / rate);
        // An ATTITUDE that made no sample: the resampler may still fill the grid up to it from
        // the next good sample, so the ticks it passed run only once they are past the allowed
        // age (they find the telemetry stale, and nothing can fill them any more).
        if continuity == Continuity::Unusable
            && let Some(l) = core.last_sample_t()
        {
            let stale_from = (((l + core.max_age_s) / p).floor() as i64).saturating_add(1);
            if due <= stale_from {
                due = due.min(self.next_k.unwrap_or(due));
            }
        }
        let mut k = self.next_k.unwrap_or(due);
        let stale_after = core.last_heard_t().map(|l| l + core.max_age_s);
        while k < due {
            let tick_t = k as f64 * p;
            let out = core.tick(tick_t);
            self.ticks += 1;
            on_tick(tick_t, &out, core);
            k += 1;
            if stale_after.is_some_and(|s| tick_t > s) {
                // Nothing changes until the next sample: jump to the last tick before it.
                self.skipped += due.saturating_sub(k).max(0) as u64;
                k = due;
                break;
            }
        }
        self.next_k = Some(k);
        core.push(t, s, continuity);
    }

    /// Run the ticks whose windows the last sample, at telemetry time `t`, ended (the end of
    /// a recording).
    pub fn finish(
        &mut self,
        core: &mut ScorerCore,
        t: f64,
        mut on_tick: impl FnMut(f64, &TickOutcome, &ScorerCore),
    ) {
        let p = self.period_s;
        let Some(mut k) = self.next_k else { return };
        let due = boundary_index(p, core.model().sample_rate_hz, t);
        while k < due {
            let tick_t = k as f64 * p;
            let out = core.tick(tick_t);
            self.ticks += 1;
            on_tick(tick_t, &out, core);
            k += 1;
        }
        self.next_k = Some(k);
    }
}

/// Gap lengths [`CpuGaps`] counts, us.
pub const GAP_THRESHOLDS_US: [f64; 5] = [10.0, 20.0, 50.0, 100.0, 1000.0];

/// How often the CPU was taken away from a thread that only reads the clock: interrupts, the
/// kernel, other threads and, on a virtual machine, the host. A tick that meets such a gap is
/// that much longer, so `damage-monitor bench` prints this next to its tick figures to judge
/// the computer as well as the code.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CpuGaps {
    /// Seconds observed.
    pub seconds: f64,
    /// Gaps between two consecutive clock reads longer than each of [`GAP_THRESHOLDS_US`].
    pub counts: [u64; GAP_THRESHOLDS_US.len()],
    /// The longest gap, us.
    pub longest_us: f64,
    /// The time spent in gaps longer than the first threshold, us.
    pub lost_us: f64,
}

impl CpuGaps {
    /// Count one gap between two clock reads.
    pub fn observe(&mut self, gap_us: f64) {
        if gap_us > GAP_THRESHOLDS_US[0] {
            self.lost_us += gap_us;
        }
        for (c, t) in self.counts.iter_mut().zip(GAP_THRESHOLDS_US) {
            *c += u64::from(gap_us > t);
        }
        self.longest_us = self.longest_us.max(gap_us);
    }

    /// Gaps longer than each threshold per second observed.
    pub fn per_second(&self) -> [f64; GAP_THRESHOLDS_US.len()] {
        self.counts
            .map(|c| c as f64 / self.seconds.max(f64::MIN_POSITIVE))
    }

    /// The share of the time observed that was lost in gaps.
    pub fn lost_share(&self) -> f64 {
        self.lost_us * 1e-6 / self.seconds.max(f64::MIN_POSITIVE)
    }

    /// Spin on the clock on the calling thread for `duration` and count the gaps.
    pub fn measure(duration: std::time::Duration) -> CpuGaps {
        let start = std::time::Instant::now();
        let mut gaps = CpuGaps::default();
        let mut last = start;
        loop {
            let now = std::time::Instant::now();
            gaps.observe((now - last).as_secs_f64() * 1e6);
            last = now;
            if now - start >= duration {
                break;
            }
        }
        gaps.seconds = (last - start).as_secs_f64();
        gaps
    }
}

#[cfg(all(test, feature = "sim"))]
mod tests {
    use super::*;
    use crate::model::shipped_model;
    use crate::sim::{self, DesignPoint, FlightSpec};
    use std::sync::Arc;

    #[test]
    fn cpu_gaps_count_each_gap_under_every_threshold_it_exceeds() {
        let mut g = CpuGaps {
            seconds: 2.0,
            ..CpuGaps::default()
        };
        for gap in [0.05, 5.0, 15.0, 60.0, 60.0, 2500.0] {
            g.observe(gap);
        }
        assert_eq!(g.counts, [4, 3, 3, 1, 1]);
        assert_eq!(g.per_second(), [2.0, 1.5, 1.5, 0.5, 0.5]);
        assert_eq!(g.longest_us, 2500.0);
        assert!((g.lost_share() - 2635.0e-6 / 2.0).abs() < 1e-12);
        let m = CpuGaps::measure(std::time::Duration::from_millis(20));
        assert!(m.seconds >= 0.02 && m.seconds < 5.0, "{m:?}");
        assert!(m.counts.windows(2).all(|w| w[0] >= w[1]), "{m:?}");
        assert!(
            m.lost_share() <= 1.0 && m.longest_us <= m.seconds * 1e6,
            "{m:?}"
        );
    }

    /// The paper's flight at design point `seed`.
    fn paper_flight(seed: u64, case: DamageCase) -> crate::telemetry::Flight {
        sim::simulate(&FlightSpec::paper(DesignPoint::from_seed(seed), case))
            .unwrap()
            .flight
    }

    /// The paper flight at design point 11 fed sample by sample, ticked every 0.05 s of
    /// telemetry time: the outcomes and the tick times.
    fn run(case: DamageCase) -> (Vec<TickOutcome>, Vec<f64>) {
        let f = paper_flight(11, case);
        let (_, out) = ticks_of(Arc::new(shipped_model().unwrap()), &f);
        let times = (0..f.samples.len())
            .step_by(10)
            .map(|i| f.time_s(i))
            .collect();
        (out, times)
    }

    #[test]
    fn telemetry_that_makes_no_sample_is_degraded_not_warming_up() {
        let model = Arc::new(shipped_model().unwrap());
        let mut core = ScorerCore::new(model, 0.5);
        // Nothing heard: warming up.
        assert_eq!(core.tick(1.0).state, MonitorState::WarmingUp);
        // ATTITUDE arriving but unusable: degraded, and the clock knows telemetry time.
        core.push(
            1.0,
            &[0.0; crate::telemetry::N_CHANNELS],
            Continuity::Unusable,
        );
        assert_eq!(core.last_sample_t(), None);
        assert_eq!(core.last_heard_t(), Some(1.0));
        let o = core.tick(1.05);
        assert_eq!(o.state, MonitorState::Degraded);
        assert_eq!(o.changed_from, Some(MonitorState::WarmingUp));
        assert_eq!(core.samples, 0);
        // Samples then come: warming up again while the window fills.
        core.push(
            2.0,
            &[0.0; crate::telemetry::N_CHANNELS],
            Continuity::Continuous,
        );
        assert_eq!(core.tick(2.0).state, MonitorState::WarmingUp);
        assert_eq!(core.last_heard_t(), Some(2.0));
    }

    /// Feed `f` and tick every 0.05 s through `model`.
    fn ticks_of(model: Arc<Model>, f: &crate::telemetry::Flight) -> (ScorerCore, Vec<TickOutcome>) {
        let mut core = ScorerCore::new(model, 0.5);
        let mut out = Vec::new();
        for (i, s) in f.samples.iter().enumerate() {
            let t = f.time_s(i);
            core.push(t, s, Continuity::Continuous);
            if i % 10 == 0 {
                out.push(core.tick(t));
            }
        }
        (core, out)
    }

    #[test]
    fn out_of_envelope_after_its_windows_in_a_row_monitoring_when_back_and_alerts_first() {
        use crate::model::envelope::Envelope;
        let mut m = shipped_model().unwrap();
        let t = m.projection.n_components();
        m.envelope = Some(Envelope {
            mean: vec![0.0; t],
            inv_sd: vec![0.0; t],
            spe_limit: f32::MAX,
            t2_limit: f32::MAX,
            ticks: 3,
        });
        let f = paper_flight(11, DamageCase::Nominal);
        // Limits beyond reach: monitoring, and the statistics of every window.
        let (_, out) = ticks_of(Arc::new(m.clone()), &f);
        let spe: Vec<f64> = out
            .iter()
            .flat_map(|o| o.scored.iter().flatten())
            .map(|w| w.envelope.unwrap().spe)
            .collect();
        assert!(spe.len() > 50 && spe.iter().all(|v| v.is_finite() && *v > 0.0));
        assert!(out.iter().all(|o| o.state != MonitorState::OutOfEnvelope));
        // A limit at the median: the state follows the streaks of windows beyond it.
        let mut sorted = spe.clone();
        sorted.sort_by(f64::total_cmp);
        let limit = sorted[sorted.len() / 2] as f32;
        m.envelope.as_mut().unwrap().spe_limit = limit;
        let (core, out) = ticks_of(Arc::new(m.clone()), &f);
        // Flagged after 3 windows in a row outside, unflagged after 3 in a row inside.
        let (mut flag, mut streak) = (false, 0);
        let mut entries = 0;
        let mut prev = MonitorState::WarmingUp;
        for o in &out {
            for w in o.scored.iter().flatten() {
                assert_eq!(w.outside, w.envelope.unwrap().spe > f64::from(limit));
                streak = if w.outside != flag { streak + 1 } else { 0 };
                if streak == 3 {
                    (flag, streak) = (w.outside, 0);
                }
                assert_eq!(w.flagged, flag);
            }
            if o.scored.iter().flatten().count() > 0 {
                let want = if flag {
                    MonitorState::OutOfEnvelope
                } else {
                    MonitorState::Monitoring
                };
                assert_eq!(o.state, want);
            }
            entries += usize::from(o.state == MonitorState::OutOfEnvelope && prev != o.state);
            prev = o.state;
        }
        assert!(entries >= 1, "the median limit never held for 3 windows");
        assert_eq!(core.out_of_envelope_entries, entries as u64);
        assert_eq!(
            core.outside_windows,
            spe.iter().filter(|v| **v > f64::from(limit)).count() as u64
        );
        assert!(
            out.iter()
                .any(|o| o.changed_from == Some(MonitorState::OutOfEnvelope)
                    && o.state == MonitorState::Monitoring)
        );
        // Every window outside: the wing alert still fires and takes over the state.
        m.envelope.as_mut().unwrap().spe_limit = 1e-30;
        let mut late = FlightSpec::paper(DesignPoint::from_seed(11), DamageCase::Wing);
        (late.onset_s, late.duration_s) = (7.0, 10.0);
        let (core, out) = ticks_of(Arc::new(m), &sim::simulate(&late).unwrap().flight);
        let fired = out.iter().position(|o| o.detection.is_some()).unwrap();
        assert_eq!(out[fired - 1].state, MonitorState::OutOfEnvelope);
        assert!(out[fired..].iter().all(|o| o.state == MonitorState::Alert));
        assert_eq!(core.out_of_envelope_entries, 1);
    }

    /// The shipped model with an open envelope and a weight check of a 1 s time constant and a
    /// wide range.
    fn weight_checked_model() -> (Model, crate::model::envelope::WeightCheck) {
        let mut m = shipped_model().unwrap();
        let t = m.projection.n_components();
        m.envelope = Some(crate::model::envelope::Envelope {
            mean: vec![0.0; t],
            inv_sd: vec![0.0; t],
            spe_limit: f32::MAX,
            t2_limit: f32::MAX,
            ticks: 3,
        });
        let check = crate::model::envelope::WeightCheck {
            coef: [2.8, 0.05, 0.0, 0.0],
            time_constant_s: 1.0,
            min_lb: 1.0,
            max_lb: 1e6,
        };
        m.weight_check = Some(check.clone());
        (m, check)
    }

    #[test]
    fn an_implied_weight_outside_the_check_flags_the_flight_once_its_average_is_ready() {
        use crate::model::envelope::WeightAverage;
        let (mut m, check) = weight_checked_model();
        let f = paper_flight(11, DamageCase::Nominal);
        let (core, out) = ticks_of(Arc::new(m.clone()), &f);
        let scored: Vec<ScoredWindow> = out.iter().flat_map(|o| o.scored).flatten().collect();
        assert!(scored.len() > 40);
        // The average the scorer reports is the windows' own, ready after one time constant.
        let mut a = WeightAverage::default();
        let mut ready = 0;
        for (k, w) in scored.iter().enumerate() {
            let end = ((w.end_t_s - f.t0_s) * f.rate_hz).round() as usize;
            let win = &f.samples[end + 1 - m.window_samples()..=end];
            a.update(check.window_weight_lb(win).unwrap(), m.tick_period_s, 1.0);
            assert_eq!(w.implied_weight_lb, a.ready(1.0), "window {k}");
            ready += usize::from(w.implied_weight_lb.is_some());
            assert!(!w.outside && !w.flagged);
        }
        // 1 s of 0.05 s windows: the 20th (or, rounded, the 21st) is the first ready.
        let first = scored.len() - ready;
        assert!((19..=20).contains(&first), "{first}");
        assert_eq!(core.weight_outside_windows, 0);
        let lb = scored.last().unwrap().implied_weight_lb.unwrap();
        assert!(lb > 20.0 && lb < 100.0, "{lb}");
        // A range the flight is above: outside from the first ready window, flagged three
        // windows later, counted as the weight's.
        m.weight_check.as_mut().unwrap().max_lb = 10.0;
        let (core, out) = ticks_of(Arc::new(m), &f);
        let scored: Vec<ScoredWindow> = out.iter().flat_map(|o| o.scored).flatten().collect();
        assert!(scored[..first].iter().all(|w| !w.outside));
        assert!(scored[first..].iter().all(|w| w.outside));
        assert!(!scored[first + 1].flagged && scored[first + 2].flagged);
        assert_eq!(core.weight_outside_windows, ready as u64);
        assert_eq!(core.outside_windows, core.weight_outside_windows);
        assert_eq!(core.out_of_envelope_entries, 1);
        assert_eq!(out.last().unwrap().state, MonitorState::OutOfEnvelope);
    }

    /// Windows lagged unscored between two scored ones count in the weight average's time: it
    /// is ready one time constant of telemetry after its first window, however few windows
    /// were scored in it.
    #[test]
    fn the_weight_average_counts_the_time_of_windows_lagged_unscored() {
        use crate::model::envelope::WeightAverage;
        let (m, check) = weight_checked_model();
        let f = paper_flight(11, DamageCase::Nominal);
        let tp = m.tick_period_s;
        let mut core = ScorerCore::new(Arc::new(m.clone()), 0.5);
        let mut scored = Vec::new();
        // A tick every 0.5 s: ten windows complete between ticks, two are scored, the rest
        // wait or are dropped.
        for (i, s) in f.samples.iter().enumerate() {
            let t = f.time_s(i);
            core.push(t, s, Continuity::Continuous);
            if i % 100 == 0 {
                scored.extend(core.tick(t).scored.into_iter().flatten());
            }
        }
        assert!(core.lagged_windows > 0);
        let mut a = WeightAverage::default();
        let mut last: Option<f64> = None;
        for (k, w) in scored.iter().enumerate() {
            let end = ((w.end_t_s - f.t0_s) * f.rate_hz).round() as usize;
            let win = &f.samples[end + 1 - m.window_samples()..=end];
            let dt = last.map_or(tp, |l| ((w.end_t_s - l) / tp).round().max(1.0) * tp);
            a.update(check.window_weight_lb(win).unwrap(), dt, 1.0);
            last = Some(w.end_t_s);
            assert_eq!(w.implied_weight_lb, a.ready(1.0), "window {k}");
        }
        let first = scored
            .iter()
            .position(|w| w.implied_weight_lb.is_some())
            .unwrap();
        let ready_after_s = scored[first].end_t_s - scored[0].end_t_s;
        // Its first time constant, up to the next scored window (a tick's 0.5 s at most).
        assert!(
            ready_after_s >= 1.0 - tp - 1e-9 && ready_after_s <= 1.5 + 1e-9,
            "{ready_after_s} s after the first window, {first} windows"
        );
        assert!(first < 19, "{first}");
    }

    /// The shipped model gated with a copy of itself whose rule never fires, on the elevator
    /// command's activity (rise 1, fall 0.5).
    fn gated_with_a_mute_copy() -> Model {
        use crate::model::file::Gated;
        use crate::model::gate::Gate;
        let m = shipped_model().unwrap();
        let mut mute = m.clone();
        mute.rule.steps = u32::MAX;
        let mut g = m;
        g.gated = Some(Gated {
            gate: Gate {
                channel: crate::telemetry::Channel::ElevatorCommand.index() as u8,
                rise: 1.0,
                fall: 0.5,
            },
            rough: Box::new(mute),
        });
        g
    }

    #[test]
    fn a_gated_model_scores_each_window_with_the_member_its_air_chooses() {
        use crate::model::gate::{CALM, ROUGH};
        let c = crate::telemetry::Channel::ElevatorCommand.index();
        let model = Arc::new(gated_with_a_mute_copy());
        let mut f = paper_flight(11, DamageCase::Wing);
        // A quiet command: the calm member, which detects the wing as the model alone does.
        let (core, out) = ticks_of(model.clone(), &f);
        let (alone, _) = run(DamageCase::Wing);
        let fired = |o: &[TickOutcome]| o.iter().position(|o| o.detection.is_some());
        assert_eq!(fired(&out), fired(&alone));
        assert!(fired(&out).is_some());
        assert_eq!(
            (core.member(), core.rough_windows, core.member_switches),
            (Some(CALM), 0, 0)
        );
        // A command working hard throughout (each change 4 %): the mute rough member, no alert.
        for (i, s) in f.samples.iter_mut().enumerate() {
            s[c] = if i % 2 == 0 { 2.0 } else { -2.0 };
        }
        let (core, out) = ticks_of(model.clone(), &f);
        assert!(fired(&out).is_none());
        assert_eq!(core.member(), Some(ROUGH));
        assert_eq!(core.rough_windows, core.windows_scored);
        assert!(
            out.iter()
                .flat_map(|o| o.scored.iter().flatten())
                .all(|w| w.member == ROUGH)
        );
        // Working hard for the first 2 s only: rough until the window holds none of it (the
        // activity falls through the fall threshold on the way), then calm, whose streak starts
        // afresh at the change: the wing's alert comes at the second calm window.
        for (i, s) in f.samples.iter_mut().enumerate() {
            if f.t0_s + i as f64 / f.rate_hz >= 2.0 {
                s[c] = 0.0;
            }
        }
        let (mut core, out) = ticks_of(model, &f);
        assert_eq!((core.member(), core.member_switches), (Some(CALM), 1));
        // A break forgets the member: the next flight's first window chooses afresh.
        core.push(
            f.time_s(f.samples.len() - 1) + 1.0,
            &f.samples[0],
            Continuity::Gap,
        );
        assert_eq!(core.member(), None);
        let members: Vec<u8> = out
            .iter()
            .flat_map(|o| o.scored.iter().flatten())
            .map(|w| w.member)
            .collect();
        let first_calm = members.iter().position(|&m| m == CALM).unwrap();
        assert!(members[..first_calm].iter().all(|&m| m == ROUGH) && first_calm > 0);
        assert!(members[first_calm..].iter().all(|&m| m == CALM));
        let k = fired(&out).unwrap();
        let scored_before: usize = out[..k]
            .iter()
            .map(|o| o.scored.iter().flatten().count())
            .sum();
        assert_eq!(
            scored_before,
            first_calm + 1,
            "the alert at the second calm window"
        );
    }

    #[test]
    fn warms_up_then_monitors_and_latches_one_alert_naming_the_damage() {
        let (ticks, times) = run(DamageCase::Wing);
        let first_monitoring = ticks
            .iter()
            .position(|t| t.state != MonitorState::WarmingUp)
            .unwrap();
        assert!(
            (times[first_monitoring] - 5.0).abs() < 1e-9,
            "{}",
            times[first_monitoring]
        );
        let alerts: Vec<_> = ticks.iter().filter_map(|t| t.detection).collect();
        assert_eq!(alerts.len(), 1);
        assert_eq!(alerts[0].class, DamageCase::Wing);
        assert!(alerts[0].telemetry_t_s > 5.0 && alerts[0].telemetry_t_s < 6.0);
        assert_eq!(ticks.last().unwrap().state, MonitorState::Alert);
        let (ticks, _) = run(DamageCase::Nominal);
        assert!(ticks.iter().all(|t| t.detection.is_none()));
    }

    #[test]
    fn stale_telemetry_degrades_and_a_time_jump_restarts() {
        let model = Arc::new(shipped_model().unwrap());
        let mut core = ScorerCore::new(model, 0.2);
        assert_eq!(core.tick(0.0).state, MonitorState::WarmingUp);
        let s = [0.0; crate::telemetry::N_CHANNELS];
        core.push(0.0, &s, Continuity::Continuous);
        assert_eq!(core.tick(0.1).state, MonitorState::WarmingUp);
        let o = core.tick(1.0);
        assert_eq!(o.state, MonitorState::Degraded);
        assert_eq!(o.changed_from, Some(MonitorState::WarmingUp));
        core.push(0.0, &s, Continuity::TimeJump);
        assert_eq!(core.tick(0.0).state, MonitorState::WarmingUp);
        assert_eq!(core.breaks, 1);
    }

    #[test]
    fn the_telemetry_clock_ticks_on_its_grid_and_gives_the_same_alert_as_hand_ticking() {
        let model = Arc::new(shipped_model().unwrap());
        let period = model.tick_period_s;
        let f = sim::simulate(&FlightSpec::paper(
            DesignPoint::from_seed(11),
            DamageCase::Tail,
        ))
        .unwrap()
        .flight;
        let mut core = ScorerCore::new(model.clone(), 0.5);
        let mut clock = TelemetryClock::new(period);
        let mut ticks = Vec::new();
        for (i, s) in f.samples.iter().enumerate() {
            clock.push(
                &mut core,
                f.time_s(i),
                s,
                Continuity::Continuous,
                |t, o, _| ticks.push((t, *o)),
            );
        }
        clock.finish(&mut core, f.time_s(f.samples.len() - 1), |t, o, _| {
            ticks.push((t, *o))
        });
        // One tick per period over the flight, on whole multiples of the period.
        assert_eq!(ticks.len() as f64, (f.duration_s() / period).round() + 1.0);
        assert!(
            ticks
                .iter()
                .all(|(t, _)| ((t / period).round() * period - t).abs() < 1e-9)
        );
        let (hand, times) = run(DamageCase::Tail);
        let d = |v: &mut dyn Iterator<Item = Option<Detection>>| v.flatten().next().unwrap();
        let by_clock = d(&mut ticks.iter().map(|(_, o)| o.detection));
        let by_hand = d(&mut hand.iter().map(|o| o.detection));
        assert_eq!(by_clock, by_hand);
        assert_eq!(times.len(), hand.len());
        // A silence: one stale tick, the rest skipped, and a restart after it.
        let mut core = ScorerCore::new(model, 0.5);
        let mut clock = TelemetryClock::new(period);
        let mut states = Vec::new();
        let s = f.samples[0];
        clock.push(&mut core, 0.0, &s, Continuity::Continuous, |_, _, _| {});
        clock.push(&mut core, 100.0, &s, Continuity::Gap, |t, o, _| {
            states.push((t, o.state))
        });
        assert_eq!(states.last().unwrap().1, MonitorState::Degraded);
        assert!(states.len() < 20, "{}", states.len());
        assert_eq!(clock.ticks + clock.skipped, (100.0 / period) as u64);
    }

    /// Every tick the telemetry clock runs over a flight: (tick time, window end, proba) of
    /// the ticks that scored, and the first detection.
    fn by_telemetry_clock(
        model: &Arc<Model>,
        f: &crate::telemetry::Flight,
    ) -> (Vec<(f64, [f32; MAX_CLASSES])>, Option<Detection>) {
        let mut core = ScorerCore::new(model.clone(), 0.5);
        let mut clock = TelemetryClock::new(model.tick_period_s);
        let mut scored = Vec::new();
        let mut det = None;
        let mut note = |o: &TickOutcome| {
            scored.extend(o.scored.iter().flatten().map(|w| (w.end_t_s, w.proba)));
            det = det.or(o.detection);
        };
        for (i, s) in f.samples.iter().enumerate() {
            clock.push(
                &mut core,
                f.time_s(i),
                s,
                Continuity::Continuous,
                |_, o, _| note(o),
            );
        }
        clock.finish(&mut core, f.time_s(f.samples.len() - 1), |_, o, _| note(o));
        (scored, det)
    }

    /// The windows the rule sees do not depend on how the telemetry arrives: pushed in random
    /// bunches (0 to 3 periods' worth between ticks), every window ending on a period boundary
    /// is scored once, in order, with the telemetry clock's probabilities and detection; at
    /// 200 Hz (boundaries on samples) and at 50 Hz (boundaries between samples).
    #[test]
    fn bunched_telemetry_scores_each_boundary_window_once_in_order() {
        use rand::{RngExt, SeedableRng};
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for name in ["gtm-bank45.bin", "gtm-bank45-50hz.bin"] {
            let model = Arc::new(Model::load(&dir.join(name)).unwrap());
            let mut spec = FlightSpec::paper(DesignPoint::from_seed(11), DamageCase::Tail);
            spec.rate_hz = model.sample_rate_hz;
            let f = sim::simulate(&spec).unwrap().flight;
            let (want, want_det) = by_telemetry_clock(&model, &f);
            let per_period = model.tick_period_s * model.sample_rate_hz;
            // 3 s of 5 s-windows ending on 50 ms boundaries.
            assert_eq!(want.len(), 61, "{name}");
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let mut core = ScorerCore::new(model.clone(), 0.5);
            let (mut got, mut det, mut i) = (Vec::new(), None, 0);
            while i < f.samples.len() || core.pending_windows() > 0 {
                let n = rng.random_range(0..=(3.0 * per_period) as usize);
                for _ in 0..n.min(f.samples.len() - i) {
                    core.push(f.time_s(i), &f.samples[i], Continuity::Continuous);
                    i += 1;
                }
                let o = core.tick(f.time_s(i.max(1) - 1));
                assert!(core.pending_windows() < MAX_PENDING_WINDOWS, "{name}");
                got.extend(o.scored.iter().flatten().map(|w| (w.end_t_s, w.proba)));
                det = det.or(o.detection);
            }
            assert_eq!(core.lagged_windows, 0, "{name}");
            assert_eq!(got, want, "{name}");
            assert_eq!(det, want_det, "{name}");
            assert_eq!(det.unwrap().class, DamageCase::Tail, "{name}");
            // Each window ends at the sample nearest its boundary (the later of two equally
            // near, as training's `sample_index` rounds), boundaries one period apart.
            let (p, dt) = (model.tick_period_s, 1.0 / model.sample_rate_hz);
            for (k, (t, _)) in got.iter().enumerate() {
                let b = (5.0 / p + k as f64).round() * p;
                assert!(
                    t - b > -dt / 2.0 + 1e-9 && t - b <= dt / 2.0 + 1e-9,
                    "{name}: window {k} ends at {t}, boundary {b}"
                );
            }
            assert!(got.windows(2).all(|w| w[1].0 > w[0].0), "{name}");
        }
    }

    /// The flight that once alerted `rudder` over TCP: elevator damage whose windows ending
    /// 45-70 ms after the onset look like rudder damage (p up to 0.875). Scoring the newest
    /// sample at each tick, telemetry 20 ms late at one tick and on time at the next put two
    /// rudder windows 20 ms apart to the rule, and a tick that found no new sample put the same
    /// rudder window to it twice; either fired `rudder`. Now both deliveries score only the
    /// windows ending on period boundaries: elevator.
    #[test]
    fn late_or_repeated_telemetry_never_shows_the_rule_a_window_off_its_period() {
        let model = Arc::new(shipped_model().unwrap());
        let f = paper_flight(52, DamageCase::Elevator);
        let at = |t: f64| (t * 200.0).round() as usize;
        // (index of the last sample pushed before each tick) for the two deliveries.
        let late: Vec<usize> = (0..at(5.0))
            .step_by(10)
            .chain([at(5.045), at(5.065)])
            .chain((at(5.10)..f.samples.len()).step_by(10))
            .collect();
        let stalled: Vec<usize> = (0..at(5.06))
            .step_by(10)
            .chain([at(5.06), at(5.06)])
            .chain((at(5.10)..f.samples.len()).step_by(10))
            .collect();
        for (what, ends) in [("late", late), ("stalled", stalled)] {
            let mut core = ScorerCore::new(model.clone(), 0.5);
            let mut next = 0;
            let mut dets = Vec::new();
            for &e in &ends {
                while next <= e {
                    core.push(f.time_s(next), &f.samples[next], Continuity::Continuous);
                    next += 1;
                }
                dets.extend(core.tick(f.time_s(e)).detection);
            }
            assert_eq!(dets.len(), 1, "{what}: {dets:?}");
            assert_eq!(dets[0].class, DamageCase::Elevator, "{what}: {dets:?}");
        }
    }

    /// Windows the scorer fell too far behind on are dropped oldest first and counted, the
    /// rest scored in order two a tick; stale telemetry drops the waiting ones (counted); a
    /// gap empties the queue with the history.
    #[test]
    fn the_pending_windows_are_bounded_counted_when_dropped_and_cleared_by_breaks() {
        let model = Arc::new(shipped_model().unwrap());
        let f = paper_flight(3, DamageCase::Nominal);
        let mut core = ScorerCore::new(model, 0.5);
        let push = |core: &mut ScorerCore, r: std::ops::Range<usize>| {
            for i in r {
                core.push(f.time_s(i), &f.samples[i], Continuity::Continuous);
            }
        };
        // 5 s and 12 periods without a tick: windows at 5.00 .. 5.60, 13 of them.
        push(&mut core, 0..1121);
        assert_eq!(core.pending_windows(), MAX_PENDING_WINDOWS);
        assert_eq!(core.lagged_windows, 5);
        let mut ends = Vec::new();
        for _ in 0..4 {
            let o = core.tick(f.time_s(1120));
            assert_eq!(o.state, MonitorState::Monitoring);
            ends.extend(o.scored.iter().flatten().map(|w| w.end_t_s));
        }
        let want: Vec<f64> = (5..13).map(|k| f.time_s(1000 + 10 * k)).collect();
        assert_eq!(ends, want);
        assert_eq!(core.windows_scored, 8);
        // A tick with nothing new scores nothing and keeps the state.
        let o = core.tick(f.time_s(1120));
        assert_eq!(
            (o.scored, o.state),
            ([None, None], MonitorState::Monitoring)
        );
        // Two more windows, then the telemetry goes stale before a tick: both dropped.
        push(&mut core, 1121..1141);
        assert_eq!(core.pending_windows(), 2);
        let o = core.tick(f.time_s(1140) + 1.0);
        assert_eq!(o.state, MonitorState::Degraded);
        assert_eq!((core.pending_windows(), core.lagged_windows), (0, 7));
        // A gap with windows waiting: the history and the queue start again.
        push(&mut core, 1141..1161);
        assert_eq!(core.pending_windows(), 2);
        core.push(f.time_s(1400), &f.samples[1400], Continuity::Gap);
        assert_eq!((core.pending_windows(), core.breaks), (0, 1));
        assert_eq!(core.tick(f.time_s(1400)).state, MonitorState::WarmingUp);
    }

    /// An ATTITUDE that made no sample, between two good ones the resampler joins, does not run
    /// the ticks it passes early: each tick still scores its own window, one each.
    #[test]
    fn an_unusable_attitude_inside_the_allowed_gap_does_not_run_ticks_early() {
        let model = Arc::new(shipped_model().unwrap());
        let f = paper_flight(4, DamageCase::Nominal);
        let mut core = ScorerCore::new(model.clone(), 0.5);
        let mut clock = TelemetryClock::new(model.tick_period_s);
        let mut per_tick = Vec::new();
        let mut note = |t: f64, o: &TickOutcome| {
            per_tick.push((t, o.scored.iter().flatten().count()));
        };
        for i in 0..f.samples.len() {
            if i == 1213 {
                // After the good sample at 6.060 and past the boundary at 6.10, before the
                // resampler fills the grid up to it (from the next good sample).
                clock.push(
                    &mut core,
                    6.106,
                    &f.samples[0],
                    Continuity::Unusable,
                    |t, o, _| note(t, o),
                );
            }
            clock.push(
                &mut core,
                f.time_s(i),
                &f.samples[i],
                Continuity::Continuous,
                |t, o, _| note(t, o),
            );
        }
        let after: Vec<_> = per_tick.iter().filter(|(t, _)| *t > 5.0 - 1e-9).collect();
        assert_eq!(after.len(), 60);
        assert!(after.iter().all(|(_, n)| *n == 1), "{after:?}");
    }
}

#[cfg(test)]
mod window_end_tests {
    use super::*;

    /// On a 50 Hz grid every other 50 ms boundary falls half-way between two samples: the
    /// scorer ends that window at the later one, exactly where [`window_end_index`] says, and
    /// at 200 Hz on the boundary's own sample.
    #[test]
    fn the_scorer_ends_each_boundary_window_where_window_end_index_says() {
        for (file, rate) in [("gtm-bank45-50hz.bin", 50.0), ("gtm-bank45.bin", 200.0)] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("models")
                .join(file);
            let model = std::sync::Arc::new(Model::load(&path).unwrap());
            assert_eq!(model.sample_rate_hz, rate);
            let p = model.tick_period_s;
            let mut core = ScorerCore::new(model.clone(), f64::INFINITY);
            let mut clock = TelemetryClock::new(p);
            let t0 = 0.0;
            let mut ends = Vec::new();
            for i in 0..(8.0 * rate) as usize {
                let t = t0 + i as f64 / rate;
                let s = [i as f64; crate::telemetry::N_CHANNELS];
                clock.push(&mut core, t, &s, Continuity::Continuous, |_, o, _| {
                    ends.extend(o.scored.iter().flatten().map(|w| w.end_t_s));
                });
            }
            assert!(ends.len() > 50, "{file}: {}", ends.len());
            // The first full window ends at the window's length; one window per period after.
            for (k, end) in ends.iter().enumerate() {
                let boundary = model.window_s + k as f64 * p;
                let i = window_end_index(t0, rate, boundary);
                assert_eq!(*end, t0 + i as f64 / rate, "{file}: boundary {boundary}");
                let dt = (end - boundary) * rate;
                assert!(
                    (-0.5..=0.5 + 1e-9).contains(&dt),
                    "{file}: {end} for {boundary}"
                );
                if (dt - 0.5).abs() < 1e-6 {
                    // A tie: the later sample.
                    assert!(*end > boundary, "{file}");
                }
            }
        }
    }
}
