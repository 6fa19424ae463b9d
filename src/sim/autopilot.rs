//! A fixed-wing autopilot for the simulated GTM, after the structure of ArduPlane's
//! controllers (shared `flight/README.md`; no ArduPilot code is used):
//!
//! - **Navigation** (heading hold, the simple case of `AP_L1_Control`): the heading error over
//!   a time constant gives a lateral acceleration, which becomes a bank demand; a turn segment
//!   demands its bank directly.
//! - **Roll** (`AP_RollController`): the bank error over `roll_tau_s` gives a demanded roll
//!   rate; a rate PI with feed-forward gives the aileron.
//! - **Pitch** (`AP_PitchController`): the pitch error over `pitch_tau_s`, plus the pitch rate a
//!   level turn needs, gives a demanded pitch rate; a rate PI gives the elevator.
//! - **Yaw** (`AP_YawController`): a yaw damper on the rate left over from a coordinated turn,
//!   and a sideslip integrator, on the rudder.
//! - **Speed and height** (`AP_TECS`): the total specific energy rate error gives the throttle
//!   (PI around the trim throttle, plus the demanded rate as feed-forward); the energy balance
//!   rate error gives the pitch demand (PI around the trim pitch, plus the demanded flight-path
//!   angle).
//!
//! It runs at [`CONTROL_RATE_HZ`] on the true state (perfect sensors: the telemetry's noise is
//! the output's, not the autopilot's) through the simulator's actuator models. After damage it
//! keeps commanding every surface as before: a lost surface's command moves nothing, and the
//! integrators take up what the remaining surfaces can give, as a real autopilot does.
//!
//! The gains ([`Gains::gtm`]) were tuned on the undamaged GTM over the design space's corners
//! (light and heavy, slow and fast) by step responses in bank, altitude and airspeed:
//! `tests/sim_physics.rs` holds the hold and overshoot figures it meets.

use super::airframe::G;
use super::dynamics::{Controls, Eval, State, euler, ix};

/// Control rate, Hz (every second integration step).
pub const CONTROL_RATE_HZ: f64 = 100.0;

/// The autopilot's gains and limits. Angles in degrees, rates in deg/s, speeds in ft/s.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Gains {
    /// Heading error to lateral acceleration time constant, s.
    pub heading_tau_s: f64,
    /// Largest bank the heading hold demands, deg.
    pub heading_bank_max_deg: f64,
    /// Bank error to roll-rate demand time constant, s.
    pub roll_tau_s: f64,
    /// Largest demanded roll rate, deg/s.
    pub roll_rate_max_dps: f64,
    /// Roll-rate error to aileron, deg per deg/s.
    pub roll_p: f64,
    /// Roll-rate error integral to aileron, deg per deg.
    pub roll_i: f64,
    /// Demanded roll rate to aileron, deg per deg/s.
    pub roll_ff: f64,
    /// Pitch error to pitch-rate demand time constant, s.
    pub pitch_tau_s: f64,
    /// Largest demanded pitch rate, deg/s.
    pub pitch_rate_max_dps: f64,
    /// Pitch-rate error to elevator, deg per deg/s.
    pub pitch_p: f64,
    /// Pitch-rate error integral to elevator, deg per deg.
    pub pitch_i: f64,
    /// Yaw rate beyond the coordinated turn's to rudder, deg per deg/s.
    pub yaw_damp: f64,
    /// Sideslip integral to rudder, deg per deg s.
    pub yaw_beta_i: f64,
    /// Altitude error to climb-rate demand time constant, s.
    pub height_tau_s: f64,
    /// Airspeed error to acceleration demand time constant, s.
    pub speed_tau_s: f64,
    /// Largest demanded acceleration along the path, ft/s^2.
    pub accel_max: f64,
    /// Largest climb and sink rate demanded, ft/s.
    pub climb_max: f64,
    /// Total energy rate error (as an equivalent climb rate, ft/s) to throttle, percent.
    pub thr_p: f64,
    /// Its integral, percent per ft.
    pub thr_i: f64,
    /// Energy balance rate error (as an equivalent climb rate, ft/s) to pitch, deg per ft/s.
    pub seb_p: f64,
    /// Its integral, deg per ft.
    pub seb_i: f64,
    /// Pitch demand limits, deg.
    pub pitch_limits_deg: (f64, f64),
}

impl Gains {
    /// The gains tuned on the undamaged GTM.
    pub const fn gtm() -> Gains {
        Gains {
            heading_tau_s: 6.0,
            heading_bank_max_deg: 30.0,
            roll_tau_s: 0.5,
            roll_rate_max_dps: 40.0,
            roll_p: 0.15,
            roll_i: 0.05,
            roll_ff: 0.25,
            pitch_tau_s: 0.5,
            pitch_rate_max_dps: 20.0,
            pitch_p: 0.25,
            pitch_i: 0.4,
            yaw_damp: 0.4,
            yaw_beta_i: 0.8,
            height_tau_s: 4.0,
            speed_tau_s: 5.0,
            accel_max: 3.0,
            climb_max: 15.0,
            thr_p: 3.0,
            thr_i: 0.6,
            seb_p: 0.8,
            seb_i: 0.2,
            pitch_limits_deg: (-15.0, 20.0),
        }
    }
}

/// What the autopilot is asked to fly at one moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Demand {
    /// Bank: `Some` in a turn (deg, + right), `None` to hold [`Demand::heading_deg`].
    pub bank_deg: Option<f64>,
    /// Heading to hold when not turning, deg true.
    pub heading_deg: f64,
    /// Altitude, ft.
    pub altitude_ft: f64,
    /// Climb rate the altitude demand moves at (0 when level), ft/s.
    pub climb_fps: f64,
    /// True airspeed, ft/s.
    pub tas_fps: f64,
}

/// The autopilot's memory: integrators and the filtered acceleration.
#[derive(Debug, Clone, PartialEq)]
pub struct Autopilot {
    gains: Gains,
    trim: Controls,
    theta_trim: f64,
    roll_int: f64,
    pitch_int: f64,
    beta_int: f64,
    thr_int: f64,
    seb_int: f64,
    last_tas: Option<f64>,
    vdot: f64,
    bank_dem: f64,
}

/// Wrap an angle to (-180, 180] degrees.
fn wrap_deg(a: f64) -> f64 {
    let w = a.rem_euclid(360.0);
    if w > 180.0 { w - 360.0 } else { w }
}

impl Autopilot {
    /// An autopilot engaged at a trim: `trim` commands and pitch `theta_trim_rad`.
    pub fn new(gains: Gains, trim: Controls, theta_trim_rad: f64) -> Autopilot {
        Autopilot {
            gains,
            trim,
            theta_trim: theta_trim_rad.to_degrees(),
            roll_int: 0.0,
            pitch_int: 0.0,
            beta_int: 0.0,
            thr_int: 0.0,
            seb_int: 0.0,
            last_tas: None,
            vdot: 0.0,
            bank_dem: 0.0,
        }
    }

    /// The gains.
    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// The bank the roll loop was last asked for (the turn's, or the heading hold's), deg.
    pub fn bank_demand_deg(&self) -> f64 {
        self.bank_dem
    }

    /// One control step of `dt` seconds at state `x` (with its evaluation `e`): the commands.
    pub fn update(&mut self, dt: f64, x: &State, e: &Eval, d: &Demand) -> Controls {
        let g = &self.gains;
        let [phi, theta, psi] = euler(x).map(f64::to_degrees);
        let [p, q, r] = [x[ix::P], x[ix::Q], x[ix::R]].map(f64::to_degrees);
        let v = e.tas.max(1.0);
        let h = x[ix::H];
        let hdot = -e.v_ned.z;
        let beta = e.beta.to_degrees();
        // Acceleration along the path, filtered over 0.2 s.
        if let Some(l) = self.last_tas {
            let raw = (e.tas - l) / dt;
            self.vdot += (raw - self.vdot) * (dt / 0.2).min(1.0);
        }
        self.last_tas = Some(e.tas);

        // Navigation: bank demand.
        let bank_dem = match d.bank_deg {
            Some(b) => b,
            None => {
                let err = wrap_deg(d.heading_deg - psi).to_radians();
                let a_lat = v * err / g.heading_tau_s;
                (a_lat / G)
                    .atan()
                    .to_degrees()
                    .clamp(-g.heading_bank_max_deg, g.heading_bank_max_deg)
            }
        };
        self.bank_dem = bank_dem;
        // Roll: bank error -> bank-rate demand -> body roll-rate demand (less what the turn's
        // yaw and pitch rates already give the bank angle) -> aileron (+ aileron rolls left).
        let phi_dot_dem =
            ((bank_dem - phi) / g.roll_tau_s).clamp(-g.roll_rate_max_dps, g.roll_rate_max_dps);
        let (sp, cp) = phi.to_radians().sin_cos();
        let p_dem = phi_dot_dem - (q * sp + r * cp) * theta.to_radians().tan();
        let p_err = p_dem - p;
        self.roll_int = (self.roll_int + g.roll_i * p_err * dt).clamp(-25.0, 25.0);
        let aileron =
            self.trim.aileron_deg - (g.roll_p * p_err + g.roll_ff * p_dem + self.roll_int);

        // Speed and height (TECS): specific energy rates as equivalent climb rates, ft/s.
        let hdot_dem =
            (d.climb_fps + (d.altitude_ft - h) / g.height_tau_s).clamp(-g.climb_max, g.climb_max);
        let vdot_dem = ((d.tas_fps - v) / g.speed_tau_s).clamp(-g.accel_max, g.accel_max);
        let ste_err = (hdot_dem - hdot) + v / G * (vdot_dem - self.vdot);
        let seb_err = (hdot_dem - hdot) - v / G * (vdot_dem - self.vdot);
        self.thr_int = (self.thr_int + g.thr_i * ste_err * dt).clamp(-40.0, 40.0);
        let throttle = self.trim.throttle_pct
            + g.thr_p * ste_err
            + 2.0 * (hdot_dem + v / G * vdot_dem)
            + self.thr_int;
        self.seb_int = (self.seb_int + g.seb_i * seb_err * dt).clamp(-15.0, 15.0);
        let gamma_dem = (hdot_dem / v).clamp(-1.0, 1.0).asin().to_degrees();
        let theta_dem = (self.theta_trim + gamma_dem + g.seb_p * seb_err + self.seb_int)
            .clamp(g.pitch_limits_deg.0, g.pitch_limits_deg.1);

        // Pitch: pitch error -> rate demand (+ the rate a level turn needs) -> elevator
        // (+ elevator pitches down).
        let phi_r = phi.to_radians();
        let q_turn = (G / v * phi_r.sin() * phi_r.tan()).to_degrees();
        let q_dem = ((theta_dem - theta) / g.pitch_tau_s + q_turn)
            .clamp(-g.pitch_rate_max_dps, g.pitch_rate_max_dps);
        let q_err = q_dem - q;
        self.pitch_int = (self.pitch_int + g.pitch_i * q_err * dt).clamp(-20.0, 20.0);
        let elevator = self.trim.elevator_deg - (g.pitch_p * q_err + self.pitch_int);

        // Yaw: damp the yaw rate beyond a coordinated turn's, and integrate sideslip away
        // (+ rudder yaws left; + sideslip needs yaw right).
        let r_coord = (G / v * phi_r.sin()).to_degrees() * theta.to_radians().cos();
        self.beta_int = (self.beta_int + g.yaw_beta_i * beta * dt).clamp(-15.0, 15.0);
        let rudder = self.trim.rudder_deg + g.yaw_damp * (r - r_coord) - self.beta_int;

        Controls {
            elevator_deg: elevator,
            aileron_deg: aileron,
            rudder_deg: rudder,
            throttle_pct: throttle.clamp(0.0, 100.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headings_wrap_to_the_short_way_round() {
        assert_eq!(wrap_deg(10.0 - 350.0), 20.0);
        assert_eq!(wrap_deg(350.0 - 10.0), -20.0);
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert_eq!(wrap_deg(540.0), 180.0);
    }
}
