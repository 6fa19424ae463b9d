//! Optional realism, off in the paper's protocol: Dryden turbulence and sensor noise.
//!
//! Turbulence: the Dryden low-altitude model of MIL-F-8785C (h < 1000 ft), named by W20, the
//! wind speed at 20 ft: `light` 15 kt, `moderate` 30 kt, `severe` 45 kt, or any W20 in knots.
//! sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4, scale lengths
//! L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (h in ft; shared `flight/README.md`). The
//! forming filters are `sigma sqrt(2 L / V) / (1 + (L/V) s)` for u and
//! `sigma sqrt(L / V) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2` for v and w, driven by unit
//! white noise; each has output variance sigma^2. The standard's rotary gusts come with them:
//! p_g, a first-order process of time constant 4b/(pi V) whose variance is the integral of
//! `sigma_w^2 / L_w * 0.8 (pi L_w / (4 b))^(1/3) / (1 + (4 b Omega / pi)^2)` over the spatial
//! frequency Omega; q_g = (s/V) w_g / (1 + 4b/(pi V) s) and r_g = -(s/V) v_g / (1 + 3b/(pi V) s),
//! the w and v gusts differentiated along the path (b: the GTM's span). The aerodynamic rates
//! are the body rates less these. The signs (+ for q, - for r) are one of the pairs the
//! standard's users tabulate; Etkin's frozen-field definitions give the opposite pair. The
//! spectra and variances do not depend on the choice, only the correlation of the rotary gusts
//! with the translational ones.
//!
//! NASA's GTM presets (`nasa-light`, `nasa-moderate`; shared `gtm/FACTS.md`,
//! `init_turbulence.m`): gains on the severe (45 kt) sigmas of u, v, w = 0.2, 0.2, 0.17
//! (light) and 0.4, 0.4, 0.34 (moderate), translational only. NASA's light is about 0.6 of the
//! standard's light.
//!
//! Sensor noise: Gaussian, 1-sigma values of NASA's `NoiseParams_T2.m`, optionally scaled.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::telemetry::{Channel, Sample};

/// Turbulence intensity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Intensity {
    /// No turbulence.
    #[default]
    None,
    /// MIL-F-8785C low-altitude turbulence of this W20, in tenths of a knot (light 150,
    /// moderate 300, severe 450), with the rotary gusts.
    MilSpec(u16),
    /// NASA's GTM light preset (0.2, 0.2, 0.17 of severe; translational only).
    NasaLight,
    /// NASA's GTM moderate preset (0.4, 0.4, 0.34 of severe; translational only).
    NasaModerate,
}

/// Highest W20 accepted, kt (twice the standard's severe).
pub const W20_MAX_KT: f64 = 90.0;

impl Intensity {
    /// MIL-F-8785C light: W20 = 15 kt.
    pub const LIGHT: Intensity = Intensity::MilSpec(150);
    /// MIL-F-8785C moderate: W20 = 30 kt.
    pub const MODERATE: Intensity = Intensity::MilSpec(300);
    /// MIL-F-8785C severe: W20 = 45 kt.
    pub const SEVERE: Intensity = Intensity::MilSpec(450);

    /// Name on the command line and in model cards: none, light, moderate, severe,
    /// nasa-light, nasa-moderate, or the W20 in knots.
    pub fn name(self) -> String {
        match self {
            Intensity::None => "none".into(),
            Intensity::LIGHT => "light".into(),
            Intensity::MODERATE => "moderate".into(),
            Intensity::SEVERE => "severe".into(),
            Intensity::MilSpec(t) => format!("{}", f64::from(t) / 10.0),
            Intensity::NasaLight => "nasa-light".into(),
            Intensity::NasaModerate => "nasa-moderate".into(),
        }
    }

    /// The MIL-F-8785C W20 in knots, if this is a standard intensity.
    pub fn w20_kt(self) -> Option<f64> {
        match self {
            Intensity::MilSpec(t) => Some(f64::from(t) / 10.0),
            _ => None,
        }
    }

    /// Gains of NASA's presets on the severe sigmas.
    fn nasa_gains(self) -> Option<[f64; 3]> {
        match self {
            Intensity::NasaLight => Some([0.2, 0.2, 0.17]),
            Intensity::NasaModerate => Some([0.4, 0.4, 0.34]),
            _ => None,
        }
    }
}

impl fmt::Display for Intensity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl FromStr for Intensity {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Intensity::None),
            "light" => Ok(Intensity::LIGHT),
            "moderate" => Ok(Intensity::MODERATE),
            "severe" => Ok(Intensity::SEVERE),
            "nasa-light" => Ok(Intensity::NasaLight),
            "nasa-moderate" => Ok(Intensity::NasaModerate),
            _ => match s.parse::<f64>() {
                Ok(w) if (0.05..=W20_MAX_KT).contains(&w) => {
                    Ok(Intensity::MilSpec((w * 10.0).round() as u16))
                }
                _ => Err(format!(
                    "unknown turbulence `{s}` (expected none, light, moderate, severe, nasa-light, nasa-moderate, or a W20 in kt from 0.05 to {W20_MAX_KT})"
                )),
            },
        }
    }
}

/// A Dryden gust generator.
#[derive(Debug, Clone)]
pub struct Dryden {
    intensity: Intensity,
    rng: ChaCha8Rng,
    /// u filter state.
    xu: f64,
    /// v and w filter states (two cascaded first-order lags each).
    xv: [f64; 2],
    xw: [f64; 2],
    /// p gust state (the first-order process), rad/s.
    xp: f64,
    /// w and v gusts through the rotary filters' lags, ft/s.
    wf: f64,
    vf: f64,
    /// The rotary gusts of the last step (p, q, r), rad/s.
    rates: [f64; 3],
}

/// The GTM's wing span, ft (the rotary gusts' b).
const SPAN_FT: f64 = super::airframe::B;

const KT_TO_FPS: f64 = super::airframe::KT_TO_FPS;

impl Dryden {
    /// A generator with its own seeded random stream.
    pub fn new(intensity: Intensity, seed: u64) -> Dryden {
        Dryden {
            intensity,
            rng: ChaCha8Rng::seed_from_u64(seed),
            xu: 0.0,
            xv: [0.0; 2],
            xw: [0.0; 2],
            xp: 0.0,
            wf: 0.0,
            vf: 0.0,
            rates: [0.0; 3],
        }
    }

    /// The rotary gusts (p, q, r) of the last step, rad/s, in body axes (zero but for the
    /// MIL-F-8785C intensities).
    pub fn rates(&self) -> [f64; 3] {
        self.rates
    }

    /// Advance by `dt` at true airspeed `tas` (ft/s) and altitude `h_ft`; returns the gust
    /// velocity (u, v, w) in body axes, ft/s.
    pub fn step(&mut self, dt: f64, tas: f64, h_ft: f64) -> [f64; 3] {
        let h = h_ft.clamp(10.0, 1000.0);
        let k = 0.177 + 0.000_823 * h;
        let (w20_kt, g) = match (self.intensity.w20_kt(), self.intensity.nasa_gains()) {
            (Some(w), _) => (w, [1.0; 3]),
            (None, Some(g)) => (45.0, g),
            (None, None) => return [0.0; 3],
        };
        let sigma_w = 0.1 * w20_kt * KT_TO_FPS;
        let sigma_uv = sigma_w / k.powf(0.4);
        let (lu, lw) = (h / k.powf(1.2), h);
        let v = tas.max(10.0);
        let mut n = || -> f64 {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            z / dt.sqrt()
        };
        let (nu, nv, nw) = (n(), n(), n());
        // u: first order, exact discretisation of the Markov process.
        let bu = lu / v;
        let a = (-dt / bu).exp();
        self.xu = a * self.xu + (1.0 - a) * nu;
        let u = g[0] * sigma_uv * (2.0 * bu).sqrt() * self.xu;
        let second = |x: &mut [f64; 2], b: f64, w: f64| -> f64 {
            let a = (-dt / b).exp();
            let z1_old = x[0];
            x[0] = a * x[0] + (1.0 - a) * w;
            x[1] = a * x[1] + (1.0 - a) * z1_old;
            // y = z2 + sqrt(3) b z2' with z2' = (z1 - z2) / b.
            x[1] + 3f64.sqrt() * (x[0] - x[1])
        };
        let bv = lu / v;
        let bw = lw / v;
        let yv = second(&mut self.xv, bv, nv);
        let yw = second(&mut self.xw, bw, nw);
        let gust = [
            u,
            g[1] * sigma_uv * bv.sqrt() * yv,
            g[2] * sigma_w * bw.sqrt() * yw,
        ];
        if self.intensity.w20_kt().is_some() {
            self.rotary(dt, v, lw, sigma_w, gust);
        }
        gust
    }

    /// Advance the rotary gusts by `dt` given this step's translational gusts.
    fn rotary(&mut self, dt: f64, v: f64, lw: f64, sigma_w: f64, gust: [f64; 3]) {
        use std::f64::consts::PI;
        let b = SPAN_FT;
        // p: variance of the spectrum above; a first-order process with that stationary variance.
        let tp = 4.0 * b / (PI * v);
        let var_p = sigma_w * sigma_w / lw * 0.8 * (PI * lw / (4.0 * b)).powf(1.0 / 3.0) * PI
            / (2.0 * 4.0 * b / PI);
        let np: f64 = StandardNormal.sample(&mut self.rng);
        let a = (-dt / tp).exp();
        self.xp = a * self.xp + (var_p * (1.0 - a * a)).sqrt() * np;
        // q and r: the w and v gusts through a lag, differentiated along the path.
        let tq = 4.0 * b / (PI * v);
        let tr = 3.0 * b / (PI * v);
        let aq = (-dt / tq).exp();
        let ar = (-dt / tr).exp();
        self.wf = aq * self.wf + (1.0 - aq) * gust[2];
        self.vf = ar * self.vf + (1.0 - ar) * gust[1];
        let q = (gust[2] - self.wf) / (tq * v);
        let r = -(gust[1] - self.vf) / (tr * v);
        self.rates = [self.xp, q, r];
    }
}

/// Sensor noise, 1 sigma, per channel (NASA `NoiseParams_T2.m`): alpha 0.031 deg, beta 0.033
/// deg, roll/pitch/yaw 0.02 deg, p/q/r 0.535/0.474/0.340 deg/s, baro altitude 2.36 ft, airspeed
/// 0.06 kt. Position and flight-path angle carry none.
pub fn noise_sigma(c: Channel) -> f64 {
    match c {
        Channel::Alpha => 0.031,
        Channel::Beta => 0.033,
        Channel::Roll | Channel::Pitch | Channel::Yaw => 0.02,
        Channel::P => 0.535,
        Channel::Q => 0.474,
        Channel::R => 0.340,
        Channel::Altitude => 2.36,
        Channel::Eas => 0.06,
        // The commands are the autopilot's own outputs, not measurements.
        Channel::Longitude
        | Channel::Latitude
        | Channel::Gamma
        | Channel::AileronCommand
        | Channel::ElevatorCommand
        | Channel::RudderCommand
        | Channel::ThrottleCommand => 0.0,
    }
}

/// Seeded sensor noise.
#[derive(Debug, Clone)]
pub struct SensorNoise {
    rng: ChaCha8Rng,
    scale: f64,
}

impl SensorNoise {
    /// A noise source with its own seeded stream, at `scale` times the GTM 1-sigma values.
    pub fn new(seed: u64, scale: f64) -> SensorNoise {
        SensorNoise {
            rng: ChaCha8Rng::seed_from_u64(seed),
            scale,
        }
    }

    /// Add noise to every channel of `s`.
    pub fn apply(&mut self, s: &mut Sample) {
        for c in Channel::ALL {
            let sigma = noise_sigma(c) * self.scale;
            if noise_sigma(c) > 0.0 {
                let z: f64 = StandardNormal.sample(&mut self.rng);
                s[c.index()] += sigma * z;
            }
        }
        let yaw = &mut s[Channel::Yaw.index()];
        *yaw = yaw.rem_euclid(360.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dryden_gusts_have_the_specified_intensity() {
        let mut d = Dryden::new(Intensity::NasaModerate, 3);
        let dt = 0.005;
        let n = 400_000;
        let mut sum = [0.0; 3];
        for _ in 0..n {
            let g = d.step(dt, 130.0, 800.0);
            for k in 0..3 {
                sum[k] += g[k] * g[k];
            }
        }
        let k = 0.177 + 0.000_823 * 800.0;
        let sw = 0.1 * 45.0 * KT_TO_FPS;
        let suv = sw / f64::powf(k, 0.4);
        let want = [0.4 * suv, 0.4 * suv, 0.34 * sw];
        for i in 0..3 {
            let rms = (sum[i] / n as f64).sqrt();
            // Long correlation times: 2000 s of flight still leaves sampling error.
            assert!(
                (rms / want[i] - 1.0).abs() < 0.2,
                "axis {i}: rms {rms}, want {}",
                want[i]
            );
        }
        let mut none = Dryden::new(Intensity::None, 3);
        assert_eq!(none.step(dt, 130.0, 800.0), [0.0; 3]);
    }

    /// MIL-F-8785C moderate (W20 = 30 kt): the translational gusts at the standard's sigmas, and
    /// the p gust at the sigma of its spectrum (checked against the closed form
    /// sigma_p^2 = sigma_w^2 0.8 (pi L_w / 4b)^(1/3) pi^2 / (8 b L_w)); q and r gusts exist and
    /// are of the order of the p gust.
    #[test]
    fn mil_spec_gusts_have_the_standards_sigmas_and_rotary_components() {
        use std::f64::consts::PI;
        let mut d = Dryden::new(Intensity::MODERATE, 5);
        let (dt, v, h) = (0.005, 130.0, 800.0);
        let n = 400_000;
        let (mut sum, mut rsum) = ([0.0; 3], [0.0; 3]);
        for _ in 0..n {
            let g = d.step(dt, v, h);
            let r = d.rates();
            for k in 0..3 {
                sum[k] += g[k] * g[k];
                rsum[k] += r[k] * r[k];
            }
        }
        let rms = |s: f64| (s / n as f64).sqrt();
        let k = 0.177 + 0.000_823 * h;
        let sw = 0.1 * 30.0 * KT_TO_FPS;
        let suv = sw / f64::powf(k, 0.4);
        for (i, want) in [suv, suv, sw].into_iter().enumerate() {
            assert!(
                (rms(sum[i]) / want - 1.0).abs() < 0.2,
                "axis {i}: {} vs {want}",
                rms(sum[i])
            );
        }
        let b = SPAN_FT;
        let sp =
            (sw * sw * 0.8 * (PI * h / (4.0 * b)).powf(1.0 / 3.0) * PI * PI / (8.0 * b * h)).sqrt();
        assert!(
            (rms(rsum[0]) / sp - 1.0).abs() < 0.1,
            "p gust {} vs {sp}",
            rms(rsum[0])
        );
        for (i, s) in rsum.iter().enumerate().skip(1) {
            let r = rms(*s);
            assert!(r > 0.2 * sp && r < 5.0 * sp, "rate {i}: {r} vs p {sp}");
        }
        // NASA's presets have none.
        let mut nasa = Dryden::new(Intensity::NasaLight, 5);
        nasa.step(dt, v, h);
        assert_eq!(nasa.rates(), [0.0; 3]);
    }

    #[test]
    fn intensities_parse_by_name_or_w20_and_print_back() {
        for (s, i) in [
            ("none", Intensity::None),
            ("light", Intensity::LIGHT),
            ("moderate", Intensity::MODERATE),
            ("severe", Intensity::SEVERE),
            ("nasa-light", Intensity::NasaLight),
            ("nasa-moderate", Intensity::NasaModerate),
            ("22.5", Intensity::MilSpec(225)),
        ] {
            assert_eq!(s.parse::<Intensity>().unwrap(), i, "{s}");
            assert_eq!(i.name(), s);
        }
        assert_eq!("15".parse::<Intensity>().unwrap(), Intensity::LIGHT);
        for bad in ["gusty", "0", "0.04", "-3", "91", "NaN"] {
            let e = bad.parse::<Intensity>().unwrap_err();
            assert!(e.contains(bad) && e.contains("nasa-light"), "{e}");
        }
    }

    /// Noise at twice the GTM sigmas is the same draw doubled; at 1 the original.
    #[test]
    fn sensor_noise_scales_with_its_factor() {
        let clean = [100.0; crate::telemetry::N_CHANNELS];
        let noisy = |scale: f64| {
            let mut s = clean;
            SensorNoise::new(9, scale).apply(&mut s);
            s
        };
        let (one, two, zero) = (noisy(1.0), noisy(2.0), noisy(0.0));
        for c in Channel::ALL {
            let i = c.index();
            if c == Channel::Yaw {
                continue;
            }
            assert!(
                ((two[i] - 100.0) - 2.0 * (one[i] - 100.0)).abs() < 1e-9,
                "{c:?}"
            );
            assert_eq!(zero[i], 100.0, "{c:?}");
            assert_eq!(one[i] != 100.0, noise_sigma(c) > 0.0, "{c:?}");
        }
    }
}
