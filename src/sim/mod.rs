//! The bundled 6-DOF simulator of NASA's Generic Transport Model (AirSTAR T2, 5.5 % scale)
//! with the paper's five damage cases.
//!
//! It owns the physics ([`atmosphere`], [`aero`], [`airframe`], [`damage`], [`dynamics`]),
//! the trim ([`trim`]), the experimental design ([`design`]) and the optional realism
//! ([`turbulence`]); it produces telemetry ([`crate::telemetry::Flight`]).
//!
//! The paper's experiment ([`FlightSpec::paper`]): a level, coordinated 45-degree banked turn
//! is trimmed at the design point and flown open loop (surfaces and throttle held at trim, as
//! NASA's example 6 does); damage is inflicted instantaneously at `onset_s` (5 s) and the flight
//! runs to `duration_s` (8 s). Output: the 13 channels at 200 Hz (1601 samples for 8 s).
//!
//! Closed loop ([`FlightSpec::mission`]): the autopilot ([`autopilot`]) flies a mission
//! ([`mission`]) from a wings-level trim; [`closed_loop`] measures such flights.
//!
//! Integration: fixed-step RK4 at [`DT`] = 0.005 s, NASA's own time step. Samples are taken on
//! the integration grid; a lower output rate must divide 200 Hz.

pub mod aero;
pub mod airframe;
pub mod atmosphere;
pub mod autopilot;
pub mod closed_loop;
pub mod damage;
pub mod design;
pub mod dynamics;
pub mod mission;
pub mod signatures;
pub mod survey;
pub mod tables;
pub mod trim;
pub mod turbulence;

pub use damage::DamageCase;
pub use design::{DesignPoint, latin_hypercube};
pub use turbulence::Intensity;

use nalgebra::Vector3;

use crate::telemetry::{Flight, Sample};
use airframe::{CG_NOMINAL, KT_TO_FPS, MassProperties};
use dynamics::{Aircraft, State, ix};
use turbulence::{Dryden, SensorNoise};

/// Integration step, s (NASA GTM_DesignSim `Timestep = 1/200`).
pub const DT: f64 = 0.005;
/// Integration rate, Hz.
pub const SIM_RATE_HZ: f64 = 200.0;
/// Integration steps per autopilot step ([`autopilot::CONTROL_RATE_HZ`]).
const CONTROL_EVERY: u64 = (SIM_RATE_HZ / autopilot::CONTROL_RATE_HZ) as u64;
/// Longest flight accepted, s.
pub const MAX_DURATION_S: f64 = 24.0 * 3600.0;

/// Where the flight starts.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Origin {
    /// Latitude, deg north.
    pub latitude_deg: f64,
    /// Longitude, deg east.
    pub longitude_deg: f64,
    /// Initial heading, deg true.
    pub heading_deg: f64,
}

impl Default for Origin {
    /// NASA Wallops Flight Facility, heading east (NASA `init_design.m`).
    fn default() -> Origin {
        Origin {
            latitude_deg: 37.827_927,
            longitude_deg: -75.494_062,
            heading_deg: 90.0,
        }
    }
}

/// One simulated flight.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSpec {
    /// The design point (the paper's 12 inputs).
    pub design: DesignPoint,
    /// Damage inflicted at `onset_s` ([`DamageCase::Nominal`]: none).
    pub damage: DamageCase,
    /// Damage onset, s from the start (rounded to the integration step).
    pub onset_s: f64,
    /// Flight length, s.
    pub duration_s: f64,
    /// Output rate, Hz; must divide 200.
    pub rate_hz: f64,
    /// Bank angle of the turn, deg.
    pub bank_deg: f64,
    /// Turbulence.
    pub turbulence: Intensity,
    /// Add sensor noise to the output.
    pub sensor_noise: bool,
    /// Sensor noise as a multiple of the GTM 1-sigma values (with `sensor_noise`; 0 to 5).
    pub noise_scale: f64,
    /// Seed of the turbulence and sensor-noise streams.
    pub noise_seed: u64,
    /// Start position and heading.
    pub origin: Origin,
    /// Closed loop: the autopilot flies this mission from a wings-level trim at the mission's
    /// first airspeed and the design's altitude ([`autopilot`], [`mission`]); `bank_deg` is
    /// then unused. `None`: the paper's open-loop turn at `bank_deg`, surfaces held at trim.
    pub mission: Option<mission::Mission>,
}

impl FlightSpec {
    /// The paper's protocol at `design`: 45-degree turn, onset 5 s, 8 s, 200 Hz, no
    /// turbulence or noise.
    pub fn paper(design: DesignPoint, damage: DamageCase) -> FlightSpec {
        FlightSpec {
            design,
            damage,
            onset_s: 5.0,
            duration_s: 8.0,
            rate_hz: SIM_RATE_HZ,
            bank_deg: 45.0,
            turbulence: Intensity::None,
            sensor_noise: false,
            noise_scale: 1.0,
            noise_seed: 0,
            origin: Origin::default(),
            mission: None,
        }
    }

    /// The closed-loop flight of `seed` (what `damage-monitor sim --scenario closed-loop --seed
    /// SEED` flies): the design point, its autopilot's mission, the sensor noise and the gusts
    /// are all drawn from `seed`; still air, no noise, 200 Hz until the caller sets them. A
    /// duration out of range gets no mission, and [`simulate`] refuses it.
    ///
    /// # Errors
    /// [`SimError`] if the design point does not trim (the mission's speed floor).
    pub fn closed_loop(
        seed: u64,
        damage: DamageCase,
        duration_s: f64,
        onset_s: f64,
    ) -> Result<FlightSpec, SimError> {
        let design = DesignPoint::from_seed(seed);
        let mut spec = FlightSpec::paper(design, damage);
        spec.duration_s = duration_s;
        spec.onset_s = onset_s;
        spec.noise_seed = seed;
        if duration_s.is_finite() && duration_s > 0.0 && duration_s <= MAX_DURATION_S {
            spec.mission = Some(mission::Mission::generate(
                seed,
                duration_s,
                design.altitude_ft,
                design.airspeed_kt,
                min_level_tas_kt(&design)?,
            ));
        }
        Ok(spec)
    }

    /// Number of output samples.
    pub fn n_samples(&self) -> usize {
        (self.duration_s * self.rate_hz + 1e-9).floor() as usize + 1
    }
}

/// Why a flight cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// A parameter is out of range.
    #[error("{0}")]
    Invalid(String),
    /// The design point is not physical.
    #[error(transparent)]
    Design(#[from] design::DesignError),
    /// No trim exists.
    #[error("cannot trim the turn: {0}")]
    Trim(#[from] trim::TrimError),
}

/// How the design point was flown: the trim and what it changed.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrimReport {
    /// True airspeed asked for by the design (closed loop: by the mission's first segment), kt.
    pub design_tas_kt: f64,
    /// True airspeed flown, kt (higher than the design's when the turn needs alpha above
    /// [`trim::ALPHA_TRIM_MAX_DEG`] at the design's airspeed).
    pub tas_kt: f64,
    /// Trim angle of attack, deg.
    pub alpha_deg: f64,
    /// Initial angle of attack (trim plus the design's offset), deg.
    pub alpha0_deg: f64,
    /// Trim pitch angle, deg.
    pub theta_deg: f64,
    /// Elevator, deg.
    pub elevator_deg: f64,
    /// Aileron, deg.
    pub aileron_deg: f64,
    /// Rudder, deg.
    pub rudder_deg: f64,
    /// Throttle, percent.
    pub throttle_pct: f64,
    /// Turn rate, deg/s.
    pub turn_rate_dps: f64,
    /// Largest unbalanced force (lbf) or moment (ft lbf) left by the trim.
    pub residual_max: f64,
}

/// The undamaged aircraft of a design point, controls at zero, steady wind with shear.
///
/// # Errors
/// [`SimError::Design`] if the design point is not physical.
pub fn aircraft_for(d: &DesignPoint) -> Result<Aircraft, SimError> {
    Ok(Aircraft {
        mass: d.validate()?,
        damage: DamageCase::Nominal,
        present: damage::SurfacesPresent::ALL,
        controls: dynamics::Controls::default(),
        wind_ned: dynamics::wind_ned(d.wind_speed_kt, d.wind_direction_deg),
        wind_shear: true,
        gust_body: [0.0; 3],
        gust_rates_body: [0.0; 3],
        engines: airframe::engines(),
        ideal_actuators: false,
    })
}

/// The lowest true airspeed at which the design point's undamaged aircraft trims in level,
/// wings-level flight at the trim's highest alpha ([`trim::ALPHA_TRIM_MAX_DEG`]), kt: the
/// speed floor of a mission ([`mission::min_tas_kt`]).
///
/// # Errors
/// [`SimError`] if the design point is not physical or does not trim.
pub fn min_level_tas_kt(d: &DesignPoint) -> Result<f64, SimError> {
    let template = aircraft_for(d)?;
    let t = trim::trim(
        &template,
        &trim::TrimTarget {
            altitude_ft: d.altitude_ft,
            bank: 0.0,
            gamma: 0.0,
            heading: 0.0,
            hold: trim::Hold::Alpha(trim::ALPHA_TRIM_MAX_DEG.to_radians()),
        },
    )?;
    Ok(t.tas / KT_TO_FPS)
}

/// A flight being computed, one sample at a time (used by [`simulate`] and by live streaming).
#[derive(Debug, Clone)]
pub struct Simulator {
    spec: FlightSpec,
    aircraft: Aircraft,
    state: State,
    step: u64,
    onset_step: u64,
    steps_per_sample: u64,
    damaged: bool,
    samples_left: usize,
    dryden: Dryden,
    noise: Option<SensorNoise>,
    /// What the estimator knew at the last sample.
    kinematics: dynamics::Kinematics,
    report: TrimReport,
    autopilot: Option<(autopilot::Autopilot, mission::MissionRunner)>,
    demand: Option<autopilot::Demand>,
}

impl Simulator {
    /// Trim the design point and place the aircraft.
    ///
    /// # Errors
    /// [`SimError`] naming the problem: a non-finite or out-of-range parameter, an onset after
    /// the end, an output rate that does not divide 200 Hz, an unphysical design point, or a turn
    /// that cannot be trimmed.
    pub fn new(spec: &FlightSpec) -> Result<Simulator, SimError> {
        let bad = |m: String| Err(SimError::Invalid(m));
        if !spec.duration_s.is_finite() || spec.duration_s <= 0.0 {
            return bad(format!(
                "duration must be a positive number of seconds, got {}",
                spec.duration_s
            ));
        }
        if spec.duration_s > MAX_DURATION_S {
            return bad(format!(
                "duration {} s exceeds the maximum of {MAX_DURATION_S} s",
                spec.duration_s
            ));
        }
        if !spec.onset_s.is_finite() || spec.onset_s < 0.0 {
            return bad(format!(
                "onset must be a non-negative number of seconds, got {}",
                spec.onset_s
            ));
        }
        if spec.damage != DamageCase::Nominal && spec.onset_s > spec.duration_s {
            return bad(format!(
                "onset {} s is after the end of the {} s flight",
                spec.onset_s, spec.duration_s
            ));
        }
        let ratio = SIM_RATE_HZ / spec.rate_hz;
        if !spec.rate_hz.is_finite() || spec.rate_hz <= 0.0 || (ratio - ratio.round()).abs() > 1e-9
        {
            return bad(format!(
                "output rate {} Hz must divide {SIM_RATE_HZ} Hz",
                spec.rate_hz
            ));
        }
        if !(spec.noise_scale.is_finite() && (0.0..=5.0).contains(&spec.noise_scale)) {
            return bad(format!(
                "noise scale must be 0 to 5 times the GTM sensor noise, got {}",
                spec.noise_scale
            ));
        }
        if !spec.bank_deg.is_finite() || spec.bank_deg.abs() > 60.0 {
            return bad(format!(
                "bank must be within +-60 deg, got {}",
                spec.bank_deg
            ));
        }
        let o = &spec.origin;
        if !(o.latitude_deg.abs() < 85.0
            && o.longitude_deg.abs() <= 180.0
            && o.heading_deg.is_finite())
        {
            return bad(format!("origin {o:?} is not a valid position"));
        }
        let template = aircraft_for(&spec.design)?;
        let d = &spec.design;
        let bank = if spec.mission.is_some() {
            0.0
        } else {
            spec.bank_deg.to_radians()
        };
        // Closed loop, the mission's first airspeed (a mission starts where it was drawn).
        let tas_kt = match &spec.mission {
            Some(m) => m.segments.first().map_or(d.airspeed_kt, |s| s.tas_kt),
            None => d.airspeed_kt,
        };
        let t = trim::trim_turn(
            &template,
            d.altitude_ft,
            bank,
            o.heading_deg.to_radians(),
            tas_kt * KT_TO_FPS,
        )?;
        let mut aircraft = template;
        aircraft.controls = t.controls;
        let mut x = t.state;
        aircraft.settle_effectors(&mut x);
        x[ix::LAT] = o.latitude_deg.to_radians();
        x[ix::LON] = o.longitude_deg.to_radians();
        // The design's alpha as an offset from the trim: rotate the air-relative velocity in
        // the body x-z plane at constant speed and attitude.
        let alpha0 = t.alpha + (d.alpha_deg - design::ALPHA_IC_NOMINAL_DEG).to_radians();
        x[ix::U] = t.tas * alpha0.cos();
        x[ix::W] = t.tas * alpha0.sin();
        // Inertial velocity = air-relative + steady wind.
        let c_nb = dynamics::dcm_nb(&x);
        let shear = dynamics::shear_gain(d.altitude_ft);
        let wind_b = c_nb.transpose() * (Vector3::from(aircraft.wind_ned) * shear);
        x[ix::U] += wind_b.x;
        x[ix::V] += wind_b.y;
        x[ix::W] += wind_b.z;

        let residual_max = t.residual.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let report = TrimReport {
            design_tas_kt: tas_kt,
            tas_kt: t.tas / KT_TO_FPS,
            alpha_deg: t.alpha.to_degrees(),
            alpha0_deg: alpha0.to_degrees(),
            theta_deg: t.theta.to_degrees(),
            elevator_deg: t.controls.elevator_deg,
            aileron_deg: t.controls.aileron_deg,
            rudder_deg: t.controls.rudder_deg,
            throttle_pct: t.controls.throttle_pct,
            turn_rate_dps: t.turn_rate.to_degrees(),
            residual_max,
        };
        let seed = spec.noise_seed;
        let autopilot = spec.mission.clone().map(|m| {
            (
                autopilot::Autopilot::new(autopilot::Gains::gtm(), t.controls, t.theta),
                mission::MissionRunner::new(m, d.altitude_ft, o.heading_deg),
            )
        });
        Ok(Simulator {
            spec: spec.clone(),
            aircraft,
            state: x,
            step: 0,
            onset_step: (spec.onset_s / DT).round() as u64,
            steps_per_sample: ratio.round() as u64,
            damaged: false,
            samples_left: spec.n_samples(),
            dryden: Dryden::new(spec.turbulence, seed ^ 0x7475_7262_756c_656e),
            kinematics: dynamics::Kinematics::default(),
            noise: spec
                .sensor_noise
                .then(|| SensorNoise::new(seed ^ 0x6e6f_6973_6520_2020, spec.noise_scale)),
            report,
            autopilot,
            demand: None,
        })
    }

    /// The trim the flight started from.
    pub fn trim_report(&self) -> &TrimReport {
        &self.report
    }

    /// The flight's specification.
    pub fn spec(&self) -> &FlightSpec {
        &self.spec
    }

    /// Current time, s.
    pub fn time_s(&self) -> f64 {
        self.step as f64 * DT
    }

    /// Current state.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Current aircraft (mass properties, damage, commands).
    pub fn aircraft(&self) -> &Aircraft {
        &self.aircraft
    }

    /// The autopilot's current segment, if flying a mission.
    pub fn mission_segment(&self) -> Option<usize> {
        self.autopilot.as_ref().map(|(_, r)| r.segment())
    }

    /// What the mission demands now (`None` open loop, and before the first control step).
    pub fn demand(&self) -> Option<autopilot::Demand> {
        self.demand
    }

    /// The commands the aircraft flies now (the trim's, open loop; the autopilot's, closed).
    pub fn controls(&self) -> &dynamics::Controls {
        &self.aircraft.controls
    }

    /// The bank the autopilot's roll loop was last asked for, deg (`None` open loop).
    pub fn bank_demand_deg(&self) -> Option<f64> {
        self.autopilot.as_ref().map(|(ap, _)| ap.bank_demand_deg())
    }

    /// Whether the damage has been inflicted.
    pub fn damaged(&self) -> bool {
        self.damaged
    }

    fn inflict_damage(&mut self) {
        let case = self.spec.damage;
        let inc = case.mass_increment();
        let d = &self.spec.design;
        let cg_shift = Vector3::from(inc.cg_in) / 12.0;
        let cg = Vector3::from(CG_NOMINAL) + cg_shift;
        let i = [d.ixx, d.iyy, d.izz, d.ixz, d.iyz, d.ixy];
        let mut j = [0.0; 6];
        for k in 0..6 {
            j[k] = i[k] + inc.inertia[k];
        }
        if let Some(m) = MassProperties::new(d.weight_lb + inc.weight_lb, cg.into(), j) {
            self.aircraft.mass = m;
        }
        // The state's velocity is that of the CG: move it to the new CG (v + omega x dr).
        let omega = Vector3::new(self.state[ix::P], self.state[ix::Q], self.state[ix::R]);
        let dv = omega.cross(&cg_shift);
        self.state[ix::U] += dv.x;
        self.state[ix::V] += dv.y;
        self.state[ix::W] += dv.z;
        self.aircraft.damage = case;
        self.aircraft.present = case.surfaces_present();
        self.damaged = true;
    }

    /// The inertial velocity and steady wind at the last sample [`Simulator::next_sample`]
    /// gave (noise-free: the autopilot's navigation estimate).
    pub fn kinematics(&self) -> &dynamics::Kinematics {
        &self.kinematics
    }

    /// The next output sample and its time, or `None` once the flight is over.
    pub fn next_sample(&mut self) -> Option<(f64, Sample)> {
        if self.samples_left == 0 {
            return None;
        }
        if !self.damaged && self.spec.damage != DamageCase::Nominal && self.step >= self.onset_step
        {
            self.inflict_damage();
        }
        let t = self.time_s();
        let (mut s, kinematics) = self.aircraft.sample_and_kinematics(&self.state);
        self.kinematics = kinematics;
        if let Some(n) = &mut self.noise {
            n.apply(&mut s);
        }
        self.samples_left -= 1;
        if self.samples_left > 0 {
            for _ in 0..self.steps_per_sample {
                if !self.damaged
                    && self.spec.damage != DamageCase::Nominal
                    && self.step >= self.onset_step
                {
                    self.inflict_damage();
                }
                let e = self.aircraft.eval(&self.state);
                self.aircraft.gust_body = self.dryden.step(DT, e.tas, self.state[ix::H]);
                self.aircraft.gust_rates_body = self.dryden.rates();
                if let Some((ap, runner)) = &mut self.autopilot
                    && self.step.is_multiple_of(CONTROL_EVERY)
                {
                    let dt = CONTROL_EVERY as f64 * DT;
                    let psi = dynamics::euler(&self.state)[2].to_degrees();
                    let demand = runner.demand(self.step as f64 * DT, dt, psi);
                    self.aircraft.controls = ap.update(dt, &self.state, &e, &demand);
                    self.demand = Some(demand);
                }
                self.state = self.aircraft.rk4_step(&self.state, DT);
                self.step += 1;
            }
        }
        Some((t, s))
    }
}

/// What the aircraft was commanded at one output sample: the surfaces and the throttle (the
/// trim's open loop, the autopilot's closed loop), and the autopilot's bank demand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Commands {
    /// The surface and throttle commands (before a lost surface ignores its own).
    pub controls: dynamics::Controls,
    /// The bank the roll loop was asked for, deg (`None` open loop).
    pub bank_demand_deg: Option<f64>,
}

/// A simulated flight and how it was trimmed.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRun {
    /// The telemetry.
    pub flight: Flight,
    /// The commands beside each sample of the telemetry.
    pub commands: Vec<Commands>,
    /// The inertial velocity and steady wind beside each sample (what the autopilot's
    /// GLOBAL_POSITION_INT and WIND carry).
    pub kinematics: Vec<dynamics::Kinematics>,
    /// The trim.
    pub trim: TrimReport,
}

/// Simulate one flight.
///
/// # Errors
/// As [`Simulator::new`].
pub fn simulate(spec: &FlightSpec) -> Result<SimRun, SimError> {
    let mut sim = Simulator::new(spec)?;
    let mut samples = Vec::with_capacity(spec.n_samples());
    let mut commands = Vec::with_capacity(spec.n_samples());
    let mut kinematics = Vec::with_capacity(spec.n_samples());
    loop {
        // The commands in force when the sample is taken.
        let c = Commands {
            controls: *sim.controls(),
            bank_demand_deg: sim.bank_demand_deg(),
        };
        let Some((_, s)) = sim.next_sample() else {
            break;
        };
        samples.push(s);
        commands.push(c);
        kinematics.push(*sim.kinematics());
    }
    Ok(SimRun {
        commands,
        kinematics,
        flight: Flight {
            rate_hz: spec.rate_hz,
            t0_s: 0.0,
            samples,
        },
        trim: sim.report.clone(),
    })
}
