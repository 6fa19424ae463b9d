//! The learned alert rule (paper section 3.2): a damage class is declared when its probability
//! has exceeded the threshold for the required number of consecutive ticks.
//!
//! The rule is a tiny state machine over one probability vector per tick; the daemon, the
//! evaluation and the threshold search all run this code.

use serde::{Deserialize, Serialize};

use crate::telemetry::DamageCase;

/// Index of the nominal class; every other class is a damage class.
pub const NOMINAL: usize = 0;

/// The rule's parameters: one threshold and persistence shared by every damage class, and
/// optionally a class's own in place of them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rule {
    /// A damage class counts at a tick when its probability is strictly above this.
    pub probability: f32,
    /// Consecutive ticks needed (the paper: 2, i.e. 0.1 s at 20 Hz).
    pub steps: u32,
    /// A class's own threshold and persistence, by class index (the forest's order), where it
    /// has them; the nominal class never fires. Not part of the rule's encoding in the model
    /// payload: a model file of format version 7 writes them at its end
    /// ([`crate::model::file`]).
    #[serde(skip)]
    pub classes: [Option<ClassRule>; MAX_CLASSES],
}

/// One damage class's own threshold and persistence.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClassRule {
    /// The class counts at a tick when its probability is strictly above this.
    pub probability: f32,
    /// Consecutive ticks needed.
    pub steps: u32,
}

impl Rule {
    /// One threshold and persistence for every class.
    pub const fn new(probability: f32, steps: u32) -> Rule {
        Rule {
            probability,
            steps,
            classes: [None; MAX_CLASSES],
        }
    }

    /// This rule with class `k`'s own threshold and persistence (ignored past
    /// [`MAX_CLASSES`] and for the nominal class).
    #[must_use]
    pub fn with_class(mut self, k: usize, probability: f32, steps: u32) -> Rule {
        if k != NOMINAL && k < MAX_CLASSES {
            self.classes[k] = Some(ClassRule { probability, steps });
        }
        self
    }

    /// The threshold and persistence class `k` is held to.
    pub fn for_class(&self, k: usize) -> ClassRule {
        self.classes.get(k).copied().flatten().unwrap_or(ClassRule {
            probability: self.probability,
            steps: self.steps,
        })
    }

    /// The classes held to their own threshold and persistence, by class name.
    pub fn named_classes(&self) -> std::collections::BTreeMap<String, ClassRule> {
        DamageCase::ALL
            .iter()
            .zip(&self.classes)
            .filter_map(|(d, c)| Some((d.name().to_string(), (*c)?)))
            .collect()
    }

    /// Whether some class has its own threshold or persistence.
    pub fn is_per_class(&self) -> bool {
        self.classes.iter().any(Option::is_some)
    }

    /// The rule as `PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...]`, the form [`Rule::parse`]
    /// reads (class names in [`DamageCase::ALL`] order).
    pub fn spec(&self) -> String {
        let mut s = format!("{}:{}", self.probability, self.steps);
        for (k, c) in self.classes.iter().enumerate() {
            if let (Some(c), Some(d)) = (c, DamageCase::ALL.get(k)) {
                s.push_str(&format!(",{}={}:{}", d.name(), c.probability, c.steps));
            }
        }
        s
    }

    /// Read `PROBABILITY:STEPS`, optionally followed by `,CLASS=PROBABILITY:STEPS` for any
    /// damage class held to its own (e.g. `0.425:2,wing=0.475:3`).
    ///
    /// # Errors
    /// A message naming the part that is wrong.
    pub fn parse(text: &str) -> Result<Rule, String> {
        let pair = |part: &str| -> Result<(f32, u32), String> {
            let (p, k) = part
                .split_once(':')
                .ok_or_else(|| "expected PROBABILITY:STEPS, e.g. 0.575:2".to_string())?;
            let p = p
                .trim()
                .parse()
                .map_err(|_| format!("expected PROBABILITY:STEPS; {p:?} is not a probability"))?;
            let k = k.trim().parse().map_err(|_| {
                format!("expected PROBABILITY:STEPS; {k:?} is not a whole number of ticks")
            })?;
            Ok((p, k))
        };
        let mut parts = text.split(',');
        let (p, k) = pair(parts.next().unwrap_or_default())?;
        let mut rule = Rule::new(p, k);
        for part in parts {
            let (name, pk) = part
                .split_once('=')
                .ok_or_else(|| format!("{part:?}: expected CLASS=PROBABILITY:STEPS"))?;
            let class = DamageCase::ALL
                .iter()
                .position(|d| d.name() == name.trim())
                .filter(|&c| c != NOMINAL)
                .ok_or_else(|| {
                    format!(
                        "{name:?} is not a damage class (one of {})",
                        DamageCase::DAMAGED.map(|d| d.name()).join(", ")
                    )
                })?;
            if rule.classes[class].is_some() {
                return Err(format!("{name:?} is given twice"));
            }
            let (p, k) = pair(pk).map_err(|e| format!("{}: {e}", name.trim()))?;
            rule = rule.with_class(class, p, k);
        }
        rule.validate()?;
        Ok(rule)
    }

    /// Check the rule is usable.
    ///
    /// # Errors
    /// A message naming the problem.
    pub fn validate(&self) -> Result<(), String> {
        let check = |what: String, p: f32, steps: u32| {
            if !(p.is_finite() && (0.0..1.0).contains(&p)) {
                return Err(format!("{what}probability {p} must be in [0, 1)"));
            }
            if steps == 0 || steps > 10_000 {
                return Err(format!("{what}steps {steps} must be in 1..=10000"));
            }
            Ok(())
        };
        check("rule ".into(), self.probability, self.steps)?;
        for (k, c) in self.classes.iter().enumerate() {
            if let Some(c) = c {
                let name = DamageCase::ALL.get(k).map_or("class", |d| d.name());
                check(format!("rule {name} "), c.probability, c.steps)?;
            }
        }
        if self.classes[NOMINAL].is_some() {
            return Err("the nominal class cannot have a rule of its own".into());
        }
        Ok(())
    }
}

/// `p > 0.425 for 2 ticks`, then each class held to its own: `; wing p > 0.475 for 3 ticks`.
impl std::fmt::Display for Rule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "p > {:.3} for {} ticks", self.probability, self.steps)?;
        for (k, c) in self.classes.iter().enumerate() {
            if let Some(c) = c {
                let name = DamageCase::ALL.get(k).map_or("class", |d| d.name());
                write!(f, "; {name} p > {:.3} for {} ticks", c.probability, c.steps)?;
            }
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
    /// its persistence ([`Rule::for_class`]) at this tick (the most probable one if several do), if any. Classes past
    /// [`MAX_CLASSES`] are ignored.
    pub fn update(&mut self, rule: &Rule, proba: &[f32]) -> Option<usize> {
        let mut fired: Option<usize> = None;
        for (k, &p) in proba.iter().enumerate().take(MAX_CLASSES) {
            if k == NOMINAL {
                continue;
            }
            let own = rule.for_class(k);
            if p > own.probability {
                self.streak[k] = self.streak[k].saturating_add(1);
                if self.streak[k] >= own.steps && fired.is_none_or(|f| p > proba[f]) {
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
        let rule = Rule::new(0.575, 2);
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
        assert_eq!(first_alert(&Rule::new(0.4, 1), &nom, 6, 10), None);
    }

    #[test]
    fn a_class_held_to_its_own_rule_fires_by_it_and_the_others_by_the_shared_one() {
        // Wing needs 3 ticks above 0.7; every other class 2 above 0.5.
        let rule = Rule::new(0.5, 2).with_class(1, 0.7, 3);
        assert!(rule.is_per_class());
        let wing = [0.2f32, 0.8, 0.0, 0.0, 0.0, 0.0];
        let flat = wing.repeat(3);
        assert_eq!(first_alert(&rule, &flat, 6, 2), None);
        assert_eq!(first_alert(&rule, &flat, 6, 3), Some((2, 1)));
        let low_wing = [0.4f32, 0.6, 0.0, 0.0, 0.0, 0.0].repeat(5);
        assert_eq!(first_alert(&rule, &low_wing, 6, 5), None);
        let rudder = [0.4f32, 0.0, 0.0, 0.0, 0.6, 0.0].repeat(2);
        assert_eq!(first_alert(&rule, &rudder, 6, 2), Some((1, 4)));
        // Its spec reads back as the same rule; the display names the class.
        let spec = rule.spec();
        assert_eq!(spec, "0.5:2,wing=0.7:3");
        assert_eq!(Rule::parse(&spec), Ok(rule));
        assert_eq!(
            rule.to_string(),
            "p > 0.500 for 2 ticks; wing p > 0.700 for 3 ticks"
        );
        assert_eq!(Rule::new(0.575, 2).to_string(), "p > 0.575 for 2 ticks");
        assert_eq!(
            rule.named_classes().keys().collect::<Vec<_>>(),
            vec!["wing"]
        );
    }

    #[test]
    fn parse_names_what_is_wrong() {
        assert_eq!(Rule::parse(" 0.575 : 2 "), Ok(Rule::new(0.575, 2)));
        for (text, want) in [
            ("0.5", "expected PROBABILITY:STEPS"),
            ("x:2", "\"x\" is not a probability"),
            ("0.5:two", "\"two\" is not a whole number"),
            ("0.5:2,wing", "expected CLASS=PROBABILITY:STEPS"),
            ("0.5:2,nominal=0.6:2", "\"nominal\" is not a damage class"),
            ("0.5:2,fin=0.6:2", "one of wing, elevator"),
            ("0.5:2,wing=0.6:2,wing=0.7:2", "\"wing\" is given twice"),
            ("0.5:2,rudder=0.6", "rudder: expected PROBABILITY:STEPS"),
            (
                "0.5:2,tail=1.5:2",
                "rule tail probability 1.5 must be in [0, 1)",
            ),
            ("1.0:2", "rule probability 1 must be in [0, 1)"),
            ("0.5:2,elevator=0.6:0", "rule elevator steps 0"),
        ] {
            let e = Rule::parse(text).unwrap_err();
            assert!(e.contains(want), "{text}: {e}");
        }
    }

    #[test]
    fn validate_rejects_nonsense() {
        assert!(Rule::new(f32::NAN, 2).validate().is_err());
        assert!(Rule::new(0.5, 0).validate().is_err());
        assert!(Rule::new(0.5, 2).validate().is_ok());
    }
}
