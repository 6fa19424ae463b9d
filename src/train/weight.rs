//! Fitting a model's implied-weight test ([`WeightCheck`]): `S C_L` by least squares on
//! nominal flights of known weight, then the range of the running average on other nominal
//! flights, scored through the daemon's own scorer.

use nalgebra::{Matrix4, Vector4};

use super::dataset::LabeledFlight;
use super::evaluate;
use super::pipeline::TrainError;
use crate::model::Model;
use crate::model::envelope::{WeightCheck, WindowTrim};
use crate::telemetry::DamageCase;

/// Time constant of the running average, s: the gusts' alpha and the autopilot's trim
/// changes average out over about this long (in a first survey, a 10 s boxcar average of
/// 100 nominal flights of MIL light turbulence stayed within 36-70 lb, and 95 % of a 78 lb
/// aircraft's were above 72 lb).
pub const TIME_CONSTANT_S: f64 = 10.0;
/// Windows ending earlier than this into a fitting flight are left out: the start's pitch
/// transient (the design's alpha offset) is not trim.
pub const FIT_FROM_S: f64 = 10.0;
/// Fitting windows end every this many seconds.
pub const FIT_STEP_S: f64 = 1.0;
/// Length of the flights the range is measured on (`gate --weight-check-seed`), s: the soak's
/// nominal flights'. Over 60 s flights the range left 0.07 % of 120 s nominal flights' ticks
/// outside in MIL light and moderate air.
pub const RANGE_FLIGHT_S: f64 = 120.0;
/// The range is the nominal averages' extremes widened by this share of each: 100 flights of
/// 120 s are 3.3 hours, and a daemon's hours reach further (widened by 3 %, 7 of 314 nominal
/// flights of 10 light-air soak hours went OUT_OF_ENVELOPE by their weight).
pub const MARGIN: f64 = 0.06;

/// What the fit found, for the card and the note.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightFit {
    /// The check.
    pub check: WeightCheck,
    /// Fitting windows used.
    pub fit_windows: usize,
    /// RMS of the fit's relative weight error on its own windows.
    pub fit_rms_relative: f64,
    /// Lowest and highest running average over the range flights' ticks, lb (before the
    /// margin).
    pub nominal_range_lb: (f64, f64),
    /// Nominal flights whose ticks set the range.
    pub range_flights: usize,
}

/// Fit the weight check of `model` on the nominal flights of `fit` (their design weights
/// known) and set its range on the nominal flights of `range`. A model that reads no commands
/// fits on the angle of attack alone.
///
/// # Errors
/// [`TrainError::Config`] when either set has no nominal flight with a usable window, or the
/// fit is singular.
pub fn fit(
    model: &Model,
    fit: &[LabeledFlight],
    range: &[LabeledFlight],
) -> Result<WeightFit, TrainError> {
    let commands = model.features.channels.commands();
    let w = model.window_samples();
    let mut xtx = Matrix4::<f64>::zeros();
    let mut xty = Vector4::<f64>::zeros();
    let mut rows = Vec::new();
    for lf in fit.iter().filter(|f| f.class == DamageCase::Nominal) {
        let f = &lf.flight;
        let step = ((FIT_STEP_S * f.rate_hz).round() as usize).max(1);
        let mut end = w;
        while end <= f.samples.len() {
            if f.t0_s + (end - 1) as f64 / f.rate_hz >= FIT_FROM_S
                && let Some(t) = WindowTrim::of(&f.samples[end - w..end])
            {
                let mut x = t.regressors();
                if !commands {
                    x[2] = 0.0;
                    x[3] = 0.0;
                }
                let y = lf.design.weight_lb * t.load_factor / t.q_psf;
                let xv = Vector4::from(x);
                xtx += xv * xv.transpose();
                xty += xv * y;
                rows.push((t, lf.design.weight_lb));
            }
            end += step;
        }
    }
    if rows.len() < 8 {
        return Err(TrainError::Config(format!(
            "the weight check needs nominal fitting windows: {} found",
            rows.len()
        )));
    }
    if !commands {
        // The command columns are zero: pin their coefficients at zero.
        for k in 2..4 {
            xtx[(k, k)] = 1.0;
        }
    }
    let coef = xtx
        .cholesky()
        .map(|c| c.solve(&xty))
        .ok_or_else(|| TrainError::Config("the weight check's fit is singular".into()))?;
    let mut check = WeightCheck {
        coef: [coef[0], coef[1], coef[2], coef[3]],
        time_constant_s: TIME_CONSTANT_S,
        // Open while the range is measured.
        min_lb: f64::MIN,
        max_lb: f64::MAX,
    };
    let rel2: f64 = rows
        .iter()
        .filter_map(|(t, wt)| check.weight_lb(t).map(|e| (e / wt - 1.0).powi(2)))
        .sum();
    let fit_rms_relative = (rel2 / rows.len() as f64).sqrt();

    let nominal: Vec<LabeledFlight> = range
        .iter()
        .filter(|f| f.class == DamageCase::Nominal)
        .cloned()
        .collect();
    let mut open = model.clone();
    open.weight_check = Some(check.clone());
    let traces = evaluate::traces(&open, &nominal, false);
    let (lo, hi) = traces
        .iter()
        .flat_map(|t| t.implied_weight_lb.iter().copied())
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !(lo.is_finite() && hi.is_finite()) {
        return Err(TrainError::Config(
            "the weight check's range flights gave no running average (no nominal flight longer than the window and the time constant)".into(),
        ));
    }
    check.min_lb = lo * (1.0 - MARGIN);
    check.max_lb = hi * (1.0 + MARGIN);
    Ok(WeightFit {
        check,
        fit_windows: rows.len(),
        fit_rms_relative,
        nominal_range_lb: (lo, hi),
        range_flights: nominal.len(),
    })
}
