//! The flight envelope a model knows: whether a window looks like the nominal windows it was
//! trained on, by the two classical PCA monitoring statistics.
//!
//! For a window's feature vector `x`, the model's mean `m` and its kept axes (orthonormal rows
//! `A`, scores `z = A (x - m)`):
//!
//! ```text
//! SPE (Q)  = |x - m|^2 - |z|^2            what the kept components do not explain
//! T^2      = sum_k ((z_k - mu_k) / sd_k)^2 how far inside the components, in nominal spreads
//! ```
//!
//! `mu_k` and `sd_k` are the mean and spread of component `k`'s scores over the nominal training
//! windows (the PCA mean `m` is that of every window, damaged ones included), and each statistic
//! has a limit fitted on the validation flights (`train`). A window beyond either limit, or
//! whose statistics are not numbers (features that overflowed), is outside the envelope; the
//! scorer reports OUT_OF_ENVELOPE after [`Envelope::ticks`] such windows in a row, and
//! MONITORING again after as many inside. Both are computed from the buffers the tick already
//! holds, in `f64`, and allocate nothing.
//!
//! A model may also carry a [`WeightCheck`]: the gross weight the flight implies, from the
//! balance of lift and load in quasi-steady flight, averaged over seconds and held to the
//! range the model was trained on. The windows' features are changes and compressed
//! deviations, in which a heavier trim shows little, so an aircraft heavier than any the model
//! has seen passes SPE and T^2 while the forest reads its slower answers to the commands as
//! damage; its weight is what tells it.

use serde::{Deserialize, Serialize};

use crate::telemetry::{Channel, Sample};

/// Sea-level air density, slug/ft^3 (the dynamic pressure of an equivalent airspeed; the
/// simulator's `sim::atmosphere::RHO_SL`, which this layer does not import).
const RHO0_SLUG_FT3: f64 = 0.002_376_9;
/// Feet per second in a knot.
const FT_S_PER_KT: f64 = 1.687_81;

/// The implied-weight test: in quasi-steady flight lift balances the load, `W n = q S C_L`, so
/// a window's mean dynamic pressure `q`, load factor `n = cos(gamma) / cos(roll)` and the
/// trim that sets `C_L` give its weight:
///
/// ```text
/// W = q (c0 + c1 alpha + c2 elevator + c3 throttle) / n        (lb)
/// ```
///
/// `S C_L` is fitted by least squares on nominal flights of known weight (`train::weight`):
/// the elevator's trim tracks the lift coefficient as much as the angle of attack does, and
/// less noisily when the air data is derived. The window estimates are averaged with a time
/// constant of [`WeightCheck::time_constant_s`], and once that long has been averaged a value
/// outside `min_lb..=max_lb` (the range the nominal flights' averages reached) puts the window
/// outside the envelope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightCheck {
    /// `c0` (ft^2), `c1` (ft^2 / deg), `c2` and `c3` (ft^2 / %).
    pub coef: [f64; 4],
    /// Time constant of the running average, s.
    pub time_constant_s: f64,
    /// Lowest running average inside the envelope, lb.
    pub min_lb: f64,
    /// Highest running average inside the envelope, lb.
    pub max_lb: f64,
}

/// Largest size of a weight check's coefficient or range bound accepted in a model file.
const MAX_COEF: f64 = 1e6;
/// Bank beyond which a window's load factor is not estimated (its cosine below this).
const MIN_COS_ROLL: f64 = 0.3;
/// Flight-path angle beyond which a window's load factor is not estimated (its cosine below
/// this): towards the vertical `cos(gamma) / cos(roll)` goes to 0 and the weight it divides
/// grows without bound, and a zoom or a dive is not the quasi-steady flight the balance holds in.
const MIN_COS_GAMMA: f64 = 0.3;
/// Equivalent airspeed below which a window's dynamic pressure is not used, kt.
const MIN_EAS_KT: f64 = 20.0;

/// A window's means, as the weight check reads them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowTrim {
    /// Mean dynamic pressure of the equivalent airspeed, lb/ft^2.
    pub q_psf: f64,
    /// Mean load factor `cos(gamma) / cos(roll)`.
    pub load_factor: f64,
    /// Mean angle of attack, deg.
    pub alpha_deg: f64,
    /// Mean elevator command, %.
    pub elevator_pct: f64,
    /// Mean throttle command, %.
    pub throttle_pct: f64,
}

/// One sample's terms of a [`WindowTrim`]: equivalent airspeed (kt), dynamic pressure
/// (lb/ft^2), load factor (NaN when banked, or climbing or diving, beyond 72 deg), angle of
/// attack (deg),
/// elevator and throttle commands (%). The scorer computes them once per sample as it arrives,
/// and sums a window's at each tick.
pub type SampleTrim = [f64; 6];

/// The terms of sample `s`.
pub fn sample_trim(s: &Sample) -> SampleTrim {
    let eas = s[Channel::Eas.index()];
    let v = eas * FT_S_PER_KT;
    let cr = s[Channel::Roll.index()].to_radians().cos();
    let cg = s[Channel::Gamma.index()].to_radians().cos();
    // (`!(x >= min)`: not a number fails too.)
    let n = if !(cr >= MIN_COS_ROLL && cg >= MIN_COS_GAMMA) {
        f64::NAN
    } else {
        cg / cr
    };
    [
        eas,
        0.5 * RHO0_SLUG_FT3 * v * v,
        n,
        s[Channel::Alpha.index()],
        s[Channel::ElevatorCommand.index()],
        s[Channel::ThrottleCommand.index()],
    ]
}

impl WindowTrim {
    /// The window's means, or `None` when they say nothing of its weight: banked, or climbing
    /// or diving, beyond 72 deg at some sample, slower than 20 kt on average, or not numbers.
    pub fn of(window: &[Sample]) -> Option<WindowTrim> {
        WindowTrim::from_terms(window.iter().map(sample_trim))
    }

    /// [`WindowTrim::of`] from the window's samples' terms ([`sample_trim`]), oldest first:
    /// the same sums in the same order, so the same bits.
    pub fn from_terms(terms: impl Iterator<Item = SampleTrim>) -> Option<WindowTrim> {
        let mut sum = [0.0f64; 6];
        let mut k = 0usize;
        for t in terms {
            for (a, v) in sum.iter_mut().zip(t) {
                *a += v;
            }
            k += 1;
        }
        if k == 0 {
            return None;
        }
        let k = k as f64;
        let t = WindowTrim {
            q_psf: sum[1] / k,
            load_factor: sum[2] / k,
            alpha_deg: sum[3] / k,
            elevator_pct: sum[4] / k,
            throttle_pct: sum[5] / k,
        };
        let finite = [
            t.q_psf,
            t.load_factor,
            t.alpha_deg,
            t.elevator_pct,
            t.throttle_pct,
        ]
        .iter()
        .all(|v| v.is_finite());
        (finite && sum[0] / k >= MIN_EAS_KT).then_some(t)
    }

    /// The regressors of `S C_L`: 1, alpha, elevator, throttle.
    pub fn regressors(&self) -> [f64; 4] {
        [1.0, self.alpha_deg, self.elevator_pct, self.throttle_pct]
    }
}

impl WeightCheck {
    /// The weight the window implies, lb, or `None` when it says nothing
    /// ([`WindowTrim::of`]).
    pub fn window_weight_lb(&self, window: &[Sample]) -> Option<f64> {
        WindowTrim::of(window).and_then(|t| self.weight_lb(&t))
    }

    /// The weight the window whose samples' terms are `terms` implies, lb (as
    /// [`WeightCheck::window_weight_lb`]).
    pub fn terms_weight_lb(&self, terms: impl Iterator<Item = SampleTrim>) -> Option<f64> {
        WindowTrim::from_terms(terms).and_then(|t| self.weight_lb(&t))
    }

    /// The weight the means `t` imply, lb.
    pub fn weight_lb(&self, t: &WindowTrim) -> Option<f64> {
        let x = t.regressors();
        let scl: f64 = self.coef.iter().zip(x).map(|(c, v)| c * v).sum();
        let w = t.q_psf * scl / t.load_factor;
        w.is_finite().then_some(w)
    }

    /// Whether a running average is outside the range.
    pub fn exceeded(&self, average_lb: f64) -> bool {
        !(self.min_lb..=self.max_lb).contains(&average_lb)
    }

    /// What is wrong with the check, if anything.
    pub fn problem(&self) -> Option<String> {
        // Bounded, so that no estimate a window can give overflows the running average.
        if self
            .coef
            .iter()
            .any(|c| !(c.is_finite() && c.abs() <= MAX_COEF))
        {
            return Some(format!(
                "weight check coefficients {:?} must be finite and at most {MAX_COEF} in size",
                self.coef
            ));
        }
        if !(self.time_constant_s.is_finite()
            && self.time_constant_s > 0.0
            && self.time_constant_s <= 600.0)
        {
            return Some(format!(
                "weight check time constant {} s must be positive and at most 600 s",
                self.time_constant_s
            ));
        }
        if !(self.min_lb.is_finite()
            && self.max_lb.is_finite()
            && self.min_lb < self.max_lb
            && self.min_lb.abs() <= MAX_COEF
            && self.max_lb.abs() <= MAX_COEF)
        {
            return Some(format!(
                "weight check range {}..{} lb must be finite, increasing and at most 1e6 in size",
                self.min_lb, self.max_lb
            ));
        }
        None
    }
}

/// The running average of a flight's implied weight ([`WeightCheck`]): allocation-free state
/// of the scorer.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WeightAverage {
    /// The average, lb.
    pub lb: f64,
    /// Seconds of windows averaged since the last restart.
    pub span_s: f64,
}

impl WeightAverage {
    /// Fold in one window's estimate, `dt_s` after the last; the first after a restart starts
    /// the average.
    pub fn update(&mut self, estimate_lb: f64, dt_s: f64, time_constant_s: f64) {
        if self.span_s == 0.0 {
            self.lb = estimate_lb;
        } else {
            let a = 1.0 - (-dt_s / time_constant_s).exp();
            self.lb += a * (estimate_lb - self.lb);
        }
        self.span_s += dt_s;
    }

    /// The average, once a whole time constant of windows is in it.
    pub fn ready(&self, time_constant_s: f64) -> Option<f64> {
        (self.span_s >= time_constant_s).then_some(self.lb)
    }
}

/// The limits of a model's nominal envelope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    /// `mu_k` for each kept component: the mean of its scores over the nominal training
    /// windows.
    pub mean: Vec<f32>,
    /// `1 / sd_k` for each kept component: the inverse spread of its scores over the nominal
    /// training windows.
    pub inv_sd: Vec<f32>,
    /// Limit of the squared prediction error (Q).
    pub spe_limit: f32,
    /// Limit of Hotelling's T^2.
    pub t2_limit: f32,
    /// Consecutive windows beyond a limit before the scorer says OUT_OF_ENVELOPE, and inside
    /// before it says MONITORING again.
    pub ticks: u32,
}

/// The two statistics of one window.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EnvelopeStats {
    /// Squared prediction error (Q).
    pub spe: f64,
    /// Hotelling's T^2.
    pub t2: f64,
}

impl EnvelopeStats {
    /// The statistics of the window with features `x` and scores `z` under the PCA mean `mean`
    /// and the envelope `e`. A statistic that is not a number (an overflowed feature) is
    /// infinite.
    pub fn of(x: &[f32], mean: &[f32], z: &[f32], e: &Envelope) -> EnvelopeStats {
        let mut d2 = 0.0f64;
        for (&v, &m) in x.iter().zip(mean) {
            let d = f64::from(v) - f64::from(m);
            d2 += d * d;
        }
        let mut z2 = 0.0f64;
        let mut t2 = 0.0f64;
        for ((&s, &mu), &w) in z.iter().zip(&e.mean).zip(&e.inv_sd) {
            let s = f64::from(s);
            z2 += s * s;
            let u = (s - f64::from(mu)) * f64::from(w);
            t2 += u * u;
        }
        let number = |v: f64| if v.is_nan() { f64::INFINITY } else { v };
        EnvelopeStats {
            spe: number(d2 - z2).max(0.0),
            t2: number(t2),
        }
    }
}

impl Envelope {
    /// Whether `s` is beyond either limit.
    pub fn exceeded(&self, s: &EnvelopeStats) -> bool {
        !(s.spe <= f64::from(self.spe_limit) && s.t2 <= f64::from(self.t2_limit))
    }

    /// How far toward its limit the nearer-to-failing statistic is (1: at the limit): the value
    /// the daemon sends as NAMED_VALUE_FLOAT.
    pub fn ratio(&self, s: &EnvelopeStats) -> f64 {
        (s.spe / f64::from(self.spe_limit)).max(s.t2 / f64::from(self.t2_limit))
    }

    /// What is wrong with the envelope of a model with `n_components`, if anything.
    pub fn problem(&self, n_components: usize) -> Option<String> {
        if self.inv_sd.len() != n_components || self.mean.len() != n_components {
            return Some(format!(
                "envelope has {} component spreads and {} means, the projection {n_components} components",
                self.inv_sd.len(),
                self.mean.len()
            ));
        }
        if self.inv_sd.iter().any(|v| !(v.is_finite() && *v >= 0.0))
            || self.mean.iter().any(|v| !v.is_finite())
        {
            return Some(
                "envelope component means and spreads must be finite (spreads non-negative)".into(),
            );
        }
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !(positive(self.spe_limit) && positive(self.t2_limit)) {
            return Some(format!(
                "envelope limits SPE {} and T2 {} must be finite and positive",
                self.spe_limit, self.t2_limit
            ));
        }
        if self.ticks == 0 || self.ticks > 1000 {
            return Some(format!(
                "envelope persistence {} ticks must be 1 to 1000",
                self.ticks
            ));
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_implied_weight_balances_lift_and_load_and_its_average_waits_a_time_constant() {
        let c = WeightCheck {
            coef: [2.0, 0.1, 0.0, 0.0],
            time_constant_s: 10.0,
            min_lb: 40.0,
            max_lb: 70.0,
        };
        let mut s = [0.0; crate::telemetry::N_CHANNELS];
        s[Channel::Eas.index()] = 80.0;
        s[Channel::Alpha.index()] = 3.0;
        let q = 0.5 * RHO0_SLUG_FT3 * (80.0 * FT_S_PER_KT).powi(2);
        let level = c.window_weight_lb(&[s; 5]).unwrap();
        assert!((level - q * 2.3).abs() < 1e-9, "{level}");
        // A 60 deg bank doubles the load: the same trim then implies half the weight.
        s[Channel::Roll.index()] = 60.0;
        let banked = c.window_weight_lb(&[s; 5]).unwrap();
        assert!((banked - level / 2.0).abs() < 1e-9, "{banked}");
        // Steeper than 72 deg at one sample, or too slow: no estimate.
        let mut steep = [s; 5];
        steep[2][Channel::Roll.index()] = 80.0;
        assert_eq!(c.window_weight_lb(&steep), None);
        // So is a flight path steeper than 72 deg, up or down; at 60 deg, wings level, the load
        // is half and the same trim implies twice the weight.
        let mut zoom = [s; 5];
        for x in &mut zoom {
            x[Channel::Roll.index()] = 0.0;
            x[Channel::Gamma.index()] = 60.0;
        }
        let climbing = c.window_weight_lb(&zoom).unwrap();
        assert!((climbing - 2.0 * level).abs() < 1e-9, "{climbing}");
        for g in [80.0, -80.0, f64::NAN] {
            zoom[3][Channel::Gamma.index()] = g;
            assert_eq!(c.window_weight_lb(&zoom), None, "gamma {g}");
        }
        s[Channel::Roll.index()] = 0.0;
        s[Channel::Eas.index()] = 10.0;
        assert_eq!(c.window_weight_lb(&[s; 5]), None);
        s[Channel::Eas.index()] = f64::NAN;
        assert_eq!(c.window_weight_lb(&[s; 5]), None);
        assert_eq!(c.window_weight_lb(&[]), None);

        let mut a = WeightAverage::default();
        a.update(80.0, 0.05, 10.0);
        assert_eq!(a.lb, 80.0);
        assert_eq!(a.ready(10.0), None);
        for _ in 0..199 {
            a.update(60.0, 0.05, 10.0);
        }
        let r = a.ready(10.0).unwrap();
        // e^-1 of the first 20 lb is left after one time constant.
        assert!(
            (r - (60.0 + 20.0 * (-9.95f64 / 10.0).exp())).abs() < 1e-6,
            "{r}"
        );
        assert!(!c.exceeded(r) && c.exceeded(75.0) && c.exceeded(30.0) && c.exceeded(f64::NAN));
        assert_eq!(c.problem(), None);
        let mut bad = c.clone();
        bad.min_lb = 80.0;
        assert!(bad.problem().unwrap().contains("range"));
        bad = c.clone();
        bad.time_constant_s = 0.0;
        assert!(bad.problem().is_some());
    }

    #[test]
    fn spe_is_what_the_axes_miss_and_t2_is_in_nominal_spreads() {
        // Two features, one axis along the first: the second feature is all residual.
        let e = Envelope {
            mean: vec![1.0],
            inv_sd: vec![0.5],
            spe_limit: 10.0,
            t2_limit: 9.0,
            ticks: 3,
        };
        let (mean, z) = ([1.0f32, 2.0], [3.0f32]);
        let s = EnvelopeStats::of(&[4.0, 6.0], &mean, &z, &e);
        assert_eq!(s, EnvelopeStats { spe: 16.0, t2: 1.0 });
        assert!(e.exceeded(&s));
        assert!((e.ratio(&s) - 1.6).abs() < 1e-12);
        let inside = EnvelopeStats::of(&[4.0, 3.0], &mean, &z, &e);
        assert!(!e.exceeded(&inside));
        // Overflowed features: not numbers, so outside.
        let inf = EnvelopeStats::of(&[f32::INFINITY, 3.0], &mean, &[f32::INFINITY], &e);
        assert!(e.exceeded(&inf), "{inf:?}");
        assert!(e.exceeded(&EnvelopeStats {
            spe: f64::NAN,
            t2: 0.0
        }));
        assert_eq!(e.problem(1), None);
        assert!(e.problem(2).unwrap().contains("2 components"));
        let mut bad = e.clone();
        bad.ticks = 0;
        assert!(bad.problem(1).is_some());
        bad.ticks = 3;
        bad.spe_limit = f32::NAN;
        assert!(bad.problem(1).is_some());
        bad.spe_limit = 1.0;
        bad.mean = vec![f32::NAN];
        assert!(bad.problem(1).is_some());
    }
}
