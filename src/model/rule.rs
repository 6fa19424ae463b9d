//! The learned alert rule (paper section 3.2): a damage class is declared when its probability
//! has exceeded the threshold for the required number of consecutive ticks.
//!
//! The rule is a tiny state machine over one probability vector per tick; the daemon, the
//! evaluation and the threshold search all run this code.

use serde::{Deserialize, Serialize};

/// Index of the nominal class; every other class is a damage class.
pub const NOMINAL: usize = 0;

/// The rule's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rule {
    /// A damage class counts at a tick when its probability is strictly above this.
    pub probability: f32,
    /// Consecutive ticks needed (the paper: 2, i.e. 0.1 s at 20 Hz).
    pub steps: u32,
}

impl Rule {
    /// Check the rule is usable.
    ///
    /// # Errors
    /// A message naming the problem.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.probability.is_finite() && (0.0..1.0).contains(&self.probability)) {
            return Err(format!(
                "rule probability {} must be in [0, 1)",
                self.probability
            ));
        }
        if self.steps == 0 || self.steps > 10_000 {
            return Err(format!("rule steps {} must be in 1..=10000", self.steps));
        }
        Ok(())
    }
}

/// Per-class streaks of consecutive ticks above the threshold. Fixed capacity, no allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct RuleState {
    streak: [u32; MAX_CLASSES],
}

/// Most classes a rule state tracks.
pub const MAX_CLASSES: usize = 16;

impl Default for RuleState {
    fn default() -> Self {
        RuleState {
            streak: [0; MAX_CLASSES],
        }
    }
}

impl RuleState {
    /// Forget every streak (after a gap or a time jump).
    pub fn reset(&mut self) {
        self.streak = [0; MAX_CLASSES];
    }

    /// Current streak of class `k`.
    pub fn streak(&self, k: usize) -> u32 {
        self.streak.get(k).copied().unwrap_or(0)
    }

    /// Feed one tick's class probabilities; returns the damage class whose streak reaches
    /// `rule.steps` at this tick (the most probable one if several do), if any. Classes past
    /// [`MAX_CLASSES`] are ignored.
    pub fn update(&mut self, rule: &Rule, proba: &[f32]) -> Option<usize> {
        let mut fired: Option<usize> = None;
        for (k, &p) in proba.iter().enumerate().take(MAX_CLASSES) {
            if k == NOMINAL {
                continue;
            }
            if p > rule.probability {
                self.streak[k] = self.streak[k].saturating_add(1);
                if self.streak[k] >= rule.steps && fired.is_none_or(|f| p > proba[f]) {
                    fired = Some(k);
                }
            } else {
                self.streak[k] = 0;
            }
        }
        fired
    }
}

/// Apply the rule to a probability trace (one row of `n_classes` per tick) and return the
/// first tick index at which it fires and the class, looking at ticks `0..limit` only.
pub fn first_alert(
    rule: &Rule,
    trace: &[f32],
    n_classes: usize,
    limit: usize,
) -> Option<(usize, usize)> {
    let mut st = RuleState::default();
    for (t, row) in trace.chunks_exact(n_classes).take(limit).enumerate() {
        if let Some(k) = st.update(rule, row) {
            return Some((t, k));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fires_after_the_required_consecutive_ticks_only() {
        let rule = Rule {
            probability: 0.575,
            steps: 2,
        };
        // Rudder (4) blips once, then wing (1) holds twice.
        let trace = [
            [0.9, 0.0, 0.0, 0.0, 0.1, 0.0],
            [0.3, 0.0, 0.0, 0.0, 0.7, 0.0],
            [0.6, 0.0, 0.0, 0.0, 0.4, 0.0],
            [0.3, 0.6, 0.0, 0.0, 0.1, 0.0],
            [0.2, 0.8, 0.0, 0.0, 0.0, 0.0],
        ];
        let flat: Vec<f32> = trace.iter().flatten().copied().collect();
        assert_eq!(first_alert(&rule, &flat, 6, 5), Some((4, 1)));
        assert_eq!(first_alert(&rule, &flat, 6, 4), None);
        // Exactly at the threshold does not count.
        let at = [0.425f32, 0.575, 0.0, 0.0, 0.0, 0.0].repeat(3);
        assert_eq!(first_alert(&rule, &at, 6, 3), None);
        // Nominal never fires.
        let nom = [1.0f32, 0.0, 0.0, 0.0, 0.0, 0.0].repeat(10);
        assert_eq!(
            first_alert(
                &Rule {
                    probability: 0.4,
                    steps: 1
                },
                &nom,
                6,
                10
            ),
            None
        );
    }

    #[test]
    fn validate_rejects_nonsense() {
        assert!(
            Rule {
                probability: f32::NAN,
                steps: 2
            }
            .validate()
            .is_err()
        );
        assert!(
            Rule {
                probability: 0.5,
                steps: 0
            }
            .validate()
            .is_err()
        );
        assert!(
            Rule {
                probability: 0.5,
                steps: 2
            }
            .validate()
            .is_ok()
        );
    }
}
