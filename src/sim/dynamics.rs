//! Rigid-body 6-DOF equations of motion with quaternion attitude, the full inertia tensor,
//! first-order rate-limited actuators and lagged engines, over a round, non-rotating earth,
//! integrated with fixed-step RK4.
//!
//! State (see [`ix`]): geodetic latitude and longitude (rad) and altitude (ft); inertial
//! velocity in body axes u, v, w (ft/s); the body-from-NED attitude quaternion; body rates
//! p, q, r (rad/s); eight actuator positions (deg); two states per engine lag.
//! Position kinematics follow NASA's "Aircraft 6DOF" block: `lat' = V_N / (Re + h)`,
//! `lon' = V_E / ((Re + h) cos lat)`, `h' = -V_D`, Re = 6.37043246e6 m.

use nalgebra::{Matrix3, Vector3};

use super::aero::{self, Deflections, Flow};
use super::airframe::{
    self, ACTUATOR_BANDWIDTH, ACTUATOR_RATE_LIMIT_DPS, AERO_REF, AILERON_LIMITS_DEG, B, CBAR,
    ELEVATOR_LIMITS_DEG, Engine, G, KT_TO_FPS, MassProperties, RAM_DRAG_COEF, RUDDER_LIMITS_DEG, S,
    THROTTLE_LIMITS_PCT, lag,
};
use super::atmosphere::{self, M_PER_FT};
use super::damage::{DamageCase, SurfacesPresent};
use crate::telemetry::{
    Channel, N_CHANNELS, N_COMMANDS, N_KINEMATIC, Sample, ServoOutput, heading_deg,
};

/// Earth radius used by the position kinematics, ft (NASA GTM_DesignSim `init_design.m`).
pub const RE_FT: f64 = 6.370_432_46e6 / M_PER_FT;

/// Number of state variables.
pub const NX: usize = 25;

/// The state vector.
pub type State = [f64; NX];

/// Indices into the state vector.
pub mod ix {
    /// Geodetic latitude, rad.
    pub const LAT: usize = 0;
    /// Longitude, rad.
    pub const LON: usize = 1;
    /// Altitude, ft.
    pub const H: usize = 2;
    /// Inertial velocity, body x, ft/s.
    pub const U: usize = 3;
    /// Inertial velocity, body y, ft/s.
    pub const V: usize = 4;
    /// Inertial velocity, body z, ft/s.
    pub const W: usize = 5;
    /// Quaternion scalar part (body from NED).
    pub const Q0: usize = 6;
    /// Roll rate, rad/s.
    pub const P: usize = 10;
    /// Pitch rate, rad/s.
    pub const Q: usize = 11;
    /// Yaw rate, rad/s.
    pub const R: usize = 12;
    /// First actuator position (elevator LOB, LIB, RIB, ROB, aileron L, aileron R, rudder), deg.
    pub const ACT: usize = 13;
    /// Number of actuators.
    pub const N_ACT: usize = 7;
    /// First engine lag state (engine 0: x1, x2; engine 1: x1, x2).
    pub const ENG: usize = 20;
}

/// Pilot (here: trim) commands, held open loop.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Controls {
    /// Elevator command, all four segments, deg (+ = TE down).
    pub elevator_deg: f64,
    /// Aileron command, deg (+ = right TE down, left TE up: rolls left).
    pub aileron_deg: f64,
    /// Rudder command, deg (+ = TE left).
    pub rudder_deg: f64,
    /// Throttle command, both engines, percent.
    pub throttle_pct: f64,
}

impl Controls {
    /// Actuator commands after position limits, in [`ix::ACT`] order.
    pub fn actuator_commands(&self) -> [f64; ix::N_ACT] {
        let e = self
            .elevator_deg
            .clamp(ELEVATOR_LIMITS_DEG.0, ELEVATOR_LIMITS_DEG.1);
        let a = self
            .aileron_deg
            .clamp(AILERON_LIMITS_DEG.0, AILERON_LIMITS_DEG.1);
        let r = self
            .rudder_deg
            .clamp(RUDDER_LIMITS_DEG.0, RUDDER_LIMITS_DEG.1);
        [e, e, e, e, -a, a, r]
    }

    /// Throttle after its limits.
    pub fn throttle(&self) -> f64 {
        self.throttle_pct
            .clamp(THROTTLE_LIMITS_PCT.0, THROTTLE_LIMITS_PCT.1)
    }

    /// The commands as the autopilot's outputs carry them, in [`Channel::COMMANDS`] order:
    /// each surface at its percent of throw (the larger of its two limits is 100 %; + rolls
    /// right, pitches up, yaws right, ArduPilot's senses, which are the opposite of this
    /// model's trailing-edge deflections), the throttle at its percent, each on ArduPlane's
    /// default output ([`ServoOutput::ARDUPLANE`]).
    pub fn output_pwm_us(&self) -> [u16; N_COMMANDS] {
        let [e, _, _, _, _, a, r] = self.actuator_commands();
        let span = |(lo, hi): (f64, f64)| f64::max(f64::abs(lo), f64::abs(hi));
        let pct = [
            -100.0 * a / span(AILERON_LIMITS_DEG),
            -100.0 * e / span(ELEVATOR_LIMITS_DEG),
            -100.0 * r / span(RUDDER_LIMITS_DEG),
            self.throttle(),
        ];
        std::array::from_fn(|k| ServoOutput::ARDUPLANE[k].pwm_us(pct[k]))
    }

    /// The command channels a companion computer decodes from [`Controls::output_pwm_us`]:
    /// percent, to the output's microsecond.
    pub fn command_channels(&self) -> [f64; N_COMMANDS] {
        let pwm = self.output_pwm_us();
        std::array::from_fn(|k| ServoOutput::ARDUPLANE[k].percent(pwm[k]))
    }
}

/// Everything but the state that the equations of motion need.
#[derive(Debug, Clone, PartialEq)]
pub struct Aircraft {
    /// Mass, CG and inertia (changed at damage onset).
    pub mass: MassProperties,
    /// Damage whose aerodynamic increments apply (nominal before onset).
    pub damage: DamageCase,
    /// Surfaces that still work.
    pub present: SurfacesPresent,
    /// Commands.
    pub controls: Controls,
    /// Steady wind (air-mass velocity) at 1000 ft above the runway, NED ft/s.
    pub wind_ned: [f64; 3],
    /// Scale the steady wind with NASA's log-profile shear.
    pub wind_shear: bool,
    /// Turbulence (air-mass velocity) in body axes, ft/s, held over an integration step.
    pub gust_body: [f64; 3],
    /// Rotary turbulence (p, q, r gusts) in body axes, rad/s, held over an integration step:
    /// the aerodynamic rates are the body rates less these.
    pub gust_rates_body: [f64; 3],
    /// The engines.
    pub engines: [Engine; 2],
    /// Bypass actuator and engine dynamics (positions equal commands); used by trim and
    /// linearisation so that their states cannot mask a residual.
    pub ideal_actuators: bool,
}

/// Runway altitude of NASA's wind shear model, ft.
const RUNWAY_ALT_FT: f64 = 12.0;

/// NASA's MIL-spec log-profile shear gain, 1 at 1000 ft above the runway (slx "WindShear").
pub fn shear_gain(h_ft: f64) -> f64 {
    let agl = (h_ft - RUNWAY_ALT_FT).clamp(1.0, 1000.0);
    (agl / 0.15).ln() / (20.0f64 / 0.15).ln() / 1.8
}

/// What an autopilot's navigation estimate holds beside the telemetry channels.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Kinematics {
    /// Inertial (ground) velocity, NED, ft/s.
    pub v_ned_fps: [f64; 3],
    /// The steady wind (air-mass velocity, with shear) at the aircraft, NED, ft/s.
    pub wind_ned_fps: [f64; 3],
    /// What an accelerometer at the CG measures: the specific force (aerodynamic and thrust
    /// force over mass, gravity not in it), body axes, ft/s^2. The gusts are in it, through the
    /// force they make.
    pub specific_force_fps2: [f64; 3],
}

/// Steady wind as NED air-mass velocity, ft/s, from speed (kt) and the direction it blows
/// from (deg true).
pub fn wind_ned(speed_kt: f64, from_deg: f64) -> [f64; 3] {
    let (s, c) = from_deg.to_radians().sin_cos();
    [-speed_kt * KT_TO_FPS * c, -speed_kt * KT_TO_FPS * s, 0.0]
}

/// Body-to-NED direction cosine matrix of the quaternion at `x[Q0..Q0+4]`.
pub fn dcm_nb(x: &State) -> Matrix3<f64> {
    let (q0, q1, q2, q3) = (x[ix::Q0], x[ix::Q0 + 1], x[ix::Q0 + 2], x[ix::Q0 + 3]);
    Matrix3::new(
        q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3,
        2.0 * (q1 * q2 - q0 * q3),
        2.0 * (q1 * q3 + q0 * q2),
        2.0 * (q1 * q2 + q0 * q3),
        q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3,
        2.0 * (q2 * q3 - q0 * q1),
        2.0 * (q1 * q3 - q0 * q2),
        2.0 * (q2 * q3 + q0 * q1),
        q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3,
    )
}

/// Quaternion (body from NED) of the 3-2-1 Euler angles, rad.
pub fn quaternion_from_euler(phi: f64, theta: f64, psi: f64) -> [f64; 4] {
    let (sf, cf) = (0.5 * phi).sin_cos();
    let (st, ct) = (0.5 * theta).sin_cos();
    let (sp, cp) = (0.5 * psi).sin_cos();
    [
        cf * ct * cp + sf * st * sp,
        sf * ct * cp - cf * st * sp,
        cf * st * cp + sf * ct * sp,
        cf * ct * sp - sf * st * cp,
    ]
}

/// 3-2-1 Euler angles (roll, pitch, yaw), rad, of the state's quaternion; yaw in (-pi, pi].
pub fn euler(x: &State) -> [f64; 3] {
    let (q0, q1, q2, q3) = (x[ix::Q0], x[ix::Q0 + 1], x[ix::Q0 + 2], x[ix::Q0 + 3]);
    let phi = (2.0 * (q0 * q1 + q2 * q3)).atan2(1.0 - 2.0 * (q1 * q1 + q2 * q2));
    let theta = (2.0 * (q0 * q2 - q3 * q1)).clamp(-1.0, 1.0).asin();
    let psi = (2.0 * (q0 * q3 + q1 * q2)).atan2(1.0 - 2.0 * (q2 * q2 + q3 * q3));
    [phi, theta, psi]
}

/// Everything the equations of motion compute at one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eval {
    /// Time derivative of the state.
    pub dx: State,
    /// True airspeed, ft/s.
    pub tas: f64,
    /// Angle of attack, rad.
    pub alpha: f64,
    /// Sideslip, rad.
    pub beta: f64,
    /// Density ratio.
    pub sigma: f64,
    /// Non-gravitational force (aero + thrust) in body axes, lbf.
    pub force: Vector3<f64>,
    /// Total moment about the CG in body axes, ft lbf.
    pub moment: Vector3<f64>,
    /// Inertial velocity in NED, ft/s.
    pub v_ned: Vector3<f64>,
}

impl Aircraft {
    /// Air-mass velocity (steady wind with shear, plus turbulence) in body axes.
    fn air_mass_body(&self, c_nb: &Matrix3<f64>, h_ft: f64) -> Vector3<f64> {
        let k = if self.wind_shear {
            shear_gain(h_ft)
        } else {
            1.0
        };
        let w = Vector3::from(self.wind_ned) * k;
        c_nb.transpose() * w + Vector3::from(self.gust_body)
    }

    /// Actuator positions and effective throttle at state `x`.
    fn effectors(&self, x: &State) -> (Deflections, [f64; 2]) {
        let act: [f64; ix::N_ACT] = if self.ideal_actuators {
            self.controls.actuator_commands()
        } else {
            x[ix::ACT..ix::ACT + ix::N_ACT]
                .try_into()
                .unwrap_or([0.0; 7])
        };
        let thr = if self.ideal_actuators {
            [self.controls.throttle(); 2]
        } else {
            [0, 1].map(|e| {
                let (x1, x2) = (x[ix::ENG + 2 * e], x[ix::ENG + 2 * e + 1]);
                lag::B0 * x1 + lag::B1 * x2
            })
        };
        (
            Deflections {
                elevator: [act[0], act[1], act[2], act[3]],
                aileron_left: act[4],
                aileron_right: act[5],
                rudder: act[6],
            },
            thr,
        )
    }

    /// The equations of motion at state `x`.
    pub fn eval(&self, x: &State) -> Eval {
        let c_nb = dcm_nb(x);
        let h = x[ix::H];
        let v_b = Vector3::new(x[ix::U], x[ix::V], x[ix::W]);
        let omega = Vector3::new(x[ix::P], x[ix::Q], x[ix::R]);
        let v_air = v_b - self.air_mass_body(&c_nb, h);
        let tas = v_air.norm().max(1.0);
        let alpha = v_air.z.atan2(v_air.x);
        let beta = (v_air.y / tas).clamp(-1.0, 1.0).asin();
        let air = atmosphere::standard(h);
        let qbar = 0.5 * air.rho * tas * tas;

        let (defl, thr) = self.effectors(x);
        let flow = Flow {
            alpha_deg: alpha.to_degrees(),
            beta_deg: beta.to_degrees(),
            phat: (omega.x - self.gust_rates_body[0]) * B / (2.0 * tas),
            qhat: (omega.y - self.gust_rates_body[1]) * CBAR / (2.0 * tas),
            rhat: (omega.z - self.gust_rates_body[2]) * B / (2.0 * tas),
        };
        let c = aero::coefficients(&flow, &defl, self.damage, &self.present);
        let qs = qbar * S;
        let f_aero = Vector3::new(c.cx, c.cy, c.cz) * qs;
        let m_ref = Vector3::new(B * c.cl, CBAR * c.cm, B * c.cn) * qs;
        let cg = self.mass.cg;
        let mut moment = m_ref + (Vector3::from(AERO_REF) - cg).cross(&f_aero);
        let mut force = f_aero;
        for (e, t) in self.engines.iter().zip(thr) {
            let net = (airframe::thrust_lbf(t) - RAM_DRAG_COEF * qs).max(0.0);
            let f = Vector3::from(e.direction) * net;
            force += f;
            moment += (Vector3::from(e.position) - cg).cross(&f);
        }

        let g_b = c_nb.transpose() * Vector3::new(0.0, 0.0, G);
        let v_dot = force / self.mass.mass + g_b - omega.cross(&v_b);
        let i = &self.mass.inertia;
        let omega_dot = self.mass.inertia_inv * (moment - omega.cross(&(i * omega)));

        let mut dx = [0.0; NX];
        let v_ned = c_nb * v_b;
        let r = RE_FT + h;
        dx[ix::LAT] = v_ned.x / r;
        dx[ix::LON] = v_ned.y / (r * x[ix::LAT].cos());
        dx[ix::H] = -v_ned.z;
        dx[ix::U] = v_dot.x;
        dx[ix::V] = v_dot.y;
        dx[ix::W] = v_dot.z;
        let (q0, q1, q2, q3) = (x[ix::Q0], x[ix::Q0 + 1], x[ix::Q0 + 2], x[ix::Q0 + 3]);
        let (p, q, rr) = (omega.x, omega.y, omega.z);
        dx[ix::Q0] = 0.5 * (-q1 * p - q2 * q - q3 * rr);
        dx[ix::Q0 + 1] = 0.5 * (q0 * p + q2 * rr - q3 * q);
        dx[ix::Q0 + 2] = 0.5 * (q0 * q - q1 * rr + q3 * p);
        dx[ix::Q0 + 3] = 0.5 * (q0 * rr + q1 * q - q2 * p);
        dx[ix::P] = omega_dot.x;
        dx[ix::Q] = omega_dot.y;
        dx[ix::R] = omega_dot.z;
        if !self.ideal_actuators {
            let cmd = self.controls.actuator_commands();
            for (k, c) in cmd.iter().enumerate() {
                let pos = x[ix::ACT + k];
                dx[ix::ACT + k] = (ACTUATOR_BANDWIDTH * (c - pos))
                    .clamp(-ACTUATOR_RATE_LIMIT_DPS, ACTUATOR_RATE_LIMIT_DPS);
            }
            let u = self.controls.throttle();
            for e in 0..2 {
                let (x1, x2) = (x[ix::ENG + 2 * e], x[ix::ENG + 2 * e + 1]);
                dx[ix::ENG + 2 * e] = x2;
                dx[ix::ENG + 2 * e + 1] = -lag::A0 * x1 - lag::A1 * x2 + u;
            }
        }
        Eval {
            dx,
            tas,
            alpha,
            beta,
            sigma: air.sigma(),
            force,
            moment,
            v_ned,
        }
    }

    /// Actuator and engine states in equilibrium with the commands.
    pub fn settle_effectors(&self, x: &mut State) {
        let cmd = self.controls.actuator_commands();
        x[ix::ACT..ix::ACT + ix::N_ACT].copy_from_slice(&cmd);
        let u = self.controls.throttle();
        for e in 0..2 {
            x[ix::ENG + 2 * e] = u / lag::A0;
            x[ix::ENG + 2 * e + 1] = 0.0;
        }
    }

    /// One RK4 step of `dt` seconds, renormalising the quaternion afterwards.
    pub fn rk4_step(&self, x: &State, dt: f64) -> State {
        let k1 = self.eval(x).dx;
        let k2 = self.eval(&axpy(x, 0.5 * dt, &k1)).dx;
        let k3 = self.eval(&axpy(x, 0.5 * dt, &k2)).dx;
        let k4 = self.eval(&axpy(x, dt, &k3)).dx;
        let mut out = *x;
        for i in 0..NX {
            out[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        let n = (out[ix::Q0..ix::Q0 + 4].iter().map(|v| v * v).sum::<f64>()).sqrt();
        for v in &mut out[ix::Q0..ix::Q0 + 4] {
            *v /= n;
        }
        out
    }

    /// The 13 output channels at state `x`.
    pub fn sample(&self, x: &State) -> Sample {
        self.sample_and_kinematics(x).0
    }

    /// [`Aircraft::sample`] and what an autopilot's estimator knows besides: the inertial
    /// velocity and the steady wind (with shear) at the aircraft, the wind estimate it
    /// would converge to (the gusts are not in it).
    pub fn sample_and_kinematics(&self, x: &State) -> (Sample, Kinematics) {
        let e = self.eval(x);
        let k = if self.wind_shear {
            shear_gain(x[ix::H])
        } else {
            1.0
        };
        let kin = Kinematics {
            v_ned_fps: e.v_ned.into(),
            wind_ned_fps: self.wind_ned.map(|w| w * k),
            specific_force_fps2: (e.force / self.mass.mass).into(),
        };
        (self.sample_of(x, &e), kin)
    }

    fn sample_of(&self, x: &State, e: &Eval) -> Sample {
        let [phi, theta, psi] = euler(x);
        let vh = (e.v_ned.x * e.v_ned.x + e.v_ned.y * e.v_ned.y).sqrt();
        let mut s = [0.0; N_CHANNELS];
        s[Channel::Longitude.index()] = x[ix::LON].to_degrees();
        s[Channel::Latitude.index()] = x[ix::LAT].to_degrees();
        s[Channel::Altitude.index()] = x[ix::H];
        s[Channel::Eas.index()] = e.tas * e.sigma.sqrt() / KT_TO_FPS;
        s[Channel::Alpha.index()] = e.alpha.to_degrees();
        s[Channel::Beta.index()] = e.beta.to_degrees();
        s[Channel::Gamma.index()] = (-e.v_ned.z).atan2(vh).to_degrees();
        s[Channel::Roll.index()] = phi.to_degrees();
        s[Channel::Pitch.index()] = theta.to_degrees();
        s[Channel::Yaw.index()] = heading_deg(psi);
        s[Channel::P.index()] = x[ix::P].to_degrees();
        s[Channel::Q.index()] = x[ix::Q].to_degrees();
        s[Channel::R.index()] = x[ix::R].to_degrees();
        s[N_KINEMATIC..].copy_from_slice(&self.controls.command_channels());
        s
    }
}

fn axpy(x: &State, a: f64, d: &State) -> State {
    let mut out = *x;
    for i in 0..NX {
        out[i] += a * d[i];
    }
    out
}
