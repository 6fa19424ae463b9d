//! Optional realism, off in the paper's protocol: Dryden turbulence and sensor noise.
//!
//! Turbulence: the Dryden low-altitude model of MIL-F-8785C (translational gusts only). The
//! severe intensity uses W20 = 45 kt: sigma_w = 0.1 W20, sigma_u = sigma_v =
//! sigma_w / (0.177 + 0.000823 h)^0.4, scale lengths L_w = h, L_u = L_v =
//! h / (0.177 + 0.000823 h)^1.2 (h in ft). NASA's GTM gains on those severe values (shared
//! `gtm/FACTS.md`, `init_turbulence.m`): light u, v, w = 0.2, 0.2, 0.17; moderate 0.4, 0.4,
//! 0.34. The forming filters are `sigma sqrt(2 L / V) / (1 + (L/V) s)` for u and
//! `sigma sqrt(L / V) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2` for v and w, driven by unit
//! white noise; each has output variance sigma^2.
//!
//! Sensor noise: Gaussian, 1-sigma values of NASA's `NoiseParams_T2.m`.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::telemetry::{Channel, Sample};

/// Turbulence intensity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Intensity {
    /// No turbulence.
    #[default]
    None,
    /// Light.
    Light,
    /// Moderate.
    Moderate,
}

impl Intensity {
    /// Name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Intensity::None => "none",
            Intensity::Light => "light",
            Intensity::Moderate => "moderate",
        }
    }

    fn gains(self) -> [f64; 3] {
        match self {
            Intensity::None => [0.0; 3],
            Intensity::Light => [0.2, 0.2, 0.17],
            Intensity::Moderate => [0.4, 0.4, 0.34],
        }
    }
}

impl fmt::Display for Intensity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Intensity {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Intensity::None),
            "light" => Ok(Intensity::Light),
            "moderate" => Ok(Intensity::Moderate),
            _ => Err(format!(
                "unknown turbulence `{s}` (expected none, light or moderate)"
            )),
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
}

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
        }
    }

    /// Advance by `dt` at true airspeed `tas` (ft/s) and altitude `h_ft`; returns the gust
    /// velocity (u, v, w) in body axes, ft/s.
    pub fn step(&mut self, dt: f64, tas: f64, h_ft: f64) -> [f64; 3] {
        if self.intensity == Intensity::None {
            return [0.0; 3];
        }
        let h = h_ft.clamp(10.0, 1000.0);
        let k = 0.177 + 0.000_823 * h;
        let sigma_w = 0.1 * 45.0 * KT_TO_FPS;
        let sigma_uv = sigma_w / k.powf(0.4);
        let (lu, lw) = (h / k.powf(1.2), h);
        let g = self.intensity.gains();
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
        [
            u,
            g[1] * sigma_uv * bv.sqrt() * yv,
            g[2] * sigma_w * bw.sqrt() * yw,
        ]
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
        Channel::Longitude | Channel::Latitude | Channel::Gamma => 0.0,
    }
}

/// Seeded sensor noise.
#[derive(Debug, Clone)]
pub struct SensorNoise {
    rng: ChaCha8Rng,
}

impl SensorNoise {
    /// A noise source with its own seeded stream.
    pub fn new(seed: u64) -> SensorNoise {
        SensorNoise {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Add noise to every channel of `s`.
    pub fn apply(&mut self, s: &mut Sample) {
        for c in Channel::ALL {
            let sigma = noise_sigma(c);
            if sigma > 0.0 {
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
        let mut d = Dryden::new(Intensity::Moderate, 3);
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
}
