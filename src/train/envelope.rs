//! Fitting the limits of a model's envelope test ([`Envelope`]) on the flights it will be
//! used on.
//!
//! `train` fits each member's SPE and T^2 limits on its own validation flights: the member's
//! air, the training flights' length, every air of its range pooled. A gated model's members
//! see only the windows the gate gives them, a daemon flies for longer than a training flight,
//! and the roughest air of a range is a small share of a pool drawn uniformly over it, though
//! it is as much inside the envelope as the calm. [`refit`] scores nominal flights of that
//! kind through the gated model itself, in strata of air (a set per part of the range), and
//! widens each member's limits to the same quantile and margin of the statistics over the
//! windows it scored in whichever stratum needs them widest.

use super::dataset::{LabeledFlight, Mix, SetSpec};
use super::evaluate;
use super::pipeline::{EnvelopeFit, TrainError};
use crate::model::Model;
use crate::model::envelope::Envelope;
use crate::telemetry::DamageCase;

/// A limit of `fit`'s quantile of `sorted` (ascending) times its margin, floored above zero (an
/// SPE of 0 when every component is kept) and kept finite: a quantile among statistics that
/// overflowed (infinite, or not a number: sorted last) is the largest limit.
pub fn limit(sorted: &[f64], fit: &EnvelopeFit) -> f32 {
    let q = crate::stats::quantile(sorted, fit.quantile) * fit.margin;
    if q.is_nan() {
        return f32::MAX;
    }
    (q as f32).clamp(1e-6, f32::MAX)
}

/// Strata a drawn W20 range is flown in by `gate --envelope-seed`: equal parts of the range.
pub const STRATA: usize = 3;

/// The sets [`refit`] takes for the flights of `spec`: with a drawn W20 range, [`STRATA`] sets
/// each drawn in an equal part of it, seeds `spec.seed` on, `spec.flights_per_class` shared
/// among them (rounded up); otherwise `spec` alone.
pub fn strata(spec: &SetSpec) -> Vec<SetSpec> {
    match spec.mix.and_then(|m| m.w20_kt) {
        Some((lo, hi)) if hi > lo => (0..STRATA)
            .map(|i| {
                let k = STRATA as f64;
                let mut s = spec.clone();
                s.seed = spec.seed.wrapping_add(i as u64);
                s.flights_per_class = spec.flights_per_class.div_ceil(STRATA);
                let w20 = (
                    lo + (hi - lo) * i as f64 / k,
                    lo + (hi - lo) * (i + 1) as f64 / k,
                );
                s.mix = spec.mix.map(|m| Mix {
                    w20_kt: Some(w20),
                    ..m
                });
                s
            })
            .collect(),
        _ => vec![spec.clone()],
    }
}

/// A stratum gives a member a limit only with at least this many of its windows: its
/// 0.999 quantile is then the tenth-largest of ten thousand.
pub const MIN_STRATUM_WINDOWS: usize = 10_000;

/// What [`refit`] found for one member.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemberRefit {
    /// Nominal windows the member scored, over every stratum.
    pub windows: usize,
    /// Its limits before, SPE and T^2.
    pub before: [f32; 2],
    /// The limits the strata give, SPE and T^2: the widest of those of the strata with
    /// [`MIN_STRATUM_WINDOWS`] of the member's windows (`[0, 0]` when none has).
    pub fitted: [f32; 2],
    /// The stratum that gave each of `fitted` (`None` when none did).
    pub from_stratum: [Option<usize>; 2],
    /// The limits now: the larger of `before` and `fitted`, each.
    pub after: [f32; 2],
    /// Share of its windows beyond the limits before (either statistic).
    pub beyond_before: f64,
    /// Share of its windows beyond the limits now.
    pub beyond_after: f64,
}

/// What [`refit`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvelopeRefit {
    /// Per member, in member order (a member without an envelope: `None`).
    pub members: Vec<Option<MemberRefit>>,
    /// Per stratum, per member, the windows the member scored there.
    pub stratum_windows: Vec<Vec<usize>>,
    /// The nominal flights scored, over every stratum.
    pub flights: usize,
    /// Those the envelope held OUT_OF_ENVELOPE at some tick, with the limits before.
    pub flights_flagged_before: usize,
}

/// Widen each member's SPE and T^2 limits of `model` to `fit`'s quantile and margin of the
/// statistics over the windows that member scores on the nominal flights of a stratum of
/// `strata` (each a set of nominal flights in one part of the air), the widest any stratum
/// with [`MIN_STRATUM_WINDOWS`] of the member's windows gives. A limit is never narrowed:
/// what the member's own validation flights needed stays.
///
/// # Errors
/// [`TrainError::Config`] when `model` has no envelope, a flight is damaged, or a member with
/// an envelope scored no window at all.
pub fn refit(
    model: &mut Model,
    strata: &[Vec<LabeledFlight>],
    fit: &EnvelopeFit,
) -> Result<EnvelopeRefit, TrainError> {
    if model.envelope.is_none() {
        return Err(TrainError::Config(
            "the model has no envelope to refit".into(),
        ));
    }
    if let Some(lf) = strata
        .iter()
        .flatten()
        .find(|f| f.class != DamageCase::Nominal)
    {
        return Err(TrainError::Config(format!(
            "the envelope is refitted on nominal flights, and one is {}",
            lf.class.name()
        )));
    }
    let n = model.n_members();
    let mut flights_flagged_before = 0;
    // stats[stratum][member] = (SPE, T^2) of each window.
    let mut stats: Vec<Vec<[Vec<f64>; 2]>> = Vec::with_capacity(strata.len());
    for set in strata {
        let traces = evaluate::traces(model, set, false);
        flights_flagged_before += traces
            .iter()
            .filter(|t| t.flagged.iter().any(|&f| f))
            .count();
        let mut st: Vec<[Vec<f64>; 2]> = (0..n).map(|_| [Vec::new(), Vec::new()]).collect();
        for tr in &traces {
            for (k, v) in tr.envelope.iter().enumerate() {
                let m = tr.member.get(k).copied().unwrap_or(0) as usize;
                st[m][0].push(v[0]);
                st[m][1].push(v[1]);
            }
        }
        stats.push(st);
    }
    let mut members = Vec::with_capacity(n);
    for m in 0..n {
        let Some(e) = member_envelope(model, m) else {
            members.push(None);
            continue;
        };
        let spe: Vec<f64> = stats.iter().flat_map(|s| s[m][0].iter().copied()).collect();
        let t2: Vec<f64> = stats.iter().flat_map(|s| s[m][1].iter().copied()).collect();
        if spe.is_empty() {
            return Err(TrainError::Config(format!(
                "member {m} scored no window of the {} nominal flights",
                strata.iter().map(Vec::len).sum::<usize>()
            )));
        }
        let before = [e.spe_limit, e.t2_limit];
        let (mut fitted, mut from_stratum) = ([0.0f32; 2], [None; 2]);
        for (i, s) in stats.iter().enumerate() {
            if s[m][0].len() < MIN_STRATUM_WINDOWS {
                continue;
            }
            for (j, v) in s[m].iter().enumerate() {
                let mut sorted = v.clone();
                sorted.sort_by(f64::total_cmp);
                let l = limit(&sorted, fit);
                if from_stratum[j].is_none() || l > fitted[j] {
                    fitted[j] = l;
                    from_stratum[j] = Some(i);
                }
            }
        }
        let after = [before[0].max(fitted[0]), before[1].max(fitted[1])];
        e.spe_limit = after[0];
        e.t2_limit = after[1];
        members.push(Some(MemberRefit {
            windows: spe.len(),
            before,
            fitted,
            from_stratum,
            after,
            beyond_before: beyond(&spe, &t2, before),
            beyond_after: beyond(&spe, &t2, after),
        }));
    }
    Ok(EnvelopeRefit {
        members,
        stratum_windows: stats
            .iter()
            .map(|s| s.iter().map(|v| v[0].len()).collect())
            .collect(),
        flights: strata.iter().map(Vec::len).sum(),
        flights_flagged_before,
    })
}

/// Share of the windows (`spe[k]`, `t2[k]`) beyond `limits` in either statistic, or not a
/// number.
fn beyond(spe: &[f64], t2: &[f64], limits: [f32; 2]) -> f64 {
    let out = spe
        .iter()
        .zip(t2)
        .filter(|&(&s, &t)| !(s <= f64::from(limits[0]) && t <= f64::from(limits[1])))
        .count();
    out as f64 / spe.len().max(1) as f64
}

/// Member `m`'s envelope, to change.
fn member_envelope(model: &mut Model, m: usize) -> Option<&mut Envelope> {
    match (m, model.gated.as_mut()) {
        (0, _) => model.envelope.as_mut(),
        (_, Some(g)) => g.rough.envelope.as_mut(),
        (_, None) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_drawn_air_is_flown_in_equal_strata_on_consecutive_seeds() {
        use crate::sim::turbulence::Intensity;
        let spec = SetSpec {
            seed: 7,
            flights_per_class: 100,
            onset: super::super::dataset::Onset::Never,
            duration_s: 120.0,
            rate_hz: 50.0,
            turbulence: Intensity::None,
            sensor_noise: true,
            noise_scale: 1.0,
            closed_loop: true,
            companion: None,
            mix: Some(Mix {
                w20_kt: Some((0.0, 30.0)),
                ..Default::default()
            }),
            weight_lb: None,
        };
        let s = strata(&spec);
        let got: Vec<_> = s
            .iter()
            .map(|x| (x.seed, x.flights_per_class, x.mix.and_then(|m| m.w20_kt)))
            .collect();
        assert_eq!(
            got,
            [
                (7, 34, Some((0.0, 10.0))),
                (8, 34, Some((10.0, 20.0))),
                (9, 34, Some((20.0, 30.0)))
            ]
        );
        // The rest as the set's own.
        assert!(s.iter().all(|x| x.duration_s == 120.0 && x.closed_loop));
        // A fixed air: the set itself.
        let fixed = SetSpec { mix: None, ..spec };
        assert_eq!(strata(&fixed), vec![fixed]);
    }

    #[test]
    fn a_limit_is_the_quantile_times_the_margin_floored_above_zero() {
        let fit = EnvelopeFit {
            quantile: 0.5,
            margin: 2.0,
            ticks: 10,
        };
        assert_eq!(limit(&[1.0, 2.0, 3.0], &fit), 4.0);
        assert_eq!(limit(&[0.0, 0.0], &fit), 1e-6);
        assert_eq!(limit(&[1.0, f64::INFINITY, f64::INFINITY], &fit), f32::MAX);
        assert_eq!(limit(&[1.0, 2.0, f64::NAN], &fit), 4.0);
        assert_eq!(limit(&[1.0, f64::NAN], &fit), f32::MAX);
        assert_eq!(limit(&[1.0, 1e300, 1e300], &fit), f32::MAX);
    }
}
