//! The learned alert rule (paper section 3.2): a damage class is declared when its probability
//! has exceeded the threshold for the required number of consecutive ticks.
//!
//! A class may instead be held to a sum ([`SumRule`], Page's cumulative sum, CUSUM): each tick
//! adds its probability less a drift to a running sum floored at zero, and the class is
//! declared when the sum reaches a limit. A streak forgets everything at one tick below its
//! threshold; the sum weighs how far above the drift each tick was, so a probability held
//! moderately high by a damage adds up while the short excursions of a gust drain away.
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
    /// A sum every class without a rule of its own is held to in place of the streak above
    /// (whose threshold and persistence are then unused). Not part of the rule's encoding in
    /// the model payload: a model file of format version 12 writes it at its end.
    #[serde(skip)]
    pub sum: Option<SumRule>,
    /// A class's own sum, by class index, where it has one (never with a streak of its own,
    /// [`Rule::validate`]). Written as [`Rule::sum`] is.
    #[serde(skip)]
    pub sum_classes: [Option<SumRule>; MAX_CLASSES],
}

/// Page's cumulative sum over one class's probability `p`: at every tick
/// `S = max(0, S + p - drift)`, and the class fires when `S >= limit`. A probability that
/// stays at `drift + d` fires after `limit / d` ticks; one at or below `drift` never does.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SumRule {
    /// Subtracted from the probability at every tick.
    pub drift: f32,
    /// The sum at which the class fires.
    pub limit: f32,
}

/// The test one class is held to ([`Rule::test_for`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClassTest {
    /// Its probability strictly above a threshold for consecutive ticks.
    Streak(ClassRule),
    /// Its cumulative sum reaching a limit.
    Sum(SumRule),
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
            sum: None,
            sum_classes: [None; MAX_CLASSES],
        }
    }

    /// One sum for every class (the streak's fields, unused, at the paper's 0.575 and 2).
    pub const fn summing(drift: f32, limit: f32) -> Rule {
        let mut r = Rule::new(0.575, 2);
        r.sum = Some(SumRule { drift, limit });
        r
    }

    /// This rule with class `k`'s own threshold and persistence (ignored past
    /// [`MAX_CLASSES`] and for the nominal class).
    #[must_use]
    pub fn with_class(mut self, k: usize, probability: f32, steps: u32) -> Rule {
        if k != NOMINAL && k < MAX_CLASSES {
            self.classes[k] = Some(ClassRule { probability, steps });
            self.sum_classes[k] = None;
        }
        self
    }

    /// This rule with class `k` held to its own sum (ignored past [`MAX_CLASSES`] and for the
    /// nominal class).
    #[must_use]
    pub fn with_class_sum(mut self, k: usize, drift: f32, limit: f32) -> Rule {
        if k != NOMINAL && k < MAX_CLASSES {
            self.sum_classes[k] = Some(SumRule { drift, limit });
            self.classes[k] = None;
        }
        self
    }

    /// The test class `k` is held to: its own streak or sum, else the shared sum, else the
    /// shared streak.
    pub fn test_for(&self, k: usize) -> ClassTest {
        if let Some(c) = self.classes.get(k).copied().flatten() {
            return ClassTest::Streak(c);
        }
        match self.sum_classes.get(k).copied().flatten().or(self.sum) {
            Some(s) => ClassTest::Sum(s),
            None => ClassTest::Streak(ClassRule {
                probability: self.probability,
                steps: self.steps,
            }),
        }
    }

    /// Whether some class is held to a sum ([`SumRule`]).
    pub fn has_sums(&self) -> bool {
        self.sum.is_some() || self.sum_classes.iter().any(Option::is_some)
    }

    /// The classes held to their own sum, by class name.
    pub fn named_sum_classes(&self) -> std::collections::BTreeMap<String, SumRule> {
        DamageCase::ALL
            .iter()
            .zip(&self.sum_classes)
            .filter_map(|(d, c)| Some((d.name().to_string(), (*c)?)))
            .collect()
    }

    /// The threshold and persistence of class `k`'s streak: its own, else the shared one (what
    /// it is held to unless it sums, [`Rule::test_for`]).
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

    /// Whether some class has its own threshold and persistence or its own sum.
    pub fn is_per_class(&self) -> bool {
        self.classes.iter().any(Option::is_some) || self.sum_classes.iter().any(Option::is_some)
    }

    /// The rule as `PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...]`, the form [`Rule::parse`]
    /// reads (class names in [`DamageCase::ALL`] order), a sum written `sum:DRIFT:LIMIT` in
    /// place of `PROBABILITY:STEPS`.
    pub fn spec(&self) -> String {
        let mut s = match self.sum {
            Some(u) => format!("sum:{}:{}", u.drift, u.limit),
            None => format!("{}:{}", self.probability, self.steps),
        };
        for k in 0..MAX_CLASSES {
            let Some(d) = DamageCase::ALL.get(k) else {
                break;
            };
            if let Some(c) = self.classes[k] {
                s.push_str(&format!(",{}={}:{}", d.name(), c.probability, c.steps));
            } else if let Some(u) = self.sum_classes[k] {
                s.push_str(&format!(",{}=sum:{}:{}", d.name(), u.drift, u.limit));
            }
        }
        s
    }

    /// Read `PROBABILITY:STEPS`, optionally followed by `,CLASS=PROBABILITY:STEPS` for any
    /// damage class held to its own (e.g. `0.425:2,wing=0.475:3`); `sum:DRIFT:LIMIT` in place
    /// of any `PROBABILITY:STEPS` is a sum ([`SumRule`], e.g. `0.425:2,rudder=sum:0.3:2.5`).
    ///
    /// # Errors
    /// A message naming the part that is wrong.
    pub fn parse(text: &str) -> Result<Rule, String> {
        let sum = |part: &str| -> Option<Result<(f32, f32), String>> {
            let rest = part.trim().strip_prefix("sum:")?;
            Some((|| {
                let (d, l) = rest
                    .split_once(':')
                    .ok_or_else(|| "expected sum:DRIFT:LIMIT, e.g. sum:0.3:2.5".to_string())?;
                let d = d
                    .trim()
                    .parse()
                    .map_err(|_| format!("expected sum:DRIFT:LIMIT; {d:?} is not a drift"))?;
                let l = l
                    .trim()
                    .parse()
                    .map_err(|_| format!("expected sum:DRIFT:LIMIT; {l:?} is not a limit"))?;
                Ok((d, l))
            })())
        };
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
        let first = parts.next().unwrap_or_default();
        let mut rule = match sum(first) {
            Some(d) => {
                let (d, l) = d?;
                Rule::summing(d, l)
            }
            None => {
                let (p, k) = pair(first)?;
                Rule::new(p, k)
            }
        };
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
            if rule.classes[class].is_some() || rule.sum_classes[class].is_some() {
                return Err(format!("{name:?} is given twice"));
            }
            rule = match sum(pk) {
                Some(d) => {
                    let (d, l) = d.map_err(|e| format!("{}: {e}", name.trim()))?;
                    rule.with_class_sum(class, d, l)
                }
                None => {
                    let (p, k) = pair(pk).map_err(|e| format!("{}: {e}", name.trim()))?;
                    rule.with_class(class, p, k)
                }
            };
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
        let check_sum = |what: String, s: SumRule| {
            if !(s.drift.is_finite() && (0.0..1.0).contains(&s.drift)) {
                return Err(format!("{what}sum drift {} must be in [0, 1)", s.drift));
            }
            if !(s.limit.is_finite() && s.limit > 0.0 && s.limit <= 10_000.0) {
                return Err(format!("{what}sum limit {} must be in (0, 10000]", s.limit));
            }
            Ok(())
        };
        check("rule ".into(), self.probability, self.steps)?;
        if let Some(s) = self.sum {
            check_sum("rule ".into(), s)?;
        }
        for k in 0..MAX_CLASSES {
            let name = DamageCase::ALL.get(k).map_or("class", |d| d.name());
            if let Some(c) = self.classes[k] {
                check(format!("rule {name} "), c.probability, c.steps)?;
            }
            if let Some(s) = self.sum_classes[k] {
                check_sum(format!("rule {name} "), s)?;
                if self.classes[k].is_some() {
                    return Err(format!("rule {name}: a streak and a sum of its own"));
                }
            }
        }
        if self.classes[NOMINAL].is_some() || self.sum_classes[NOMINAL].is_some() {
            return Err("the nominal class cannot have a rule of its own".into());
        }
        Ok(())
    }
}

/// `p > 0.425 for 2 ticks`, then each class held to its own: `; wing p > 0.475 for 3 ticks`;
/// a sum as `sum of p - 0.300 to 2.500`.
impl std::fmt::Display for Rule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.sum {
            Some(s) => write!(f, "sum of p - {:.3} to {:.3}", s.drift, s.limit)?,
            None => write!(f, "p > {:.3} for {} ticks", self.probability, self.steps)?,
        }
        for k in 0..MAX_CLASSES {
            let name = DamageCase::ALL.get(k).map_or("class", |d| d.name());
            if let Some(c) = self.classes[k] {
                write!(f, "; {name} p > {:.3} for {} ticks", c.probability, c.steps)?;
            } else if let Some(s) = self.sum_classes[k] {
                write!(f, "; {name} sum of p - {:.3} to {:.3}", s.drift, s.limit)?;
            }
        }
        Ok(())
    }
}

/// Per-class streaks of consecutive ticks above the threshold, and sums. Fixed capacity, no
/// allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct RuleState {
    streak: [u32; MAX_CLASSES],
    sum: [f32; MAX_CLASSES],
}

/// Most classes a rule state tracks.
pub const MAX_CLASSES: usize = 16;

impl Default for RuleState {
    fn default() -> Self {
        RuleState {
            streak: [0; MAX_CLASSES],
            sum: [0.0; MAX_CLASSES],
        }
    }
}

impl RuleState {
    /// Forget every streak and sum (after a gap or a time jump).
    pub fn reset(&mut self) {
        self.streak = [0; MAX_CLASSES];
        self.sum = [0.0; MAX_CLASSES];
    }

    /// Current sum of class `k` (zero for a class held to a streak).
    pub fn sum(&self, k: usize) -> f32 {
        self.sum.get(k).copied().unwrap_or(0.0)
    }

    /// Current streak of class `k`.
    pub fn streak(&self, k: usize) -> u32 {
        self.streak.get(k).copied().unwrap_or(0)
    }

    /// Feed one tick's class probabilities; returns the damage class whose streak reaches
    /// its persistence, or whose sum its limit ([`Rule::test_for`]), at this tick (the most
    /// probable one if several do), if any. Classes past [`MAX_CLASSES`] are ignored; a NaN
    /// probability breaks a streak and adds nothing to a sum.
    pub fn update(&mut self, rule: &Rule, proba: &[f32]) -> Option<usize> {
        let mut fired: Option<usize> = None;
        for (k, &p) in proba.iter().enumerate().take(MAX_CLASSES) {
            if k == NOMINAL {
                continue;
            }
            let fires = match rule.test_for(k) {
                ClassTest::Streak(own) => {
                    if p > own.probability {
                        self.streak[k] = self.streak[k].saturating_add(1);
                        self.streak[k] >= own.steps
                    } else {
                        self.streak[k] = 0;
                        false
                    }
                }
                ClassTest::Sum(s) => {
                    self.sum[k] = sum_step(self.sum[k], p, s.drift);
                    self.sum[k] >= s.limit
                }
            };
            if fires && fired.is_none_or(|f| p > proba[f]) {
                fired = Some(k);
            }
        }
        fired
    }
}

/// One tick of a [`SumRule`]'s sum: `max(0, sum + (p - drift))`, the sum kept as it was when
/// `p` is NaN (so it is never NaN). The one definition the scorer and the rule search share.
#[inline]
pub fn sum_step(sum: f32, p: f32, drift: f32) -> f32 {
    let next = sum + (p - drift);
    if next.is_nan() { sum } else { next.max(0.0) }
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
    fn a_sum_fires_when_the_probability_less_its_drift_adds_up_to_the_limit() {
        // Rudder (4) summed with drift 0.3 to 0.5; the other classes by the 0.8 : 2 streak.
        let rule = Rule::new(0.8, 2).with_class_sum(4, 0.3, 0.5);
        assert_eq!(
            rule.test_for(4),
            ClassTest::Sum(SumRule {
                drift: 0.3,
                limit: 0.5
            })
        );
        assert!(rule.is_per_class() && rule.has_sums());
        let row = |p: f32| [1.0 - p, 0.0, 0.0, 0.0, p, 0.0];
        // 0.5 above a 0.3 drift adds 0.2 a tick: the limit is reached at the third tick
        // (0.6 >= 0.5), where a 0.5 : 2 streak would have fired at the second.
        let flat: Vec<f32> = [row(0.5), row(0.5), row(0.5)].concat();
        assert_eq!(first_alert(&rule, &flat, 6, 2), None);
        assert_eq!(first_alert(&rule, &flat, 6, 3), Some((2, 4)));
        // A tick below the drift drains the sum, floored at zero; it does not restart it.
        let mut st = RuleState::default();
        for (p, sum) in [(0.6, 0.3), (0.1, 0.1), (0.0, 0.0), (0.7, 0.4)] {
            assert_eq!(st.update(&rule, &row(p)), None);
            assert!((st.sum(4) - sum).abs() < 1e-6, "{p}: {}", st.sum(4));
        }
        assert_eq!(st.update(&rule, &row(0.45)), Some(4));
        // NaN adds nothing, and a reset forgets the sum.
        let mut nan = row(0.5);
        nan[4] = f32::NAN;
        assert_eq!(st.update(&rule, &nan), Some(4));
        st.reset();
        assert_eq!(st.sum(4), 0.0);
        // A probability at the drift never fires, however long it stays there.
        let flat = row(0.3).repeat(10_000);
        assert_eq!(first_alert(&rule, &flat, 6, 10_000), None);
        // One sum for every class: the streak's fields are unused.
        let all = Rule::summing(0.3, 0.5);
        assert_eq!(
            first_alert(&all, &[row(0.5), row(0.5), row(0.5)].concat(), 6, 3),
            Some((2, 4))
        );
        // 0.8 adds 0.5: the wing fires at its first tick.
        let wing = [0.2f32, 0.8, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(first_alert(&all, &wing.repeat(2), 6, 2), Some((0, 1)));
        // Spec and display; the spec reads back as the same rule.
        for (r, spec, shown) in [
            (
                rule,
                "0.8:2,rudder=sum:0.3:0.5",
                "p > 0.800 for 2 ticks; rudder sum of p - 0.300 to 0.500",
            ),
            (
                all.with_class(1, 0.7, 3),
                "sum:0.3:0.5,wing=0.7:3",
                "sum of p - 0.300 to 0.500; wing p > 0.700 for 3 ticks",
            ),
        ] {
            assert_eq!(r.spec(), spec);
            assert_eq!(Rule::parse(spec), Ok(r));
            assert_eq!(r.to_string(), shown);
        }
        assert_eq!(
            rule.named_sum_classes().keys().collect::<Vec<_>>(),
            vec!["rudder"]
        );
        // A class's own streak replaces its own sum and the other way round.
        let r = rule.with_class(4, 0.6, 2);
        assert_eq!(
            r.test_for(4),
            ClassTest::Streak(ClassRule {
                probability: 0.6,
                steps: 2
            })
        );
        assert!(!r.has_sums());
        assert_eq!(r.with_class_sum(4, 0.3, 0.5), rule);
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
            ("sum:0.3", "expected sum:DRIFT:LIMIT"),
            ("sum:x:2", "\"x\" is not a drift"),
            (
                "0.5:2,rudder=sum:0.3:y",
                "rudder: expected sum:DRIFT:LIMIT; \"y\" is not a limit",
            ),
            ("sum:1.2:2", "rule sum drift 1.2 must be in [0, 1)"),
            (
                "0.5:2,tail=sum:0.3:0",
                "rule tail sum limit 0 must be in (0, 10000]",
            ),
            ("0.5:2,tail=sum:0.3:inf", "sum limit inf"),
            ("0.5:2,tail=sum:0.3:1,tail=0.5:2", "\"tail\" is given twice"),
        ] {
            let e = Rule::parse(text).unwrap_err();
            assert!(e.contains(want), "{text}: {e}");
        }
    }

    #[test]
    fn validate_rejects_nonsense() {
        assert!(Rule::new(f32::NAN, 2).validate().is_err());
        assert!(Rule::summing(0.3, f32::NAN).validate().is_err());
        let mut both = Rule::new(0.5, 2).with_class(2, 0.6, 2);
        both.sum_classes[2] = Some(SumRule {
            drift: 0.3,
            limit: 1.0,
        });
        assert!(both.validate().unwrap_err().contains("a streak and a sum"));
        let mut nominal = Rule::new(0.5, 2);
        nominal.sum_classes[NOMINAL] = Some(SumRule {
            drift: 0.3,
            limit: 1.0,
        });
        assert!(nominal.validate().is_err());
        assert!(Rule::new(0.5, 0).validate().is_err());
        assert!(Rule::new(0.5, 2).validate().is_ok());
    }
}
