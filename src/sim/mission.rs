//! Missions: the seeded sequences of segments the autopilot flies ([`super::autopilot`]):
//! straight and level (with an airspeed change), turns left and right at 15-45 deg of bank,
//! climbs and descents at 2-6 deg of flight path, each 5-60 s, inside the GTM's envelope.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::airframe::KT_TO_FPS;
use super::autopilot::Demand;

/// What one segment flies.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum Maneuver {
    /// Wings level on the heading the segment starts with.
    Straight,
    /// A turn at this bank, deg (+ right, - left).
    Turn {
        /// Bank, deg.
        bank_deg: f64,
    },
    /// A climb (+) or descent (-) at this flight-path angle, deg, wings level.
    Climb {
        /// Flight-path angle, deg.
        gamma_deg: f64,
    },
}

impl Maneuver {
    /// What the aircraft is doing: `level`, `turn`, `climb` or `descent` (the segments the
    /// issue's tables break detection down by).
    pub const fn kind(&self) -> &'static str {
        match self {
            Maneuver::Straight => "level",
            Maneuver::Turn { .. } => "turn",
            Maneuver::Climb { gamma_deg } if *gamma_deg < 0.0 => "descent",
            Maneuver::Climb { .. } => "climb",
        }
    }
}

/// One segment of a mission.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Segment {
    /// How long it lasts, s.
    pub duration_s: f64,
    /// What it flies.
    pub maneuver: Maneuver,
    /// The true airspeed it holds, kt.
    pub tas_kt: f64,
}

/// A mission: segments flown one after the other; the last one holds to the end of the flight.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Mission {
    /// The segments.
    pub segments: Vec<Segment>,
}

/// Lowest and highest altitude a mission's climbs and descents keep to, ft.
pub const ALTITUDE_RANGE_FT: (f64, f64) = (300.0, 1500.0);
/// Highest airspeed a mission asks for, kt.
pub const TAS_MAX_KT: f64 = 95.0;
/// Margin over the level-flight airspeed at the trim's highest alpha that every segment keeps
/// at its bank (load factor included).
pub const SPEED_MARGIN: f64 = 1.3;

/// The lowest true airspeed to fly at `bank_deg`, kt, given the level-flight airspeed at the
/// trim's highest alpha `v_min_level_kt`.
pub fn min_tas_kt(v_min_level_kt: f64, bank_deg: f64) -> f64 {
    SPEED_MARGIN * v_min_level_kt / bank_deg.to_radians().cos().sqrt()
}

impl Mission {
    /// A seeded mission of at least `duration_s` seconds starting at `altitude_ft` and
    /// `tas_kt`, for an aircraft whose level-flight airspeed at the highest trim alpha is
    /// `v_min_level_kt`. It starts with a straight segment of at least 10 s.
    pub fn generate(
        seed: u64,
        duration_s: f64,
        altitude_ft: f64,
        tas_kt: f64,
        v_min_level_kt: f64,
    ) -> Mission {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d69_7373_696f_6e00);
        let lo_speed = min_tas_kt(v_min_level_kt, 0.0);
        let mut tas = tas_kt.clamp(lo_speed, TAS_MAX_KT.max(lo_speed));
        let mut alt = altitude_ft;
        let mut t = 0.0;
        let mut segments = vec![Segment {
            duration_s: rng.random_range(10.0..20.0),
            maneuver: Maneuver::Straight,
            tas_kt: tas,
        }];
        t += segments[0].duration_s;
        while t < duration_s {
            let mut dur: f64 = rng.random_range(5.0..60.0);
            let kind: f64 = rng.random();
            let maneuver = if kind < 0.35 {
                // Straight, perhaps at a new airspeed.
                if rng.random::<f64>() < 0.5 {
                    tas = rng.random_range(lo_speed..TAS_MAX_KT.max(lo_speed + 1.0));
                }
                Maneuver::Straight
            } else if kind < 0.7 {
                // A turn no steeper than the airspeed allows.
                let cos_max = (SPEED_MARGIN * v_min_level_kt / tas).powi(2);
                let bank_max = cos_max.min(1.0).acos().to_degrees().min(45.0);
                if bank_max < 15.0 {
                    Maneuver::Straight
                } else {
                    let b = rng.random_range(15.0..=bank_max);
                    let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
                    Maneuver::Turn { bank_deg: side * b }
                }
            } else {
                // A climb or descent that stays inside the altitude range.
                let gamma: f64 = rng.random_range(2.0..6.0);
                let up = if alt < 500.0 {
                    true
                } else if alt > 1300.0 {
                    false
                } else {
                    rng.random::<bool>()
                };
                let rate = tas * KT_TO_FPS * gamma.to_radians().sin();
                let room = if up {
                    ALTITUDE_RANGE_FT.1 - 100.0 - alt
                } else {
                    alt - ALTITUDE_RANGE_FT.0 - 100.0
                };
                dur = dur.min(room / rate);
                if dur < 5.0 {
                    dur = rng.random_range(5.0..30.0);
                    Maneuver::Straight
                } else {
                    alt += if up { rate * dur } else { -rate * dur };
                    Maneuver::Climb {
                        gamma_deg: if up { gamma } else { -gamma },
                    }
                }
            };
            segments.push(Segment {
                duration_s: dur,
                maneuver,
                tas_kt: tas,
            });
            t += dur;
        }
        Mission { segments }
    }

    /// The segment flown at time `t_s` and the time it started, s.
    pub fn segment_at(&self, t_s: f64) -> (usize, f64) {
        let mut start = 0.0;
        for (i, s) in self.segments.iter().enumerate() {
            if t_s < start + s.duration_s || i + 1 == self.segments.len() {
                return (i, start);
            }
            start += s.duration_s;
        }
        (0, 0.0)
    }
}

/// A mission being flown: the demands it makes as time runs, from the altitude and heading
/// the aircraft had when each segment began.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionRunner {
    mission: Mission,
    segment: usize,
    altitude_ft: f64,
    heading_deg: f64,
}

impl MissionRunner {
    /// Start `mission` at `altitude_ft` on `heading_deg`.
    pub fn new(mission: Mission, altitude_ft: f64, heading_deg: f64) -> MissionRunner {
        MissionRunner {
            mission,
            segment: 0,
            altitude_ft,
            heading_deg,
        }
    }

    /// The mission.
    pub fn mission(&self) -> &Mission {
        &self.mission
    }

    /// The index of the segment flown now.
    pub fn segment(&self) -> usize {
        self.segment
    }

    /// The demand at time `t_s` after `dt` s more of the mission, the aircraft now on
    /// `heading_deg`. A turn's heading demand follows the aircraft, so that the heading it
    /// ends on is held; a climb's altitude demand moves at its rate.
    pub fn demand(&mut self, t_s: f64, dt: f64, heading_deg: f64) -> Demand {
        let (i, _) = self.mission.segment_at(t_s);
        self.segment = i;
        let s = self.mission.segments[i];
        let tas = s.tas_kt * KT_TO_FPS;
        let (bank, climb) = match s.maneuver {
            Maneuver::Straight => (None, 0.0),
            Maneuver::Turn { bank_deg } => {
                self.heading_deg = heading_deg;
                (Some(bank_deg), 0.0)
            }
            Maneuver::Climb { gamma_deg } => (None, tas * gamma_deg.to_radians().sin()),
        };
        self.altitude_ft += climb * dt;
        Demand {
            bank_deg: bank,
            heading_deg: self.heading_deg,
            altitude_ft: self.altitude_ft,
            climb_fps: climb,
            tas_fps: tas,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_are_named_by_what_the_aircraft_does() {
        assert_eq!(Maneuver::Straight.kind(), "level");
        assert_eq!(Maneuver::Turn { bank_deg: -30.0 }.kind(), "turn");
        assert_eq!(Maneuver::Climb { gamma_deg: 3.0 }.kind(), "climb");
        assert_eq!(Maneuver::Climb { gamma_deg: -2.0 }.kind(), "descent");
    }

    #[test]
    fn missions_are_seeded_cover_the_flight_and_keep_to_the_envelope() {
        let m = Mission::generate(7, 1800.0, 800.0, 70.0, 50.0);
        assert_eq!(m, Mission::generate(7, 1800.0, 800.0, 70.0, 50.0));
        assert_ne!(m, Mission::generate(8, 1800.0, 800.0, 70.0, 50.0));
        let total: f64 = m.segments.iter().map(|s| s.duration_s).sum();
        assert!(total >= 1800.0, "{total}");
        let mut alt = 800.0;
        let (mut left, mut right, mut up, mut down) = (0, 0, 0, 0);
        for s in &m.segments {
            assert!((5.0..=60.0).contains(&s.duration_s), "{s:?}");
            assert!(
                s.tas_kt >= min_tas_kt(50.0, 0.0) - 1e-9 && s.tas_kt <= TAS_MAX_KT,
                "{s:?}"
            );
            match s.maneuver {
                Maneuver::Turn { bank_deg } => {
                    assert!((15.0..=45.0).contains(&bank_deg.abs()), "{s:?}");
                    assert!(s.tas_kt >= min_tas_kt(50.0, bank_deg) - 1e-9, "{s:?}");
                    if bank_deg > 0.0 {
                        right += 1
                    } else {
                        left += 1
                    }
                }
                Maneuver::Climb { gamma_deg } => {
                    assert!((2.0..6.0).contains(&gamma_deg.abs()), "{s:?}");
                    alt += s.tas_kt * KT_TO_FPS * gamma_deg.to_radians().sin() * s.duration_s;
                    if gamma_deg > 0.0 { up += 1 } else { down += 1 }
                }
                Maneuver::Straight => {}
            }
            assert!(
                (ALTITUDE_RANGE_FT.0..=ALTITUDE_RANGE_FT.1).contains(&alt),
                "{alt} after {s:?}"
            );
        }
        assert!(left > 0 && right > 0 && up > 0 && down > 0, "{m:?}");
    }
}
