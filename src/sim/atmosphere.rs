//! The 1976 US standard atmosphere, first layer (sea level to 11 km), in the simulator's
//! British units.
//!
//! Source: US Standard Atmosphere 1976; NASA GTM_DesignSim v1308 uses the same layer (`atmos76`
//! block, rho_SL 0.0023769 slug/ft^3, p_SL 2116.22 psf, T_SL 288.15 K).

/// Metres per foot.
pub const M_PER_FT: f64 = 0.3048;
/// Sea-level density, slug/ft^3.
pub const RHO_SL: f64 = 0.002_376_9;
/// Sea-level temperature, K.
pub const T_SL_K: f64 = 288.15;
/// Sea-level pressure, Pa.
pub const P_SL_PA: f64 = 101_325.0;
/// Temperature lapse rate of the first layer, K/m.
pub const LAPSE_K_PER_M: f64 = 0.0065;
/// Exponent g0 M / (R* L) of the first layer.
const PRESSURE_EXPONENT: f64 = 5.255_877;
/// Specific gas constant of air, J/(kg K).
const R_AIR: f64 = 287.052_87;
/// kg/m^3 to slug/ft^3.
const KGM3_TO_SLUGFT3: f64 = 0.001_940_32;

/// Air properties at one altitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Air {
    /// Density, slug/ft^3.
    pub rho: f64,
    /// Temperature, K.
    pub temperature_k: f64,
    /// Static pressure, Pa.
    pub pressure_pa: f64,
}

impl Air {
    /// Density ratio rho / rho_SL (sigma), so that EAS = TAS * sqrt(sigma).
    pub fn sigma(&self) -> f64 {
        self.rho / RHO_SL
    }
}

/// Standard-atmosphere air at geopotential altitude `h_ft` (clamped to the first layer, -2 km
/// to 11 km).
pub fn standard(h_ft: f64) -> Air {
    let h_m = (h_ft * M_PER_FT).clamp(-2_000.0, 11_000.0);
    let t = T_SL_K - LAPSE_K_PER_M * h_m;
    let p = P_SL_PA * (t / T_SL_K).powf(PRESSURE_EXPONENT);
    let rho = p / (R_AIR * t) * KGM3_TO_SLUGFT3;
    Air {
        rho,
        temperature_k: t,
        pressure_pa: p,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sea_level_and_1000_ft_match_the_standard() {
        let sl = standard(0.0);
        assert!((sl.rho - RHO_SL).abs() < 1e-7, "{}", sl.rho);
        // 1976 standard at 1000 ft: 0.0023081 slug/ft^3, 286.17 K.
        let a = standard(1000.0);
        assert!((a.rho - 0.002_308_1).abs() < 2e-7, "{}", a.rho);
        assert!((a.temperature_k - 286.169).abs() < 0.01);
    }
}
