//! The air gate: a model of two members, one for calm air and one for rough, and the measure
//! that chooses between them window by window.
//!
//! One forest trained over every air loses what each air alone can show: in still air the
//! autopilot hardly moves the rudder, so a window with a dead rudder looks like a live one and
//! the forest learns to split such windows between the two classes; to hold its false alarms
//! there the rule must then hold the rudder high in every air, and the rudder's loss, which gusts
//! make visible, goes undetected in rough air too. A gated model keeps a member for each air,
//! each with its own basis, forest, rule and envelope, and scores every window with one of
//! them.
//!
//! The measure is the autopilot's own work against the air: the root mean square of the
//! sample-to-sample change of one command channel over the window (the elevator's, by default:
//! the pitch loop answers every vertical gust), in the channel's unit per sample on the model's
//! grid. In still air it is near zero, and it grows with the gust intensity; a damage changes
//! it far less than the air does, and only after the damage is already visible. The choice has
//! hysteresis: the rough member takes over when the measure rises above [`Gate::rise`] and
//! hands back when it falls below [`Gate::fall`], so that air near the boundary does not flap
//! between the two. The first window after a break (a gap, a time jump) chooses by
//! [`Gate::rise`]. The scorer restarts the rule's and the envelope's streaks when the member
//! changes, since the two members' counts do not add.

use serde::{Deserialize, Serialize};

use crate::telemetry::{Channel, Sample};

/// The calm-air member (the model itself).
pub const CALM: u8 = 0;
/// The rough-air member.
pub const ROUGH: u8 = 1;

/// How a gated model chooses its member.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gate {
    /// Index of the channel measured ([`Channel::index`]; a command channel).
    pub channel: u8,
    /// The rough member takes over above this measure (channel unit per sample).
    pub rise: f32,
    /// And hands back below this one (at most `rise`).
    pub fall: f32,
}

impl Gate {
    /// The channel measured, if the index names one.
    pub fn channel(&self) -> Option<Channel> {
        Channel::ALL.get(usize::from(self.channel)).copied()
    }

    /// The window's measure: the root mean square of the channel's sample-to-sample change
    /// (0 for a window of fewer than two samples). Allocation-free.
    pub fn activity(&self, window: &[Sample]) -> f32 {
        let c = usize::from(self.channel);
        let mut sum = 0.0f64;
        for pair in window.windows(2) {
            let d = pair[1][c] - pair[0][c];
            sum += d * d;
        }
        let n = window.len().saturating_sub(1);
        if n == 0 {
            0.0
        } else {
            (sum / n as f64).sqrt() as f32
        }
    }

    /// The member for a window of measure `activity`, after `current` (`None`: the first
    /// window since a break). A measure that is not a number keeps the current member (the
    /// calm one at the start).
    pub fn choose(&self, current: Option<u8>, activity: f32) -> u8 {
        if activity.is_nan() {
            return current.unwrap_or(CALM);
        }
        match current {
            Some(ROUGH) if activity >= self.fall => ROUGH,
            Some(ROUGH) => CALM,
            _ if activity > self.rise => ROUGH,
            _ => CALM,
        }
    }

    /// What is wrong with the gate, if anything.
    pub fn problem(&self) -> Option<String> {
        match self.channel() {
            None => Some(format!("gate channel index {}", self.channel)),
            Some(c) if !Channel::COMMANDS.contains(&c) => Some(format!(
                "gate channel {} is not one of the autopilot's commands",
                c.name()
            )),
            Some(_)
                if !(self.rise.is_finite()
                    && self.fall.is_finite()
                    && self.fall >= 0.0
                    && self.fall <= self.rise) =>
            {
                Some(format!(
                    "gate thresholds rise {} and fall {}: need 0 <= fall <= rise, both finite",
                    self.rise, self.fall
                ))
            }
            Some(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telemetry::N_CHANNELS;

    fn gate() -> Gate {
        Gate {
            channel: Channel::ElevatorCommand.index() as u8,
            rise: 3.0,
            fall: 2.5,
        }
    }

    #[test]
    fn the_measure_is_the_rms_of_the_channels_change() {
        let g = gate();
        let c = Channel::ElevatorCommand.index();
        let mut w = vec![[0.0; N_CHANNELS]; 5];
        for (i, s) in w.iter_mut().enumerate() {
            // 0, 2, 0, 2, 0: every change is 2.
            s[c] = if i % 2 == 0 { 0.0 } else { 2.0 };
            // Another channel moving does not count.
            s[Channel::P.index()] = i as f64 * 100.0;
        }
        assert!((g.activity(&w) - 2.0).abs() < 1e-6);
        assert_eq!(g.activity(&w[..1]), 0.0);
    }

    #[test]
    fn the_choice_has_hysteresis() {
        let g = gate();
        assert_eq!(g.choose(None, 2.9), CALM);
        assert_eq!(g.choose(None, 3.1), ROUGH);
        assert_eq!(g.choose(Some(CALM), 2.9), CALM);
        assert_eq!(g.choose(Some(CALM), 3.1), ROUGH);
        // Between the thresholds the member stays.
        assert_eq!(g.choose(Some(ROUGH), 2.6), ROUGH);
        assert_eq!(g.choose(Some(CALM), 2.6), CALM);
        assert_eq!(g.choose(Some(ROUGH), 2.4), CALM);
        assert_eq!(g.choose(Some(ROUGH), f32::NAN), ROUGH);
        assert_eq!(g.choose(None, f32::NAN), CALM);
    }

    #[test]
    fn a_gate_on_a_kinematic_channel_or_with_crossed_thresholds_is_refused() {
        assert_eq!(gate().problem(), None);
        let mut g = gate();
        g.channel = Channel::Q.index() as u8;
        assert!(
            g.problem()
                .unwrap()
                .contains("not one of the autopilot's commands")
        );
        let mut g = gate();
        g.fall = 3.5;
        assert!(g.problem().unwrap().contains("fall <= rise"));
        let mut g = gate();
        g.channel = 200;
        assert!(g.problem().is_some());
    }
}
