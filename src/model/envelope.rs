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

use serde::{Deserialize, Serialize};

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
