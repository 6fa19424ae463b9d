//! One window of telemetry -> one feature vector: the same function for training and for the
//! daemon's 20 Hz tick.
//!
//! A window is the last `window_samples` samples (5 s at the model's rate, 1001 at 200 Hz),
//! oldest first. The feature vector concatenates every sample's channels, time-major: entry
//! `i * 13 + c` is channel `c` of sample `i`, as the paper stacks its 1001 x 13 values.
//!
//! Three kinds ([`FeatureKind`]):
//!
//! * [`FeatureKind::Paper`]: the raw channels, as the paper uses them.
//! * [`FeatureKind::Invariant`] (the shipped models): independent of where and which way the
//!   aircraft flies. Longitude, latitude and altitude become metres forward, right and up of the
//!   window's last sample, in the frame of its heading; yaw becomes the unwrapped heading change
//!   relative to the last sample; roll is unwrapped through +-180 deg (anchored at the last
//!   sample) so a roll-over is continuous. Every channel is then divided by its scale
//!   ([`FeatureSpec::scales`], the channel's standard deviation over the training windows), so
//!   feet and degrees do not swamp each other in the PCA.
//!
//! * [`FeatureKind::Flight`]: the invariant transform, each window-block value then compressed
//!   by the recent block's `asinh` (so a departing aircraft's hundred-degree excursions do not
//!   outweigh the degree-sized signatures of damage under an autopilot), its scales fitted on
//!   undamaged windows.
//!
//! Optionally ([`FeatureSpec::recent_samples`] > 0) a second block follows the window: the last
//! `recent_samples` samples again, each as its change `d` since the first of them, compressed as
//! `recent_weight * asinh(d / recent_scale)` (a fast asinh, [`compress`]), where the scale is the spread of such changes over
//! the nominal training windows (floored at the sensor noise). The compression keeps the small
//! changes of the first tenths of a second after damage apart from zero, while the large
//! changes of a rolling or departing aircraft do not swamp them. A 5 s window holds only 2 % post-onset samples
//! 0.1 s after onset; this block gives the newest evidence weight in the PCA, so the first
//! tenths of a second of damage are not averaged away.
//!
//! The recent block's changes are measured from its first sample ([`RecentReference::First`],
//! the shipped models), or from the mean of the window's samples before the block
//! ([`RecentReference::Mean`]): a reference averaged over seconds instead of one sample, so
//! that a surface command that gusts move about, or a noisy rate, shows its shift after damage
//! instead of the noise of one sample.
//!
//! A model may end its vector, after the response block if it has one (below), with a
//! short-change block ([`FeatureSpec::short_rows`] > 0):
//! the newest sample's change since the sample `j * short_step` before it, for `j` from 1 to
//! `short_rows` (within the recent block), each divided by the spread of such changes over the
//! nominal training windows and compressed and weighted like the recent block. Gusts move a
//! channel over seconds, so a change measured from a reference a second or more back carries
//! their slow wander; over a tenth of a second they move it little, while a damage's first
//! answer (the autopilot's aileron against a lost wingtip) is already there (`survey
//! --signatures`: the disturbance of a lag is `d(t + tau) - d(t)`). These values also reach
//! the forest directly, beside the principal component scores ([`FeatureSpec::n_direct`]):
//! a handful of entries among a thousand weigh little in the PCA's leading directions, and a
//! tree can then split on the aileron's last tenth of a second itself.
//!
//! A model that reads the commands may follow the recent block with the response block
//! ([`FeatureSpec::response_weight`] > 0): for each axis, the aileron's roll, the elevator's
//! pitch and the rudder's yaw, a least-squares fit over the recent block of the angular
//! acceleration (central differences of p, q, r) on the command one sample earlier and the
//! rate itself, `p' = a (command) + b (rate) + c`; the block holds each axis's `a` and `b`,
//! each divided by its spread over the nominal training windows, compressed and weighted like
//! the recent block. `a` is the surface's effectiveness as the flight shows it: a surface that is
//! gone no longer moves the aircraft however hard the autopilot commands it, and gusts, which
//! shake the commands about, are what excites the fit.
//!
//! With [`FeatureSpec::response_airflow`] each axis's fit also takes the airflow angle that
//! drives its aerodynamic moment, sideslip for roll and yaw (dihedral and weathercock
//! stability) and angle of attack for pitch: `p' = a (command) + b (rate) + d (angle) + c`.
//! A gust turns the aircraft through that angle, and the autopilot answers the gust with the
//! command, so without the angle the gust's own moment is read as part of the command's
//! effectiveness; with it, `a` is the surface's alone (`survey --responses
//! --response-airflow`). The block then holds each axis's `a` fitted without the angle and
//! with it, in place of `a` and `b`: the two answer different losses (a 100-per-class model
//! in MIL-F-8785C light turbulence detects 74 rudder losses with both, 74 with the angle's
//! alone and 46 without it, and 72, 63 and 77 elevator losses).
//!
//! [`extract`] writes into a caller's buffer and allocates nothing.

use serde::{Deserialize, Serialize};

use crate::telemetry::{Channel, LocalFrame, N_CHANNELS, N_KINEMATIC, Sample};

/// Which feature transform.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FeatureKind {
    /// Raw channels, as in the paper.
    Paper,
    /// Location- and heading-invariant, unwrapped and scaled (see the module docs).
    Invariant,
    /// As [`FeatureKind::Invariant`], with the window block compressed like the recent block
    /// (`asinh` of the scaled value) and the scales fitted on the undamaged training windows
    /// only: for closed-loop training sets, whose departing flights would otherwise set the
    /// scales and fill the leading principal components with departures.
    Flight,
}

impl FeatureKind {
    /// Name used on the command line and in reports.
    pub const fn name(self) -> &'static str {
        match self {
            FeatureKind::Paper => "paper",
            FeatureKind::Invariant => "invariant",
            FeatureKind::Flight => "flight",
        }
    }
}

impl std::str::FromStr for FeatureKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "paper" => Ok(FeatureKind::Paper),
            "invariant" => Ok(FeatureKind::Invariant),
            "flight" => Ok(FeatureKind::Flight),
            _ => Err(format!(
                "unknown feature kind `{s}` (expected paper, invariant or flight)"
            )),
        }
    }
}

/// Which channels of a sample a model reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ChannelSet {
    /// The 13 kinematic channels of the paper's Table 1.
    #[default]
    Kinematic,
    /// The kinematic channels and the autopilot's four commands (SERVO_OUTPUT_RAW).
    WithCommands,
}

impl ChannelSet {
    /// Channels read, in column order (the first [`ChannelSet::count`] of a sample).
    pub const fn channels(self) -> &'static [Channel] {
        match self {
            ChannelSet::Kinematic => &Channel::KINEMATIC,
            ChannelSet::WithCommands => &Channel::ALL,
        }
    }

    /// Number of channels read.
    pub const fn count(self) -> usize {
        match self {
            ChannelSet::Kinematic => N_KINEMATIC,
            ChannelSet::WithCommands => N_CHANNELS,
        }
    }

    /// Whether the set holds the autopilot's commands.
    pub const fn commands(self) -> bool {
        matches!(self, ChannelSet::WithCommands)
    }

    /// Name in reports and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            ChannelSet::Kinematic => "kinematic",
            ChannelSet::WithCommands => "with-commands",
        }
    }
}

impl std::str::FromStr for ChannelSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "kinematic" => Ok(ChannelSet::Kinematic),
            "with-commands" => Ok(ChannelSet::WithCommands),
            _ => Err(format!(
                "unknown channel set `{s}` (expected kinematic or with-commands)"
            )),
        }
    }
}

/// Values in the response block: effectiveness and damping of each of the three axes (with
/// [`FeatureSpec::response_airflow`], effectiveness fitted without the airflow angle and with it).
pub const N_RESPONSE: usize = 6;

/// The axes of the response block: (command, angular rate).
pub const RESPONSE_AXES: [(Channel, Channel); 3] = [
    (Channel::AileronCommand, Channel::P),
    (Channel::ElevatorCommand, Channel::Q),
    (Channel::RudderCommand, Channel::R),
];

/// The airflow angle of each axis of [`RESPONSE_AXES`] in the fit with
/// [`FeatureSpec::response_airflow`]: sideslip for roll and yaw, angle of attack for pitch.
pub const RESPONSE_AIRFLOW: [Channel; 3] = [Channel::Beta, Channel::Alpha, Channel::Beta];

/// The response block's values of recent rows `row(j)` (`n` rows, oldest first, transformed and
/// unscaled): per axis of [`RESPONSE_AXES`], the least-squares `a` and `b` of
/// `rate'(j) = a command(j - 1) + b rate(j) + c` over the rows that have both neighbours, with
/// the rate's derivative as the central difference per sample; with `airflow`, that `a` and
/// then the `a` of `rate'(j) = a command(j - 1) + b rate(j) + d angle(j) + c` (the angle of
/// [`RESPONSE_AIRFLOW`]) in place of `b`. 0 where a fit has no excitation.
pub fn response_fit(
    n: usize,
    airflow: bool,
    row: impl Fn(usize) -> [f64; N_CHANNELS],
) -> [f64; N_RESPONSE] {
    if airflow {
        let (plain, with) = (response_of(n, &row), response_with_airflow(n, &row));
        [plain[0], with[0], plain[2], with[2], plain[4], with[4]]
    } else {
        response_of(n, row)
    }
}

/// [`response_fit`] without the airflow angles.
pub fn response_of(n: usize, row: impl Fn(usize) -> [f64; N_CHANNELS]) -> [f64; N_RESPONSE] {
    let mut out = [0.0; N_RESPONSE];
    if n < 4 {
        return out;
    }
    // Per axis, sums over j = 1..n-1 of x1 = command(j-1), x2 = rate(j),
    // y = (rate(j+1) - rate(j-1))/2: [s1, s2, sy, s11, s12, s22, s1y, s2y]. One pass over the
    // rows, each read once, carried as (prev, here).
    let mut sums = [[0.0f64; 8]; 3];
    let (mut prev, mut here) = (row(0), row(1));
    for j in 1..n - 1 {
        let next = row(j + 1);
        for (sm, &(cmd, rate)) in sums.iter_mut().zip(&RESPONSE_AXES) {
            let (c, w) = (cmd.index(), rate.index());
            let (x1, x2, y) = (prev[c], here[w], 0.5 * (next[w] - prev[w]));
            sm[0] += x1;
            sm[1] += x2;
            sm[2] += y;
            sm[3] += x1 * x1;
            sm[4] += x1 * x2;
            sm[5] += x2 * x2;
            sm[6] += x1 * y;
            sm[7] += x2 * y;
        }
        (prev, here) = (here, next);
    }
    let m = (n - 2) as f64;
    for (k, [s1, s2, sy, s11, s12, s22, s1y, s2y]) in sums.into_iter().enumerate() {
        let (c11, c12, c22) = (s11 - s1 * s1 / m, s12 - s1 * s2 / m, s22 - s2 * s2 / m);
        let (c1y, c2y) = (s1y - s1 * sy / m, s2y - s2 * sy / m);
        let det = c11 * c22 - c12 * c12;
        // A command or a rate that did not move (a trimmed still-air cruise): no fit.
        if det > 1e-9 * (c11 * c22).max(1e-30) && c11 > 1e-12 && c22 > 1e-12 {
            out[2 * k] = (c1y * c22 - c2y * c12) / det;
            out[2 * k + 1] = (c2y * c11 - c1y * c12) / det;
        }
    }
    out
}

/// The determinant of a 3 x 3 matrix.
fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// The least-squares `a` and `b` of each axis's fit with its airflow angle: three regressors
/// and a constant per axis, solved from the centred normal equations by Cramer's rule (a 3 x 3
/// system per axis, no allocation).
fn response_with_airflow(n: usize, row: impl Fn(usize) -> [f64; N_CHANNELS]) -> [f64; N_RESPONSE] {
    let mut out = [0.0; N_RESPONSE];
    if n < 5 {
        return out;
    }
    // Per axis, sums over j = 1..n-1 of x = (command(j-1), rate(j), angle(j)) and
    // y = (rate(j+1) - rate(j-1))/2: sx, sy, sxx, sxy.
    let mut sx = [[0.0f64; 3]; 3];
    let mut sy = [0.0f64; 3];
    let mut sxx = [[[0.0f64; 3]; 3]; 3];
    let mut sxy = [[0.0f64; 3]; 3];
    let (mut prev, mut here) = (row(0), row(1));
    for j in 1..n - 1 {
        let next = row(j + 1);
        for (k, (&(cmd, rate), angle)) in RESPONSE_AXES.iter().zip(RESPONSE_AIRFLOW).enumerate() {
            let (w, x) = (
                rate.index(),
                [prev[cmd.index()], here[rate.index()], here[angle.index()]],
            );
            let y = 0.5 * (next[w] - prev[w]);
            for a in 0..3 {
                sx[k][a] += x[a];
                sxy[k][a] += x[a] * y;
                for b in 0..3 {
                    sxx[k][a][b] += x[a] * x[b];
                }
            }
            sy[k] += y;
        }
        (prev, here) = (here, next);
    }
    let m = (n - 2) as f64;
    for k in 0..3 {
        let mut c = [[0.0f64; 3]; 3];
        let mut v = [0.0f64; 3];
        for a in 0..3 {
            v[a] = sxy[k][a] - sx[k][a] * sy[k] / m;
            for b in 0..3 {
                c[a][b] = sxx[k][a][b] - sx[k][a] * sx[k][b] / m;
            }
        }
        let det = det3(&c);
        let diag = c[0][0] * c[1][1] * c[2][2];
        // A regressor that did not move, or two that moved together: no fit.
        if !(det > 1e-9 * diag.max(1e-30) && (0..3).all(|a| c[a][a] > 1e-12)) {
            continue;
        }
        for (slot, col) in [(2 * k, 0), (2 * k + 1, 1)] {
            let mut mc = c;
            for a in 0..3 {
                mc[a][col] = v[a];
            }
            out[slot] = det3(&mc) / det;
        }
    }
    out
}

/// What the recent block's changes are measured from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum RecentReference {
    /// The block's first sample.
    #[default]
    First,
    /// The mean of the window's samples before the block.
    Mean,
}

impl RecentReference {
    /// Name in reports and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            RecentReference::First => "first",
            RecentReference::Mean => "mean",
        }
    }
}

impl std::str::FromStr for RecentReference {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "first" => Ok(RecentReference::First),
            "mean" => Ok(RecentReference::Mean),
            _ => Err(format!(
                "unknown recent reference `{s}` (expected first or mean)"
            )),
        }
    }
}

/// Everything needed to turn a window into features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    /// The transform.
    pub kind: FeatureKind,
    /// Samples per window.
    pub window_samples: usize,
    /// Per-channel divisor applied after the transform (1.0 for the paper's kind, and for
    /// channels the model does not read).
    pub scales: [f32; N_CHANNELS],
    /// Samples in the recent-change block (0: no block).
    pub recent_samples: usize,
    /// Weight of the recent-change block.
    pub recent_weight: f32,
    /// Per-channel divisor of the recent changes.
    pub recent_scales: [f32; N_CHANNELS],
    /// The window block keeps every this many samples, counted back from the newest (1: all,
    /// as the paper). The recent block always keeps every sample.
    pub long_stride: usize,
    /// The channels read.
    pub channels: ChannelSet,
    /// What the recent block's changes are measured from.
    pub recent_reference: RecentReference,
    /// Weight of the response block (0: none; a model that reads the commands only).
    pub response_weight: f32,
    /// Divisors of the response block's values.
    pub response_scales: [f32; N_RESPONSE],
    /// Samples the response block is fitted over, counted back from the newest (0: the recent
    /// block's); see [`FeatureSpec::response_span`].
    pub response_samples: usize,
    /// The response fit also takes each axis's airflow angle ([`RESPONSE_AIRFLOW`]), so that a
    /// gust's own moment is not read as the surface's effectiveness.
    pub response_airflow: bool,
    /// Rows of the short-change block (0: none): row `j` (1 to `short_rows`) holds the newest
    /// sample's change since the sample `j * short_step` before it (see the module docs).
    pub short_rows: usize,
    /// Samples between the short block's lags.
    pub short_step: usize,
    /// Weight of the short-change block.
    pub short_weight: f32,
    /// Per-channel divisor of the short changes.
    pub short_scales: [f32; N_CHANNELS],
}

impl FeatureSpec {
    /// A spec with unit scales.
    pub fn unscaled(kind: FeatureKind, window_samples: usize) -> FeatureSpec {
        FeatureSpec {
            kind,
            window_samples,
            scales: [1.0; N_CHANNELS],
            recent_samples: 0,
            recent_weight: 1.0,
            recent_scales: [1.0; N_CHANNELS],
            long_stride: 1,
            channels: ChannelSet::Kinematic,
            recent_reference: RecentReference::First,
            response_weight: 0.0,
            response_scales: [1.0; N_RESPONSE],
            response_samples: 0,
            response_airflow: false,
            short_rows: 0,
            short_step: 1,
            short_weight: 1.0,
            short_scales: [1.0; N_CHANNELS],
        }
    }

    /// Samples the response block is fitted over: `response_samples`, or the recent block's
    /// when that is 0. A longer fit sees more of the gusts' excitation (the surfaces'
    /// effectiveness needs one to four seconds of it, `survey --responses`) without lengthening
    /// the recent block.
    pub fn response_span(&self) -> usize {
        if self.response_samples == 0 {
            self.recent_samples
        } else {
            self.response_samples
        }
    }

    /// Values in the response block (0 without one).
    pub fn n_response(&self) -> usize {
        if self.response_weight > 0.0 {
            N_RESPONSE
        } else {
            0
        }
    }

    /// Samples kept in the window block.
    pub fn long_samples(&self) -> usize {
        (self.window_samples.saturating_sub(1)) / self.long_stride.max(1) + 1
    }

    /// Channels per sample in the feature vector.
    pub fn n_channels(&self) -> usize {
        self.channels.count()
    }

    /// Length of the feature vector.
    pub fn n_features(&self) -> usize {
        (self.long_samples() + self.recent_samples + self.short_rows) * self.n_channels()
            + self.n_response()
    }

    /// Features that reach the forest beside the principal component scores: the short
    /// block's, the vector's last (0 without one).
    pub fn n_direct(&self) -> usize {
        self.short_rows * self.n_channels()
    }

    /// Samples the short block looks back over (0 without one).
    pub fn short_span(&self) -> usize {
        self.short_rows * self.short_step
    }

    /// Check the spec is usable: at least two samples, finite positive scales.
    ///
    /// # Errors
    /// A message naming the problem.
    pub fn validate(&self) -> Result<(), String> {
        if self.window_samples < 2 {
            return Err(format!(
                "window of {} samples; at least 2 needed",
                self.window_samples
            ));
        }
        for (c, s) in self.channels.channels().iter().zip(self.scales) {
            if !(s.is_finite() && s > 0.0) {
                return Err(format!(
                    "feature scale of {} is {s}; must be finite and positive",
                    c.name()
                ));
            }
        }
        if self.long_stride == 0 || self.long_stride > self.window_samples {
            return Err(format!(
                "window stride {} must be in 1..={}",
                self.long_stride, self.window_samples
            ));
        }
        if self.recent_samples == 1 || self.recent_samples > self.window_samples {
            return Err(format!(
                "recent block of {} samples; must be 0 or 2..={}",
                self.recent_samples, self.window_samples
            ));
        }
        if self.recent_reference == RecentReference::Mean
            && self.recent_samples >= self.window_samples
        {
            return Err(format!(
                "a recent block of {} samples measured from the mean before it needs a longer window than {}",
                self.recent_samples, self.window_samples
            ));
        }
        if !(self.response_weight.is_finite() && self.response_weight >= 0.0) {
            return Err(format!(
                "response weight {} must be finite and 0 or more",
                self.response_weight
            ));
        }
        if self.response_weight > 0.0 {
            if !self.channels.commands() || self.recent_samples < 4 {
                return Err(
                    "a response block needs the commands and a recent block of 4 samples or more"
                        .into(),
                );
            }
            if !(4..=self.window_samples).contains(&self.response_span()) {
                return Err(format!(
                    "a response fit over {} samples must take 4 to the window's {}",
                    self.response_span(),
                    self.window_samples
                ));
            }
            if self.response_airflow && self.response_span() < 5 {
                return Err(format!(
                    "a response fit with the airflow angles needs 5 samples or more, not {}",
                    self.response_span()
                ));
            }
            if let Some(s) = self
                .response_scales
                .iter()
                .find(|s| !(s.is_finite() && **s > 0.0))
            {
                return Err(format!("response scale {s} must be finite and positive"));
            }
        }
        if self.response_airflow && self.response_weight == 0.0 {
            return Err("the response fit's airflow angles need a response block".into());
        }
        self.block_problem("recent", self.recent_weight, &self.recent_scales)?;
        if self.short_rows != 0 {
            if self.short_step == 0 || self.short_span() >= self.recent_samples {
                return Err(format!(
                    "a short block of {} lags {} samples apart needs a recent block longer than {} samples (it has {})",
                    self.short_rows,
                    self.short_step,
                    self.short_span(),
                    self.recent_samples
                ));
            }
            self.block_problem("short", self.short_weight, &self.short_scales)?;
        }
        Ok(())
    }

    /// A change block's weight and the scales of the channels read must be finite and positive.
    fn block_problem(
        &self,
        block: &str,
        weight: f32,
        scales: &[f32; N_CHANNELS],
    ) -> Result<(), String> {
        if !(weight.is_finite() && weight > 0.0) {
            return Err(format!(
                "{block} weight {weight} must be finite and positive"
            ));
        }
        for (c, s) in self.channels.channels().iter().zip(scales) {
            if !(s.is_finite() && *s > 0.0) {
                return Err(format!(
                    "{block} scale of {} is {s}; must be finite and positive",
                    c.name()
                ));
            }
        }
        Ok(())
    }
}

/// The recent block's compression: `asinh`, computed with a fast, portable logarithm
/// (`ln` of the mantissa by its atanh series to the 7th power, absolute error below 2e-5), the
/// same bits in training and on board and several times cheaper than the library `asinh`.
#[inline(always)]
pub fn compress(x: f32) -> f32 {
    let a = x.abs();
    // asinh(a) = ln(a + sqrt(a^2 + 1)), argument >= 1.
    let y = a + (a * a + 1.0).sqrt();
    let bits = y.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let ln_m = 2.0 * t * (1.0 + t2 * (1.0 / 3.0 + t2 * (0.2 + t2 * (1.0 / 7.0))));
    let ln_y = e as f32 * std::f32::consts::LN_2 + ln_m;
    ln_y.copysign(x)
}

fn wrap180(d: f64) -> f64 {
    // Consecutive samples rarely differ by more than half a turn: keep those exact and cheap.
    if d > -180.0 && d <= 180.0 {
        return d;
    }
    let w = (d + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 { 180.0 } else { w }
}

/// Which samples a walk from the newest back to the oldest keeps: every `stride`-th counted
/// back from the newest (the window block, row `j`) and the last `recent`. Counting down instead
/// of taking `i % stride` keeps integer division off the per-sample path.
struct Keep {
    stride: usize,
    /// First index of the recent block (`n - recent`; `n` when there is none).
    recent_from: usize,
    /// Samples until the next window-block sample (0: this one).
    countdown: usize,
    /// Window-block row of the last kept sample (rows are counted down from the last).
    row: usize,
    /// Pass on every sample (with its window-block row, if it has one).
    every: bool,
}

impl Keep {
    fn new(n: usize, stride: usize, recent: usize) -> Keep {
        let stride = stride.max(1);
        Keep {
            stride,
            recent_from: n.saturating_sub(recent),
            countdown: 0,
            row: n.saturating_sub(1) / stride + 1,
            every: false,
        }
    }

    /// As [`Keep::new`], passing on every sample.
    fn every(n: usize, stride: usize, recent: usize) -> Keep {
        Keep {
            every: true,
            ..Keep::new(n, stride, recent)
        }
    }

    /// For sample `i` (called for every `i`, newest first): `None` to skip it, or
    /// `Some(row)` with its window-block row if it has one.
    #[inline(always)]
    fn at(&mut self, i: usize) -> Option<Option<usize>> {
        let long = if self.countdown == 0 {
            self.countdown = self.stride - 1;
            self.row -= 1;
            Some(self.row)
        } else {
            self.countdown -= 1;
            None
        };
        (self.every || long.is_some() || i >= self.recent_from).then_some(long)
    }
}

/// The transformed (unscaled) value of every channel of `window[i]`, for every `i` that `keep`
/// keeps, passed to `emit(i, window_block_row, channel_values)` (newest first). Allocation-free.
#[inline(always)]
fn transformed(
    kind: FeatureKind,
    window: &[Sample],
    mut keep: Keep,
    mut emit: impl FnMut(usize, Option<usize>, &[f64; N_CHANNELS]),
) {
    let Some(last) = window.last() else { return };
    match kind {
        FeatureKind::Paper => {
            for (i, s) in window.iter().enumerate().rev() {
                if let Some(row) = keep.at(i) {
                    emit(i, row, s);
                }
            }
        }
        FeatureKind::Invariant | FeatureKind::Flight => {
            let (lon, lat, alt) = (
                Channel::Longitude.index(),
                Channel::Latitude.index(),
                Channel::Altitude.index(),
            );
            let (roll, yaw) = (Channel::Roll.index(), Channel::Yaw.index());
            let (sh, ch) = last[yaw].to_radians().sin_cos();
            let offset = LocalFrame::at(last);
            // Walk from the newest sample back, carrying the unwrapped roll and yaw.
            let mut roll_u = last[roll];
            let mut yaw_u = 0.0;
            let n = window.len();
            for i in (0..n).rev() {
                let s = &window[i];
                if i + 1 < n {
                    let newer = &window[i + 1];
                    roll_u -= wrap180(newer[roll] - s[roll]);
                    yaw_u -= wrap180(newer[yaw] - s[yaw]);
                }
                let Some(row) = keep.at(i) else { continue };
                let [north, east, up] = offset.of(s);
                let mut v = *s;
                v[lon] = north * ch + east * sh; // forward of the last sample
                v[lat] = -north * sh + east * ch; // right of the last sample
                v[alt] = up;
                v[roll] = roll_u;
                v[yaw] = yaw_u;
                emit(i, row, &v);
            }
        }
    }
}

/// Write the features of `window` into `out`.
///
/// # Panics
/// If `window.len() != spec.window_samples` or `out.len() != spec.n_features()`; callers own
/// both buffers and size them from the spec once.
pub fn extract(spec: &FeatureSpec, window: &[Sample], out: &mut [f32]) {
    assert_eq!(window.len(), spec.window_samples, "window length");
    assert_eq!(out.len(), spec.n_features(), "feature buffer length");
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: `extract_avx2` only needs AVX2, which the CPU has (checked just above).
        #[allow(unsafe_code)]
        unsafe {
            extract_avx2(spec, window, out)
        };
        return;
    }
    extract_portable(spec, window, out);
}

/// [`extract`] compiled for AVX2 (8 lanes for the recent block's compression instead of SSE2's
/// 4). Operation for operation the portable code (no fused multiply-add), so the features are
/// the same bits on every x86-64 CPU (test `avx2_and_portable_features_are_the_same_bits`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn extract_avx2(spec: &FeatureSpec, window: &[Sample], out: &mut [f32]) {
    extract_portable(spec, window, out);
}

/// [`extract`] for the target the crate was compiled for; lengths checked by the caller.
#[inline(always)]
fn extract_portable(spec: &FeatureSpec, window: &[Sample], out: &mut [f32]) {
    let inv = spec.scales.map(|s| 1.0 / s as f64);
    let w = spec.window_samples;
    let r = spec.recent_samples;
    let nc = spec.n_channels();
    let (long, recent) = out.split_at_mut(spec.long_samples() * nc);
    let (recent, rest) = recent.split_at_mut(r * nc);
    let (response, short) = rest.split_at_mut(spec.n_response());
    let mean_reference = spec.recent_reference == RecentReference::Mean && r > 0;
    let keep = if mean_reference {
        Keep::every(w, spec.long_stride, r)
    } else {
        Keep::new(w, spec.long_stride, r)
    };
    // The sum of the samples before the recent block (its mean is the reference).
    let mut before = [0.0f64; N_CHANNELS];
    transformed(spec.kind, window, keep, |i, row, v| {
        if mean_reference && i + r < w {
            for (b, x) in before[..nc].iter_mut().zip(v) {
                *b += x;
            }
        }
        if let Some(j) = row {
            let row = &mut long[j * nc..(j + 1) * nc];
            for (c, o) in row.iter_mut().enumerate() {
                *o = (v[c] * inv[c]) as f32;
            }
        }
        if i + r >= w && r > 0 {
            // Unscaled for now; made into changes below.
            let row = &mut recent[(i + r - w) * nc..(i + r - w + 1) * nc];
            for (c, o) in row.iter_mut().enumerate() {
                *o = v[c] as f32;
            }
        }
    });
    if spec.kind == FeatureKind::Flight {
        // One flat pass, so the compression runs in SIMD lanes.
        for v in long.iter_mut() {
            *v = compress(*v);
        }
    }
    if r == 0 {
        return;
    }
    if !response.is_empty() {
        // From the window's last samples, rounded to f32 as the recent block holds them (its
        // rates and commands are the samples' own, untransformed).
        let q = spec.response_span();
        let from = w - q;
        let values = response_fit(q, spec.response_airflow, |j| {
            let mut v = [0.0f64; N_CHANNELS];
            for (x, y) in v[..nc].iter_mut().zip(&window[from + j][..nc]) {
                *x = f64::from(*y as f32);
            }
            v
        });
        for ((o, v), s) in response.iter_mut().zip(values).zip(spec.response_scales) {
            *o = compress((v / f64::from(s)) as f32) * spec.response_weight;
        }
    }
    if spec.short_rows > 0 {
        // The newest sample's change since each lag, from the recent block's rows (still
        // unscaled).
        let newest = &recent[(r - 1) * nc..];
        let mut inv_s = [0.0f32; N_CHANNELS];
        for (g, s) in inv_s.iter_mut().zip(&spec.short_scales) {
            *g = 1.0 / s;
        }
        for (j, row) in short.chunks_exact_mut(nc).enumerate() {
            let then = &recent[(r - 1 - (j + 1) * spec.short_step) * nc..][..nc];
            for (c, v) in row.iter_mut().enumerate() {
                *v = (newest[c] - then[c]) * inv_s[c];
            }
        }
        let weight = spec.short_weight;
        for v in short.iter_mut() {
            *v = compress(*v) * weight;
        }
    }
    // Changes since the first recent sample, newest first so that the first row is read
    // before it is overwritten.
    let mut inv_r = [0.0f32; N_CHANNELS];
    for (g, s) in inv_r.iter_mut().zip(&spec.recent_scales) {
        *g = 1.0 / s;
    }
    let mut first = [0.0f32; N_CHANNELS];
    if mean_reference {
        let n = (w - r) as f64;
        for (f, b) in first[..nc].iter_mut().zip(&before) {
            *f = (b / n) as f32;
        }
    } else {
        first[..nc].copy_from_slice(&recent[..nc]);
    }
    for row in recent.chunks_exact_mut(nc) {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (*v - first[c]) * inv_r[c];
        }
    }
    // One flat pass, so the compression runs in SIMD lanes.
    let weight = spec.recent_weight;
    for v in recent.iter_mut() {
        *v = compress(*v) * weight;
    }
}

/// The transformed (unscaled) values of a window, oldest first (allocates; for training).
pub fn transformed_window(kind: FeatureKind, window: &[Sample]) -> Vec<[f64; N_CHANNELS]> {
    let mut out = vec![[0.0; N_CHANNELS]; window.len()];
    transformed(kind, window, Keep::new(window.len(), 1, 0), |i, _, v| {
        out[i] = *v
    });
    out
}

/// Running per-channel mean and variance of transformed (unscaled) windows, to set
/// [`FeatureSpec::scales`] from the training windows.
#[derive(Debug, Clone, Default)]
pub struct ScaleFit {
    n: f64,
    sum: [f64; N_CHANNELS],
    sum_sq: [f64; N_CHANNELS],
}

impl ScaleFit {
    /// Add every sample of one window.
    pub fn add(&mut self, kind: FeatureKind, window: &[Sample]) {
        transformed(kind, window, Keep::new(window.len(), 1, 0), |_, _, v| {
            self.add_values(v)
        });
    }

    /// Add one vector of channel values.
    pub fn add_values(&mut self, v: &[f64; N_CHANNELS]) {
        self.n += 1.0;
        for (c, x) in v.iter().enumerate() {
            self.sum[c] += x;
            self.sum_sq[c] += x * x;
        }
    }

    /// Add the recent-block changes of one window: each of its last `recent` samples minus the
    /// reference (the first of them, or the mean of the samples before them), as [`extract`]
    /// measures them.
    pub fn add_recent(
        &mut self,
        kind: FeatureKind,
        window: &[Sample],
        recent: usize,
        reference: RecentReference,
    ) {
        if recent < 2 || recent > window.len() {
            return;
        }
        let (t, first) = match reference {
            RecentReference::Mean if recent < window.len() => {
                let all = transformed_window(kind, window);
                let (old, t) = all.split_at(window.len() - recent);
                let mut sum = [0.0; N_CHANNELS];
                for v in old {
                    for (s, x) in sum.iter_mut().zip(v) {
                        *s += x;
                    }
                }
                (
                    t.to_vec(),
                    sum.map(|s| (s / old.len() as f64) as f32 as f64),
                )
            }
            _ => {
                let t = transformed_window(kind, &window[window.len() - recent..]);
                let first = t[0];
                (t, first)
            }
        };
        for v in &t {
            let mut d = [0.0; N_CHANNELS];
            for c in 0..N_CHANNELS {
                d[c] = v[c] - first[c];
            }
            self.add_values(&d);
        }
    }

    /// Add the short-block changes of one window: the newest sample's change since the sample
    /// `j * step` before it, for `j` from 1 to `rows`, as [`extract`] measures them (each lag
    /// one vector).
    pub fn add_short(&mut self, kind: FeatureKind, window: &[Sample], rows: usize, step: usize) {
        let span = rows * step;
        if rows == 0 || step == 0 || span >= window.len() {
            return;
        }
        let t = transformed_window(kind, &window[window.len() - span - 1..]);
        let newest = t[span].map(|x| x as f32);
        for j in 1..=rows {
            let then = t[span - j * step].map(|x| x as f32);
            let mut d = [0.0; N_CHANNELS];
            for c in 0..N_CHANNELS {
                d[c] = f64::from(newest[c] - then[c]);
            }
            self.add_values(&d);
        }
    }

    /// The response block's values of one window's last `recent` samples, as [`extract`] computes
    /// them (for fitting their scales: pass them to a [`ScaleFit`] of their own with
    /// [`ScaleFit::add_response`]).
    pub fn add_response(
        &mut self,
        kind: FeatureKind,
        window: &[Sample],
        recent: usize,
        airflow: bool,
    ) {
        if recent < 4 || recent > window.len() {
            return;
        }
        let t = transformed_window(kind, &window[window.len() - recent..]);
        // As extract sees them: f32 rows.
        let v = response_fit(recent, airflow, |j| t[j].map(|x| f64::from(x as f32)));
        let mut padded = [0.0; N_CHANNELS];
        padded[..N_RESPONSE].copy_from_slice(&v);
        self.add_values(&padded);
    }

    /// Standard deviation of each channel (1.0 for a channel that never varies).
    pub fn scales(&self) -> [f32; N_CHANNELS] {
        let mut out = [1.0f32; N_CHANNELS];
        if self.n < 2.0 {
            return out;
        }
        for (c, o) in out.iter_mut().enumerate() {
            let mean = self.sum[c] / self.n;
            let var = (self.sum_sq[c] / self.n - mean * mean).max(0.0);
            let sd = var.sqrt();
            if sd.is_finite() && sd > 1e-9 {
                *o = sd as f32;
            }
        }
        out
    }
}

#[cfg(all(test, feature = "sim"))]
mod tests {
    use super::*;
    use crate::sim::{self, DamageCase, DesignPoint, FlightSpec, Origin};

    fn window_of(origin: Origin) -> Vec<Sample> {
        // Still air: a steady wind blows from a fixed true direction, so turning the initial
        // heading would change the flight itself.
        let mut d = DesignPoint::from_seed(3);
        d.wind_speed_kt = 0.0;
        let mut spec = FlightSpec::paper(d, DamageCase::Wing);
        spec.origin = origin;
        let f = sim::simulate(&spec).unwrap().flight;
        f.samples[600..1601].to_vec()
    }

    #[test]
    fn invariant_features_do_not_depend_on_where_or_which_way_the_aircraft_flies() {
        let spec = FeatureSpec::unscaled(FeatureKind::Invariant, 1001);
        let a = window_of(Origin::default());
        let b = window_of(Origin {
            latitude_deg: -33.9,
            longitude_deg: 151.2,
            heading_deg: 200.0,
        });
        let mut fa = vec![0.0; spec.n_features()];
        let mut fb = vec![0.0; spec.n_features()];
        extract(&spec, &a, &mut fa);
        extract(&spec, &b, &mut fb);
        let worst = fa
            .iter()
            .zip(&fb)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        // Metres and degrees: well under a centimetre or a thousandth of a degree.
        assert!(worst < 2e-3, "largest difference {worst}");
        // The paper's raw features do depend on it.
        let paper = FeatureSpec::unscaled(FeatureKind::Paper, 1001);
        extract(&paper, &a, &mut fa);
        extract(&paper, &b, &mut fb);
        let worst = fa
            .iter()
            .zip(&fb)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(worst > 10.0);
    }

    #[test]
    fn roll_and_yaw_are_unwrapped_through_the_wrap_points() {
        let mut w = vec![[0.0; N_CHANNELS]; 5];
        for (i, s) in w.iter_mut().enumerate() {
            s[Channel::Roll.index()] = wrap180(150.0 + 20.0 * i as f64);
            s[Channel::Yaw.index()] = (350.0 + 5.0 * i as f64).rem_euclid(360.0);
            s[Channel::Latitude.index()] = 37.0;
        }
        let spec = FeatureSpec::unscaled(FeatureKind::Invariant, 5);
        let mut f = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut f);
        let roll: Vec<f32> = (0..5)
            .map(|i| f[i * N_KINEMATIC + Channel::Roll.index()])
            .collect();
        let yaw: Vec<f32> = (0..5)
            .map(|i| f[i * N_KINEMATIC + Channel::Yaw.index()])
            .collect();
        // Last roll is 230 -> -130 deg; the unwrapped series ends there and is continuous.
        assert_eq!(
            roll,
            [-270.0f32, -250.0, -230.0, -210.0, -190.0]
                .iter()
                .map(|v| v + 60.0)
                .collect::<Vec<f32>>()
        );
        assert_eq!(yaw, vec![-20.0, -15.0, -10.0, -5.0, 0.0]);
    }

    #[test]
    fn the_recent_block_holds_the_weighted_changes_of_the_last_samples() {
        let w = window_of(Origin::default());
        let mut spec = FeatureSpec::unscaled(FeatureKind::Invariant, w.len());
        spec.recent_samples = 21;
        spec.recent_weight = 2.0;
        spec.recent_scales = [0.5; N_CHANNELS];
        assert!(spec.validate().is_ok());
        let mut f = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut f);
        let t = transformed_window(FeatureKind::Invariant, &w);
        let base = spec.long_samples() * N_KINEMATIC;
        for j in 0..21 {
            for c in 0..N_KINEMATIC {
                let x = (t[w.len() - 21 + j][c] - t[w.len() - 21][c]) / 0.5;
                let want = x.asinh() * 2.0;
                let got = f[base + j * N_KINEMATIC + c] as f64;
                assert!(
                    (got - want).abs() <= 1e-3 * want.abs().max(1.0),
                    "j {j} c {c}: {got} vs {want}"
                );
            }
        }
        spec.recent_samples = 1;
        assert!(spec.validate().is_err());
    }

    /// The AVX2 build of `extract` gives the portable build's bits, for both kinds, with and
    /// without the stride and the recent block, so features do not depend on the CPU.
    #[test]
    fn avx2_and_portable_features_are_the_same_bits() {
        let w = window_of(Origin::default());
        for kind in [
            FeatureKind::Paper,
            FeatureKind::Invariant,
            FeatureKind::Flight,
        ] {
            for (stride, recent, channels) in [
                (1, 0, ChannelSet::Kinematic),
                (4, 101, ChannelSet::Kinematic),
                (3, 21, ChannelSet::Kinematic),
                (1, 0, ChannelSet::WithCommands),
                (3, 21, ChannelSet::WithCommands),
                (5, 26, ChannelSet::WithCommands),
            ] {
                let mut spec = FeatureSpec::unscaled(kind, w.len());
                spec.channels = channels;
                if recent == 26 {
                    spec.recent_reference = RecentReference::Mean;
                    spec.response_weight = 2.5;
                    spec.response_scales = [0.01, 0.1, 1.0, 10.0, 0.2, 3.0];
                }
                spec.long_stride = stride;
                spec.recent_samples = recent;
                spec.recent_weight = 1.7;
                for c in 0..N_CHANNELS {
                    spec.scales[c] = 0.3 + c as f32;
                    spec.recent_scales[c] = 0.01 * (1 + c) as f32;
                }
                assert!(spec.validate().is_ok());
                let mut fast = vec![0.0; spec.n_features()];
                let mut portable = vec![1.0; spec.n_features()];
                extract(&spec, &w, &mut fast);
                extract_portable(&spec, &w, &mut portable);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&fast),
                    bits(&portable),
                    "{kind:?} {stride} {recent} {channels:?}"
                );
            }
        }
    }

    #[test]
    fn the_flight_kind_is_the_invariant_one_with_its_window_block_compressed() {
        let w = window_of(Origin::default());
        let mut spec = FeatureSpec::unscaled(FeatureKind::Invariant, w.len());
        spec.long_stride = 5;
        spec.recent_samples = 21;
        let mut inv = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut inv);
        spec.kind = FeatureKind::Flight;
        let mut fl = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut fl);
        let long = spec.long_samples() * N_KINEMATIC;
        for (a, b) in inv[..long].iter().zip(&fl[..long]) {
            assert_eq!(b.to_bits(), compress(*a).to_bits());
        }
        assert_eq!(inv[long..], fl[long..]);
        assert_eq!("flight".parse::<FeatureKind>(), Ok(FeatureKind::Flight));
        assert_eq!(FeatureKind::Flight.name(), "flight");
    }

    /// Measured from the mean before it, the recent block holds each sample's change from the
    /// mean of the window's older samples; the window block is the same as measured from the
    /// first.
    #[test]
    fn the_recent_block_can_be_measured_from_the_mean_before_it() {
        let w = window_of(Origin::default());
        let mut first = FeatureSpec::unscaled(FeatureKind::Flight, w.len());
        first.channels = ChannelSet::WithCommands;
        first.long_stride = 4;
        first.recent_samples = 26;
        first.recent_weight = 2.0;
        first.recent_scales = [0.5; N_CHANNELS];
        let mut mean = first.clone();
        mean.recent_reference = RecentReference::Mean;
        assert!(mean.validate().is_ok());
        let (mut a, mut b) = (vec![0.0; first.n_features()], vec![0.0; mean.n_features()]);
        extract(&first, &w, &mut a);
        extract(&mean, &w, &mut b);
        let long = first.long_samples() * N_CHANNELS;
        assert_eq!(a[..long], b[..long]);
        let t = transformed_window(FeatureKind::Flight, &w);
        let old = &t[..w.len() - 26];
        for c in 0..N_CHANNELS {
            let m = old.iter().map(|v| v[c]).sum::<f64>() / old.len() as f64;
            for j in 0..26 {
                let want = ((t[w.len() - 26 + j][c] - m) / 0.5).asinh() * 2.0;
                let got = b[long + j * N_CHANNELS + c] as f64;
                assert!(
                    (got - want).abs() <= 1e-3 * want.abs().max(1.0),
                    "j {j} c {c}: {got} vs {want}"
                );
            }
        }
        // The scale fit measures the changes the same way.
        let mut fit = ScaleFit::default();
        fit.add_recent(FeatureKind::Flight, &w, 26, RecentReference::Mean);
        let e = Channel::Q.index();
        let m = old.iter().map(|v| v[e]).sum::<f64>() / old.len() as f64;
        let d: Vec<f64> = t[w.len() - 26..].iter().map(|v| v[e] - m).collect();
        let mu = d.iter().sum::<f64>() / 26.0;
        let sd = (d.iter().map(|x| (x - mu) * (x - mu)).sum::<f64>() / 26.0).sqrt();
        assert!(
            sd > 1e-3 && ((fit.scales()[e] as f64) - sd).abs() < 1e-3 * sd,
            "{sd}"
        );
        // A block as long as the window has nothing before it.
        mean.recent_samples = w.len();
        assert!(mean.validate().unwrap_err().contains("longer window"));
        assert_eq!("mean".parse::<RecentReference>(), Ok(RecentReference::Mean));
    }

    /// The short block holds the newest sample's change since each lag, after the recent and
    /// response blocks, leaves everything before it as it was, and is what reaches the forest
    /// directly.
    #[test]
    fn the_short_block_holds_the_newest_changes_over_tenths_of_a_second() {
        let w = window_of(Origin::default());
        let mut base = FeatureSpec::unscaled(FeatureKind::Flight, w.len());
        base.channels = ChannelSet::WithCommands;
        base.long_stride = 4;
        base.recent_samples = 26;
        base.recent_reference = RecentReference::Mean;
        base.response_weight = 2.0;
        let mut short = base.clone();
        short.short_rows = 3;
        short.short_step = 4;
        short.short_weight = 3.0;
        short.short_scales = [0.25; N_CHANNELS];
        assert!(short.validate().is_ok());
        assert_eq!(short.n_direct(), 3 * N_CHANNELS);
        assert_eq!(base.n_direct(), 0);
        assert_eq!(short.n_features(), base.n_features() + short.n_direct());
        let (mut a, mut b) = (vec![0.0; base.n_features()], vec![0.0; short.n_features()]);
        extract(&base, &w, &mut a);
        extract(&short, &w, &mut b);
        assert_eq!(a[..], b[..a.len()]);
        let t = transformed_window(FeatureKind::Flight, &w);
        let newest = w.len() - 1;
        let mut moved = 0;
        for j in 0..3 {
            for c in 0..N_CHANNELS {
                let d = (t[newest][c] as f32 - t[newest - 4 * (j + 1)][c] as f32) as f64;
                let want = (d / 0.25).asinh() * 3.0;
                let got = b[a.len() + j * N_CHANNELS + c] as f64;
                assert!(
                    (got - want).abs() <= 1e-3 * want.abs().max(1.0),
                    "j {j} c {c}: {got} vs {want}"
                );
                moved += usize::from(got != 0.0);
            }
        }
        assert!(moved > 8, "the wing's loss moves the channels: {moved}");
        // The scale fit measures the changes the same way, each lag a vector.
        let mut fit = ScaleFit::default();
        fit.add_short(FeatureKind::Flight, &w, 3, 4);
        let e = Channel::P.index();
        let d: Vec<f64> = (1..=3)
            .map(|j| f64::from(t[newest][e] as f32 - t[newest - 4 * j][e] as f32))
            .collect();
        let mu = d.iter().sum::<f64>() / 3.0;
        let sd = (d.iter().map(|x| (x - mu) * (x - mu)).sum::<f64>() / 3.0).sqrt();
        assert!(
            sd > 1e-3 && ((fit.scales()[e] as f64) - sd).abs() < 1e-3 * sd,
            "{sd}"
        );
        // Its lags end within the recent block, and it takes a weight.
        short.short_step = 9;
        assert!(
            short
                .validate()
                .unwrap_err()
                .contains("recent block longer than 27")
        );
        short.short_step = 0;
        assert!(short.validate().is_err());
        short.short_step = 4;
        short.short_weight = 0.0;
        assert!(short.validate().unwrap_err().contains("short weight"));
    }

    /// The response block recovers a surface's effectiveness and the axis's damping from a
    /// record that obeys them exactly, reads 0 where nothing moved, and ends the features.
    #[test]
    fn the_response_block_fits_each_surfaces_effectiveness() {
        // q' = -0.8 elevator(j-1) - 0.3 q(j), per sample, with a wandering elevator command.
        let n = 51;
        let mut rows = vec![[0.0f64; N_CHANNELS]; n];
        let e = |j: usize| 3.0 * (j as f64 * 0.7).sin() + (j as f64 * 0.23).cos();
        let (q, el) = (Channel::Q.index(), Channel::ElevatorCommand.index());
        rows[0][q] = 0.4;
        rows[1][q] = 0.1;
        for (j, r) in rows.iter_mut().enumerate() {
            r[el] = e(j);
        }
        for j in 1..n - 1 {
            // Central difference: q(j+1) = q(j-1) + 2 (a e(j-1) + b q(j)).
            rows[j + 1][q] = rows[j - 1][q] + 2.0 * (-0.8 * e(j - 1) - 0.3 * rows[j][q]);
        }
        let v = response_of(n, |j| rows[j]);
        assert!(
            (v[2] + 0.8).abs() < 1e-9 && (v[3] + 0.3).abs() < 1e-9,
            "{v:?}"
        );
        // Roll and yaw did not move: no fit.
        assert_eq!([v[0], v[1], v[4], v[5]], [0.0; 4]);
        // In a window of the features, after the recent block: compressed, scaled, weighted.
        let mut w = vec![[0.0; N_CHANNELS]; 101];
        for (i, s) in w.iter_mut().enumerate() {
            s[Channel::Latitude.index()] = 37.0;
            if i >= 50 {
                s[q] = rows[i - 50][q];
                s[el] = rows[i - 50][el];
            }
        }
        let mut spec = FeatureSpec::unscaled(FeatureKind::Flight, 101);
        spec.channels = ChannelSet::WithCommands;
        spec.recent_samples = n;
        spec.response_weight = 2.0;
        spec.response_scales = [0.5; N_RESPONSE];
        assert!(spec.validate().is_ok());
        assert_eq!(spec.n_features(), (101 + n) * N_CHANNELS + N_RESPONSE);
        let mut f = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut f);
        let tail = &f[f.len() - N_RESPONSE..];
        let want = compress((-0.8f64 / 0.5) as f32) * 2.0;
        assert!((tail[2] - want).abs() < 1e-4, "{tail:?} vs {want}");
        assert_eq!(tail[0], 0.0);
        // The scale fit sees the same values.
        let mut fit = ScaleFit::default();
        fit.add_response(FeatureKind::Flight, &w, n, false);
        fit.add_response(
            FeatureKind::Flight,
            &w[..100].iter().chain(&w[..1]).copied().collect::<Vec<_>>(),
            n,
            false,
        );
        assert!(fit.scales()[2] > 0.0);
        // Its own span: the same fit from a short recent block, and a span given as the recent
        // block's own length is the same bits as none given.
        let mut own = spec.clone();
        own.recent_samples = 5;
        own.response_samples = n;
        assert!(own.validate().is_ok());
        let mut g = vec![0.0; own.n_features()];
        extract(&own, &w, &mut g);
        assert_eq!(g[g.len() - N_RESPONSE..], *tail);
        let mut same = spec.clone();
        same.response_samples = n;
        let mut h = vec![0.0; same.n_features()];
        extract(&same, &w, &mut h);
        assert_eq!(h, f);
        own.response_samples = 102;
        assert!(
            own.validate()
                .unwrap_err()
                .contains("response fit over 102")
        );
        // Only with the commands and a recent block.
        spec.channels = ChannelSet::Kinematic;
        assert!(spec.validate().unwrap_err().contains("needs the commands"));
    }

    /// With the airflow angle, the fit finds the rudder's own effectiveness when the autopilot
    /// answers each gust's sideslip with the rudder, where the fit without it reads the gust's
    /// weathercock moment as part of the rudder's.
    #[test]
    fn the_airflow_angle_keeps_a_gusts_moment_out_of_the_surfaces_effectiveness() {
        let n = 61;
        let (r, rud, beta) = (
            Channel::R.index(),
            Channel::RudderCommand.index(),
            Channel::Beta.index(),
        );
        let gust = |j: usize| 2.0 * (j as f64 * 0.31).sin() + 0.5 * (j as f64 * 1.1).cos();
        let mut rows = vec![[0.0f64; N_CHANNELS]; n];
        for (j, row) in rows.iter_mut().enumerate() {
            row[beta] = gust(j);
            // The yaw damper answers the gust, with a little of its own.
            row[rud] = 0.8 * gust(j) + 0.3 * (j as f64 * 0.9 + 0.4).sin();
        }
        rows[0][r] = 0.2;
        rows[1][r] = -0.1;
        // r' = -0.5 rudder(j-1) - 0.1 r(j) + 0.6 beta(j), per sample.
        for j in 1..n - 1 {
            let d = -0.5 * rows[j - 1][rud] - 0.1 * rows[j][r] + 0.6 * rows[j][beta];
            rows[j + 1][r] = rows[j - 1][r] + 2.0 * d;
        }
        let full = response_with_airflow(n, |j| rows[j]);
        assert!(
            (full[4] + 0.5).abs() < 1e-8 && (full[5] + 0.1).abs() < 1e-8,
            "{full:?}"
        );
        let without = response_fit(n, false, |j| rows[j]);
        assert_eq!(without, response_of(n, |j| rows[j]));
        assert!((without[4] + 0.5).abs() > 0.1, "{without:?}");
        // With the angle, the block holds each axis's effectiveness without it and with it.
        let with = response_fit(n, true, |j| rows[j]);
        assert_eq!(with[4], without[4]);
        assert_eq!(with[5], full[4]);
        // Axes whose regressors did not move: no fit.
        assert_eq!([with[0], with[1], with[2], with[3]], [0.0; 4]);
        // A window's features carry it, and the scale fit sees the same values.
        let mut w = vec![[0.0; N_CHANNELS]; 101];
        for (i, s) in w.iter_mut().enumerate() {
            s[Channel::Latitude.index()] = 37.0;
            if i >= 101 - n {
                s[..].copy_from_slice(&rows[i + n - 101]);
                s[Channel::Latitude.index()] = 37.0;
            }
        }
        let mut spec = FeatureSpec::unscaled(FeatureKind::Flight, 101);
        spec.channels = ChannelSet::WithCommands;
        spec.recent_samples = n;
        spec.response_weight = 2.0;
        spec.response_airflow = true;
        assert!(spec.validate().is_ok());
        let mut f = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut f);
        let tail = &f[f.len() - N_RESPONSE..];
        assert!((tail[5] - compress(-0.5) * 2.0).abs() < 1e-4, "{tail:?}");
        let mut fit = ScaleFit::default();
        fit.add_response(FeatureKind::Flight, &w, n, true);
        fit.add_response(FeatureKind::Flight, &w, n, false);
        assert!(fit.scales()[5] > 0.0 && fit.scales()[5] != 1.0);
        // Refused without a response block, or over fewer than 5 samples.
        let mut bare = spec.clone();
        bare.response_weight = 0.0;
        assert!(
            bare.validate()
                .unwrap_err()
                .contains("need a response block")
        );
        spec.response_samples = 4;
        assert!(spec.validate().unwrap_err().contains("5 samples or more"));
    }

    /// A model that reads the commands has them after each sample's kinematic channels, and
    /// the kinematic features are the same bits as a kinematic model's.
    #[test]
    fn a_model_with_commands_reads_them_after_the_kinematic_channels() {
        let w = window_of(Origin::default());
        assert!(w.iter().all(crate::telemetry::has_commands));
        let mut k = FeatureSpec::unscaled(FeatureKind::Flight, w.len());
        k.long_stride = 10;
        k.recent_samples = 11;
        let mut c = k.clone();
        c.channels = ChannelSet::WithCommands;
        c.scales[Channel::ElevatorCommand.index()] = 4.0;
        assert_eq!(c.n_features(), k.n_features() / N_KINEMATIC * N_CHANNELS);
        let (mut fk, mut fc) = (vec![0.0; k.n_features()], vec![0.0; c.n_features()]);
        extract(&k, &w, &mut fk);
        extract(&c, &w, &mut fc);
        for (a, b) in fk
            .chunks_exact(N_KINEMATIC)
            .zip(fc.chunks_exact(N_CHANNELS))
        {
            assert_eq!(a, &b[..N_KINEMATIC]);
        }
        // The newest sample's elevator command, scaled and compressed, ends the window block.
        let e = Channel::ElevatorCommand.index();
        let last = (c.long_samples() - 1) * N_CHANNELS + e;
        let want = compress((w[w.len() - 1][e] / 4.0) as f32);
        assert_eq!(fc[last], want);
        assert!(
            w[w.len() - 1][e].abs() > 0.1,
            "the trimmed elevator is off neutral"
        );
        // A scale of a command channel is checked only when the model reads it.
        k.scales[Channel::RudderCommand.index()] = 0.0;
        assert!(k.validate().is_ok());
        c.scales[Channel::RudderCommand.index()] = 0.0;
        assert!(c.validate().unwrap_err().contains("rudder_cmd_pct"));
    }

    #[test]
    fn the_fast_asinh_matches_the_library_one() {
        let mut worst = 0.0f32;
        for k in -200_000..=200_000 {
            let x = k as f32 * 0.05 * (1.0 + (k as f32).abs() * 1e-4);
            worst = worst.max((compress(x) - x.asinh()).abs());
        }
        assert!(worst < 2e-5, "{worst}");
        assert_eq!(compress(0.0), 0.0);
    }

    #[test]
    fn a_strided_window_keeps_every_nth_sample_ending_at_the_newest() {
        let w = window_of(Origin::default());
        let full = FeatureSpec::unscaled(FeatureKind::Invariant, w.len());
        let mut strided = full.clone();
        strided.long_stride = 4;
        assert_eq!(strided.long_samples(), 251);
        let mut a = vec![0.0; full.n_features()];
        let mut b = vec![0.0; strided.n_features()];
        extract(&full, &w, &mut a);
        extract(&strided, &w, &mut b);
        for j in 0..251 {
            let i = 4 * j;
            assert_eq!(
                b[j * N_KINEMATIC..(j + 1) * N_KINEMATIC],
                a[i * N_KINEMATIC..(i + 1) * N_KINEMATIC]
            );
        }
        strided.long_stride = 0;
        assert!(strided.validate().is_err());
    }

    #[test]
    fn scales_divide_each_channel() {
        let w = window_of(Origin::default());
        let mut fit = ScaleFit::default();
        fit.add(FeatureKind::Invariant, &w);
        let scales = fit.scales();
        assert!(scales.iter().all(|s| s.is_finite() && *s > 0.0));
        let spec = FeatureSpec {
            scales,
            ..FeatureSpec::unscaled(FeatureKind::Invariant, w.len())
        };
        assert!(spec.validate().is_ok());
        let mut f = vec![0.0; spec.n_features()];
        extract(&spec, &w, &mut f);
        // Each scaled channel now has unit standard deviation over the window.
        for c in 0..N_KINEMATIC {
            let v: Vec<f64> = (0..w.len())
                .map(|i| f[i * N_KINEMATIC + c] as f64)
                .collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt();
            assert!(
                (sd - 1.0).abs() < 1e-3 || scales[c] == 1.0,
                "channel {c}: sd {sd}"
            );
        }
        let mut bad = spec.clone();
        bad.scales[3] = 0.0;
        assert!(bad.validate().unwrap_err().contains("eas_kt"));
    }
}
