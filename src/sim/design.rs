//! The paper's 12 simulator inputs (Table 1, left), their ranges, and a seeded Latin
//! hypercube over them.
//!
//! The ranges are +-25 % around the nominal values of an older GTM_DesignSim release (shared
//! `gtm/FACTS.md` finding 4); Iyz and Ixy, nominally zero, have an absolute band of +-0.05.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::airframe::{CG_NOMINAL, MassProperties};

/// Number of design inputs.
pub const N_INPUTS: usize = 12;

/// One input of the design: its name (with unit) and range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Input {
    /// Name with unit suffix.
    pub name: &'static str,
    /// Lower bound.
    pub lo: f64,
    /// Upper bound.
    pub hi: f64,
}

/// The paper's Table 1 (left), in field order of [`DesignPoint`].
pub const INPUTS: [Input; N_INPUTS] = [
    Input {
        name: "wind_speed_kt",
        lo: 0.0,
        hi: 10.0,
    },
    Input {
        name: "wind_direction_deg",
        lo: 0.0,
        hi: 360.0,
    },
    Input {
        name: "altitude_ft",
        lo: 600.0,
        hi: 1000.0,
    },
    Input {
        name: "airspeed_kt",
        lo: 56.25,
        hi: 93.75,
    },
    Input {
        name: "alpha_deg",
        lo: 2.25,
        hi: 3.75,
    },
    Input {
        name: "weight_lb",
        lo: 39.0,
        hi: 65.0,
    },
    Input {
        name: "ixx_slugft2",
        lo: 0.92,
        hi: 1.53,
    },
    Input {
        name: "iyy_slugft2",
        lo: 3.39,
        hi: 5.65,
    },
    Input {
        name: "izz_slugft2",
        lo: 4.15,
        hi: 6.92,
    },
    Input {
        name: "ixz_slugft2",
        lo: 0.09,
        hi: 0.15,
    },
    Input {
        name: "iyz_slugft2",
        lo: -0.05,
        hi: 0.05,
    },
    Input {
        name: "ixy_slugft2",
        lo: -0.05,
        hi: 0.05,
    },
];

/// Nominal angle of attack of NASA's `init_design.m` initial condition, deg: the centre of the
/// paper's alpha range. The design's alpha enters as an offset from it (see
/// [`DesignPoint::alpha_deg`]).
pub const ALPHA_IC_NOMINAL_DEG: f64 = 3.0;

/// One design point: the 12 inputs of the paper's Table 1.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DesignPoint {
    /// Steady wind speed at 1000 ft, kt.
    pub wind_speed_kt: f64,
    /// Direction the wind blows from, deg true.
    pub wind_direction_deg: f64,
    /// Initial altitude, ft.
    pub altitude_ft: f64,
    /// True airspeed of the trimmed turn, kt (raised to the lowest airspeed that trims at
    /// alpha 10 deg when the turn cannot be flown this slowly).
    pub airspeed_kt: f64,
    /// Initial angle of attack, deg: the flight starts at the trim alpha plus
    /// `alpha_deg - 3.0` (velocity vector rotated in the body plane at constant speed and
    /// attitude), so the design's alpha sets the size of the initial pitch transient.
    pub alpha_deg: f64,
    /// Gross weight, lb.
    pub weight_lb: f64,
    /// Roll moment of inertia, slug ft^2.
    pub ixx: f64,
    /// Pitch moment of inertia, slug ft^2.
    pub iyy: f64,
    /// Yaw moment of inertia, slug ft^2.
    pub izz: f64,
    /// Product of inertia xz, slug ft^2.
    pub ixz: f64,
    /// Product of inertia yz, slug ft^2.
    pub iyz: f64,
    /// Product of inertia xy, slug ft^2.
    pub ixy: f64,
}

/// A design point that cannot be flown.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("design point: {0}")]
pub struct DesignError(pub String);

impl DesignPoint {
    /// This point at gross weight `weight_lb`, its moments and products of inertia scaled
    /// with the weight (the mass laid out as before).
    pub fn at_weight(&self, weight_lb: f64) -> DesignPoint {
        let k = weight_lb / self.weight_lb;
        DesignPoint {
            weight_lb,
            ixx: self.ixx * k,
            iyy: self.iyy * k,
            izz: self.izz * k,
            ixz: self.ixz * k,
            iyz: self.iyz * k,
            ixy: self.ixy * k,
            ..*self
        }
    }

    /// The centre of every range (NASA's older nominal aircraft: 52 lb, 800 ft, 75 kt, alpha 3).
    pub fn nominal() -> DesignPoint {
        DesignPoint::from_unit(&[0.5; N_INPUTS])
    }

    /// The inputs as an array in [`INPUTS`] order.
    pub fn to_array(&self) -> [f64; N_INPUTS] {
        [
            self.wind_speed_kt,
            self.wind_direction_deg,
            self.altitude_ft,
            self.airspeed_kt,
            self.alpha_deg,
            self.weight_lb,
            self.ixx,
            self.iyy,
            self.izz,
            self.ixz,
            self.iyz,
            self.ixy,
        ]
    }

    /// A design point from an array in [`INPUTS`] order.
    pub fn from_array(a: &[f64; N_INPUTS]) -> DesignPoint {
        DesignPoint {
            wind_speed_kt: a[0],
            wind_direction_deg: a[1],
            altitude_ft: a[2],
            airspeed_kt: a[3],
            alpha_deg: a[4],
            weight_lb: a[5],
            ixx: a[6],
            iyy: a[7],
            izz: a[8],
            ixz: a[9],
            iyz: a[10],
            ixy: a[11],
        }
    }

    /// Map a point of the unit cube onto the ranges.
    pub fn from_unit(u: &[f64; N_INPUTS]) -> DesignPoint {
        let mut a = [0.0; N_INPUTS];
        for (k, inp) in INPUTS.iter().enumerate() {
            a[k] = inp.lo + u[k] * (inp.hi - inp.lo);
        }
        DesignPoint::from_array(&a)
    }

    /// One design point drawn uniformly (a one-point Latin hypercube) from `seed`.
    pub fn from_seed(seed: u64) -> DesignPoint {
        latin_hypercube(1, seed)[0]
    }

    /// Check that the point can be flown: finite, positive weight and altitude, airspeed above
    /// 20 kt, and an inertia tensor that is positive definite.
    ///
    /// # Errors
    /// [`DesignError`] naming the first problem.
    pub fn validate(&self) -> Result<MassProperties, DesignError> {
        for (inp, v) in INPUTS.iter().zip(self.to_array()) {
            if !v.is_finite() {
                return Err(DesignError(format!("{} is not finite ({v})", inp.name)));
            }
        }
        if self.weight_lb <= 0.0 {
            return Err(DesignError(format!(
                "weight_lb must be positive, got {}",
                self.weight_lb
            )));
        }
        if self.airspeed_kt < 20.0 {
            return Err(DesignError(format!(
                "airspeed_kt must be at least 20, got {}",
                self.airspeed_kt
            )));
        }
        if !(0.0..=30_000.0).contains(&self.altitude_ft) {
            return Err(DesignError(format!(
                "altitude_ft must be in 0..30000, got {}",
                self.altitude_ft
            )));
        }
        if self.wind_speed_kt < 0.0 || self.wind_speed_kt > 60.0 {
            return Err(DesignError(format!(
                "wind_speed_kt must be in 0..60, got {}",
                self.wind_speed_kt
            )));
        }
        if (self.alpha_deg - ALPHA_IC_NOMINAL_DEG).abs() > 5.0 {
            return Err(DesignError(format!(
                "alpha_deg must be within 5 deg of 3, got {}",
                self.alpha_deg
            )));
        }
        MassProperties::new(
            self.weight_lb,
            CG_NOMINAL,
            [self.ixx, self.iyy, self.izz, self.ixz, self.iyz, self.ixy],
        )
        .ok_or_else(|| DesignError("the inertia tensor is not positive definite".into()))
    }
}

/// `n` design points by Latin hypercube sampling from `seed`: each input's range is cut into
/// `n` equal strata and every stratum holds exactly one point, at a uniform position inside
/// it; the strata are paired across inputs by independent random permutations.
pub fn latin_hypercube(n: usize, seed: u64) -> Vec<DesignPoint> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cols = vec![[0.0f64; N_INPUTS]; n];
    for k in 0..N_INPUTS {
        // Fisher-Yates permutation of the strata.
        let mut perm: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = rng.random_range(0..=i);
            perm.swap(i, j);
        }
        for (i, row) in cols.iter_mut().enumerate() {
            let u: f64 = rng.random();
            row[k] = (perm[i] as f64 + u) / n as f64;
        }
    }
    cols.iter().map(DesignPoint::from_unit).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stratum_of_every_input_holds_exactly_one_point() {
        for &n in &[1usize, 7, 100, 600] {
            let pts = latin_hypercube(n, 42);
            assert_eq!(pts.len(), n);
            for (k, inp) in INPUTS.iter().enumerate() {
                let mut seen = vec![0u32; n];
                for p in &pts {
                    let v = p.to_array()[k];
                    assert!(v >= inp.lo && v <= inp.hi, "{} = {v}", inp.name);
                    let s = (((v - inp.lo) / (inp.hi - inp.lo)) * n as f64).floor() as usize;
                    seen[s.min(n - 1)] += 1;
                }
                assert!(
                    seen.iter().all(|&c| c == 1),
                    "input {} strata {:?}",
                    inp.name,
                    seen
                );
            }
        }
    }

    #[test]
    fn same_seed_same_design_and_other_seeds_differ() {
        assert_eq!(latin_hypercube(50, 7), latin_hypercube(50, 7));
        assert_ne!(latin_hypercube(50, 7), latin_hypercube(50, 8));
    }

    #[test]
    fn nominal_is_the_older_nasa_aircraft() {
        let p = DesignPoint::nominal();
        assert!((p.weight_lb - 52.0).abs() < 1e-12);
        assert!((p.altitude_ft - 800.0).abs() < 1e-12);
        assert!((p.airspeed_kt - 75.0).abs() < 1e-12);
        assert!((p.alpha_deg - 3.0).abs() < 1e-12);
        assert!(p.validate().is_ok());
        let mut bad = p;
        bad.ixz = f64::NAN;
        assert!(bad.validate().unwrap_err().to_string().contains("ixz"));
        bad = p;
        bad.ixz = 5.0;
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("positive definite")
        );
    }
}
