//! The damage cases: what each removes from the aircraft (mass, inertia, surfaces) and where
//! its aerodynamic increments live in [`super::tables::DAMAGE`].
//!
//! Source: NASA GTM_DesignSim v1308 `DamageModels_T2.m` (lost surfaces, mass property
//! increments), as listed in the project's shared `gtm/FACTS.md` sections 3.1 and 3.2.

use std::fmt;
use std::str::FromStr;

/// A damage class: the paper's five damage cases plus the undamaged aircraft.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DamageCase {
    /// No damage.
    Nominal,
    /// Left wingtip (about 25 % of the semispan) off, left aileron lost.
    Wing,
    /// Left elevator (both left segments) off.
    Elevator,
    /// Left horizontal stabilizer off, with the left elevator and the stabilizer trim.
    Stabilizer,
    /// Rudder off (both segments).
    Rudder,
    /// Vertical tail off, rudder with it.
    Tail,
}

/// Mass property increments of a damage case, in the aircraft reference system
/// (+x forward, +y right, +z down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MassIncrement {
    /// Weight change, lb.
    pub weight_lb: f64,
    /// Centre-of-gravity shift, inches.
    pub cg_in: [f64; 3],
    /// Inertia increments [Ixx, Iyy, Izz, Ixz, Iyz, Ixy], slug ft^2, with the sign convention of
    /// the inertia tensor `[[Ixx, -Ixy, -Ixz], [-Ixy, Iyy, -Iyz], [-Ixz, -Iyz, Izz]]`.
    pub inertia: [f64; 6],
}

/// Which control surfaces still work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SurfacesPresent {
    /// Elevator segments left outboard, left inboard, right inboard, right outboard.
    pub elevator: [bool; 4],
    /// Left aileron.
    pub aileron_left: bool,
    /// Right aileron.
    pub aileron_right: bool,
    /// Rudder (upper and lower together).
    pub rudder: bool,
}

impl SurfacesPresent {
    /// Every surface works.
    pub const ALL: SurfacesPresent = SurfacesPresent {
        elevator: [true; 4],
        aileron_left: true,
        aileron_right: true,
        rudder: true,
    };
}

impl DamageCase {
    /// Every class, nominal first, in the order of the model's class indices.
    pub const ALL: [DamageCase; 6] = [
        DamageCase::Nominal,
        DamageCase::Wing,
        DamageCase::Elevator,
        DamageCase::Stabilizer,
        DamageCase::Rudder,
        DamageCase::Tail,
    ];

    /// The five damage cases (every class but nominal).
    pub const DAMAGED: [DamageCase; 5] = [
        DamageCase::Wing,
        DamageCase::Elevator,
        DamageCase::Stabilizer,
        DamageCase::Rudder,
        DamageCase::Tail,
    ];

    /// Name used on the command line, in files and in alerts.
    pub const fn name(self) -> &'static str {
        match self {
            DamageCase::Nominal => "nominal",
            DamageCase::Wing => "wing",
            DamageCase::Elevator => "elevator",
            DamageCase::Stabilizer => "stabilizer",
            DamageCase::Rudder => "rudder",
            DamageCase::Tail => "tail",
        }
    }

    /// Class index (position in [`DamageCase::ALL`]).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Index into [`super::tables::DAMAGE`], `None` for nominal.
    pub const fn table_index(self) -> Option<usize> {
        match self {
            DamageCase::Nominal => None,
            DamageCase::Wing => Some(0),
            DamageCase::Elevator => Some(1),
            DamageCase::Stabilizer => Some(2),
            DamageCase::Rudder => Some(3),
            DamageCase::Tail => Some(4),
        }
    }

    /// Mass property increments (NASA GTM_DesignSim v1308 `DamageModels_T2.m`; the vertical tail
    /// weight is the `.m` file's -1.31 lb, consistent with its inertia and CG changes).
    pub const fn mass_increment(self) -> MassIncrement {
        let (weight_lb, cg_in, inertia) = match self {
            DamageCase::Nominal => (0.0, [0.0; 3], [0.0; 6]),
            DamageCase::Rudder => (
                -0.13,
                [0.126, 0.0, 0.028],
                [-0.00346, -0.06698, -0.06352, -0.01409, 0.00001, 0.00003],
            ),
            DamageCase::Tail => (
                -1.31,
                [1.166, 0.0, 0.277],
                [-0.03507, -0.57604, -0.54102, -0.13113, 0.00006, 0.00024],
            ),
            DamageCase::Wing => (
                -0.81,
                [0.148, 0.628, 0.032],
                [-0.25821, -0.01727, -0.27400, -0.00295, -0.01346, -0.05998],
            ),
            DamageCase::Elevator => (
                -0.07,
                [0.065, 0.010, 0.004],
                [-0.00097, -0.03391, -0.03467, -0.00188, -0.00029, -0.00510],
            ),
            DamageCase::Stabilizer => (
                -0.59,
                [0.553, 0.088, 0.032],
                [-0.00918, -0.27315, -0.28049, -0.01559, -0.00265, -0.04370],
            ),
        };
        MassIncrement {
            weight_lb,
            cg_in,
            inertia,
        }
    }

    /// Surfaces that still work after this damage (NASA `DamageModels_T2.m`: the lost surfaces'
    /// gains are set to zero at onset).
    pub const fn surfaces_present(self) -> SurfacesPresent {
        let mut s = SurfacesPresent::ALL;
        match self {
            DamageCase::Nominal => {}
            DamageCase::Wing => s.aileron_left = false,
            DamageCase::Elevator | DamageCase::Stabilizer => {
                s.elevator[0] = false;
                s.elevator[1] = false;
            }
            DamageCase::Rudder | DamageCase::Tail => s.rudder = false,
        }
        s
    }
}

impl fmt::Display for DamageCase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown damage class name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown damage class `{0}` (expected one of nominal, wing, elevator, stabilizer, rudder, tail)"
)]
pub struct UnknownDamage(pub String);

impl FromStr for DamageCase {
    type Err = UnknownDamage;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DamageCase::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| UnknownDamage(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_unknown_is_an_error() {
        for d in DamageCase::ALL {
            assert_eq!(d.name().parse::<DamageCase>().unwrap(), d);
            assert_eq!(DamageCase::ALL[d.index()], d);
        }
        let e = "wingtip".parse::<DamageCase>().unwrap_err();
        assert!(e.to_string().contains("wingtip"));
    }
}
