//! The GTM T2 airframe: reference geometry, mass properties, engines and actuators.
//!
//! Positions are in the aircraft reference system (ARS): +x forward, +y right wing, +z down,
//! feet. Sources (NASA GTM_DesignSim v1308, via the project's shared `gtm/FACTS.md` section 1):
//! `AC_baseparams_T2.m` for geometry, CG, aero reference and engine positions; the older
//! release's nominal mass properties (52 lb, CG at 24 % MAC, Ixx/Iyy/Izz/Ixz 1.221/4.523/5.538/
//! 0.120), around which the paper's Latin hypercube ranges are +-25 %; the slx "Jetcat P70" mask
//! for the engine polynomials and lag; the slx "Actuators" block for the servos.

use nalgebra::{Matrix3, Vector3};

/// Acceleration of gravity, ft/s^2.
pub const G: f64 = 32.174;
/// Reference wing area, ft^2.
pub const S: f64 = 5.9018;
/// Wing span, ft.
pub const B: f64 = 6.8488;
/// Mean aerodynamic chord, ft.
pub const CBAR: f64 = 0.9153;
/// Leading edge of the MAC, ft aft of the datum.
pub const LE_MAC: f64 = 4.5462;
/// Aerodynamic moment reference point (25 % MAC), ft.
pub const AERO_REF: [f64; 3] = [-(LE_MAC + 0.25 * CBAR), 0.0, -0.9401];
/// Nominal centre of gravity of the older release (24 % MAC), ft.
pub const CG_NOMINAL: [f64; 3] = [-(LE_MAC + 0.24 * CBAR), 0.0, -0.9761];
/// Knots to feet per second.
pub const KT_TO_FPS: f64 = 1.687_81;

/// Mass properties of the (possibly damaged) aircraft.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MassProperties {
    /// Mass, slug.
    pub mass: f64,
    /// Centre of gravity, ARS ft.
    pub cg: Vector3<f64>,
    /// Inertia tensor about the CG in body axes, slug ft^2.
    pub inertia: Matrix3<f64>,
    /// Inverse of `inertia`.
    pub inertia_inv: Matrix3<f64>,
}

/// The inertia tensor from its six entries, in the GTM simulator's convention
/// `[[Ixx, -Ixy, -Ixz], [-Ixy, Iyy, -Iyz], [-Ixz, -Iyz, Izz]]` (Simulink "Form Inertia Matrix").
pub fn inertia_tensor(ixx: f64, iyy: f64, izz: f64, ixz: f64, iyz: f64, ixy: f64) -> Matrix3<f64> {
    Matrix3::new(ixx, -ixy, -ixz, -ixy, iyy, -iyz, -ixz, -iyz, izz)
}

impl MassProperties {
    /// Mass properties from weight (lb), CG (ft) and the six inertia entries
    /// `[Ixx, Iyy, Izz, Ixz, Iyz, Ixy]` (slug ft^2). `None` if the tensor is not positive definite.
    pub fn new(weight_lb: f64, cg: [f64; 3], i: [f64; 6]) -> Option<MassProperties> {
        let inertia = inertia_tensor(i[0], i[1], i[2], i[3], i[4], i[5]);
        // Positive definite: Cholesky succeeds.
        inertia.cholesky()?;
        let inertia_inv = inertia.try_inverse()?;
        Some(MassProperties {
            mass: weight_lb / G,
            cg: Vector3::from(cg),
            inertia,
            inertia_inv,
        })
    }
}

/// One JetCat P70 engine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Engine {
    /// Position, ARS ft.
    pub position: [f64; 3],
    /// Unit thrust direction in body axes.
    pub direction: [f64; 3],
}

const fn in_to_ft(x: f64) -> f64 {
    x / 12.0
}

/// Thrust direction from thrust-line pitch (nose-up positive) and yaw (nose-right positive)
/// angles in degrees.
fn direction(pitch_deg: f64, yaw_deg: f64) -> [f64; 3] {
    let (sp, cp) = pitch_deg.to_radians().sin_cos();
    let (sy, cy) = yaw_deg.to_radians().sin_cos();
    [cp * cy, cp * sy, -sp]
}

/// The two engines, left then right: positions [-51.903, -+14.20, -7.71] in and thrust-line
/// angles (pitch, yaw) L (1.98, 2.22) deg, R (1.95, -1.18) deg (`AC_baseparams_T2.m`).
pub fn engines() -> [Engine; 2] {
    [
        Engine {
            position: [in_to_ft(-51.903), in_to_ft(-14.20), in_to_ft(-7.71)],
            direction: direction(1.98, 2.22),
        },
        Engine {
            position: [in_to_ft(-51.903), in_to_ft(14.20), in_to_ft(-7.71)],
            direction: direction(1.95, -1.18),
        },
    ]
}

/// Ram drag coefficient per engine: D_ram = 0.010 qbar S (`ram_drag_coef`).
pub const RAM_DRAG_COEF: f64 = 0.010;

/// Gross thrust of one engine at throttle `t` percent, lbf.
///
/// Throttle to percent of the 123 000 RPM reference,
/// `RPM% = 3.3036e-5 T^3 - 8.35439e-3 T^2 + 1.19113 T + 31.519`, then
/// `thrust = 1.4847593e-5 RPM%^3 + 0.41266` (slx "Jetcat P70" mask `Coeff_throttle`,
/// `Coeff_thrust`). 0 % gives 0.88 lbf, 100 % gives 15.3 lbf.
pub fn thrust_lbf(t: f64) -> f64 {
    let rpm = ((3.3036e-5 * t - 8.35439e-3) * t + 1.19113) * t + 31.519;
    1.484_759_3e-5 * rpm * rpm * rpm + 0.41266
}

/// Throttle lag `(-0.1474 s + 0.7314) / (s^2 + 1.336 s + 0.7314)` (DC gain 1), in controllable
/// canonical form: `x1' = x2`, `x2' = -a0 x1 - a1 x2 + u`, `y = b0 x1 + b1 x2`.
pub mod lag {
    /// Denominator constant term.
    pub const A0: f64 = 0.7314;
    /// Denominator s term.
    pub const A1: f64 = 1.336;
    /// Numerator constant term.
    pub const B0: f64 = 0.7314;
    /// Numerator s term.
    pub const B1: f64 = -0.1474;
}

/// Actuator bandwidth: first-order servo with gain 2 pi 5 rad/s.
pub const ACTUATOR_BANDWIDTH: f64 = 2.0 * std::f64::consts::PI * 5.0;
/// Actuator rate limit, deg/s.
pub const ACTUATOR_RATE_LIMIT_DPS: f64 = 300.0;
/// Elevator position limits (min, max), deg (+ = TE down).
pub const ELEVATOR_LIMITS_DEG: (f64, f64) = (-30.0, 20.0);
/// Aileron position limits, deg.
pub const AILERON_LIMITS_DEG: (f64, f64) = (-20.0, 20.0);
/// Rudder position limits, deg.
pub const RUDDER_LIMITS_DEG: (f64, f64) = (-30.0, 30.0);
/// Throttle limits, percent.
pub const THROTTLE_LIMITS_PCT: (f64, f64) = (0.0, 100.0);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thrust_polynomial_matches_published_points() {
        // FACTS.md: 0 % -> 0.88 lbf, 40 % -> 5.06, 100 % -> 15.32.
        assert!((thrust_lbf(0.0) - 0.88).abs() < 0.01);
        assert!((thrust_lbf(40.0) - 5.06).abs() < 0.02);
        assert!((thrust_lbf(100.0) - 15.32).abs() < 0.02);
    }

    #[test]
    fn engines_sit_below_and_ahead_of_the_cg() {
        let e = engines();
        let dx = e[0].position[0] - CG_NOMINAL[0];
        let dz = e[0].position[2] - CG_NOMINAL[2];
        assert!((dx - 0.44).abs() < 0.01, "{dx}");
        assert!((dz - 0.334).abs() < 0.001, "{dz}");
    }
}
