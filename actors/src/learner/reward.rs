//! The hierarchical reward of §4.2, evaluated on one policy output against one reference step:
//!
//! R_total = w_f · R_format + w_a · R_acc,  R_acc = w_t · R_type + w_p · R_param,
//!
//! with R_acc evaluated only when R_format = 1. R_param depends on the reference's action:
//!
//! | reference action | R_param |
//! |---|---|
//! | click, long_press | R_point = 1 if the predicted point lies in the target box B_gt |
//! | scroll | direction match × R_bbox (1 if IoU ≥ τ_IoU, else IoU/τ_IoU) where both sides carry a swipe box |
//! | input_text, open_app, complete with an answer | R_other: exact match ∨ numeric equivalence ([`TextMatch::ExactOrMath`]), or the released code's Levenshtein similarity |
//! | navigate_home/back, wait, impossible, complete without answer | 1 (no parameter to get wrong) |
//!
//! R_param is 0 when the action type differs: parameters of another action are not comparable.
//!
//! Two named schemes ([`RewardConfig::paper`], [`RewardConfig::released`]); every field is
//! configurable and checked by [`RewardConfig::validate`]. The paper gives the structure but no
//! weight values; the defaults and why are in the README's "Training (MASE)" table.
//!
//! SimWorld scrolls name a direction only, so their R_param is the direction match; R_bbox
//! applies where the reference has a swipe region and the prediction a swipe (`from`/`to`), as
//! in GUIOdyssey-style data.

use serde::{Deserialize, Serialize};

use crate::action::{Action, Point};
use crate::observation::{NormBox, Observation};
use crate::prompt::{self, OutputForm, Repair, Section};

/// What one step should have done: the reference action and the boxes its parameters are
/// judged against.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    pub action: Action,
    /// B_gt of a click or long press: the target element's box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<NormBox>,
    /// B_gt of a scroll: the region the swipe should sweep.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region: Option<NormBox>,
}

impl Reference {
    /// The reference for `action` chosen on `obs`: a click's target box is the smallest
    /// element of the UI tree under the point (as `memory::episodic::target_label` picks it).
    pub fn on_screen(action: Action, obs: &Observation) -> Reference {
        let target = action.point().and_then(|p| {
            let (w, h) = (obs.width(), obs.height());
            obs.elements()
                .iter()
                .map(|e| NormBox::from_bounds(&e.bounds, w, h))
                .filter(|b| b.contains_half_open(p))
                .min_by(|a, b| a.area().total_cmp(&b.area()))
        });
        let region = match &action {
            Action::Scroll {
                from: Some(f),
                to: Some(t),
                ..
            } => Some(NormBox::spanned(*f, *t)),
            _ => None,
        };
        let target = if matches!(action, Action::Click { .. } | Action::LongPress { .. }) {
            target
        } else {
            None
        };
        Reference {
            action,
            target,
            region,
        }
    }
}

/// How text parameters (typed text, app names, answers) are compared.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TextMatch {
    /// The paper: 1 for an exact match (after trimming, collapsing whitespace and case-folding)
    /// or a numeric equivalence (`1,000` = `1000.0`, `50%` = `0.5`… see [`numeric_value`]).
    ExactOrMath,
    /// The released code: the normalised Levenshtein similarity (1 − distance / longer length,
    /// strsim), as a graded score; with `threshold`, 1 at or above it and 0 below.
    Levenshtein { threshold: Option<f64> },
}

/// When an output counts as well formatted (R_format = 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FormatRule {
    /// The four sections tagged `<Tag>…</Tag>` and an answer that parses into a valid action
    /// (position conventions, like the 0–1000 grid, are allowed).
    Tagged,
    /// Any output [`prompt::parse`] can read an action from.
    Parsable,
    /// A tagged, well-formed `<Answer>` section, no reasoning sections asked for: `Tagged`
    /// under a template that asks for the answer alone ([`OutputForm::Answer`]).
    AnswerTagged,
}

impl FormatRule {
    /// The rule as it applies to outputs of a template asking for `output`: `Tagged` asks
    /// only for the sections the template asks for.
    pub fn for_output(self, output: OutputForm) -> FormatRule {
        match (self, output) {
            (FormatRule::Tagged, OutputForm::Answer) => FormatRule::AnswerTagged,
            (rule, _) => rule,
        }
    }
}

/// The reward's weights and rules.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    pub w_format: f64,
    pub w_acc: f64,
    pub w_type: f64,
    pub w_param: f64,
    /// τ_IoU of R_bbox.
    pub tau_iou: f64,
    pub text: TextMatch,
    pub format: FormatRule,
    /// Half the side of the box around the reference point that R_point uses when the
    /// reference has no target box (a screen without a UI tree).
    pub point_tolerance: f32,
}

/// Why a reward configuration was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("reward config: {0}")]
pub struct RewardConfigError(pub String);

impl RewardConfig {
    /// The paper's structure with our defaults where it gives no numbers (README table).
    pub fn paper() -> RewardConfig {
        RewardConfig {
            w_format: 0.5,
            w_acc: 0.5,
            w_type: 0.5,
            w_param: 0.5,
            tau_iou: 0.5,
            text: TextMatch::ExactOrMath,
            format: FormatRule::Tagged,
            point_tolerance: 0.04,
        }
    }

    /// The released code's variant, for comparison: graded Levenshtein similarity on text
    /// parameters. Its weights are taken equal, as [`RewardConfig::paper`]'s: see the README.
    pub fn released() -> RewardConfig {
        RewardConfig {
            text: TextMatch::Levenshtein { threshold: None },
            ..RewardConfig::paper()
        }
    }

    /// A scheme by name: `paper` or `released`.
    pub fn named(name: &str) -> Option<RewardConfig> {
        match name {
            "paper" => Some(RewardConfig::paper()),
            "released" => Some(RewardConfig::released()),
            _ => None,
        }
    }

    /// The paper's constraints: w_f + w_a = 1, w_t + w_p = 1, weights non-negative, τ in (0, 1].
    pub fn validate(&self) -> Result<(), RewardConfigError> {
        let err = |s: String| Err(RewardConfigError(s));
        for (name, w) in [
            ("w_format", self.w_format),
            ("w_acc", self.w_acc),
            ("w_type", self.w_type),
            ("w_param", self.w_param),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return err(format!("`{name}` is {w}, must be a non-negative number"));
            }
        }
        if (self.w_format + self.w_acc - 1.0).abs() > 1e-9 {
            return err(format!(
                "`w_format` + `w_acc` is {}, must be 1",
                self.w_format + self.w_acc
            ));
        }
        if (self.w_type + self.w_param - 1.0).abs() > 1e-9 {
            return err(format!(
                "`w_type` + `w_param` is {}, must be 1",
                self.w_type + self.w_param
            ));
        }
        if !(self.tau_iou > 0.0 && self.tau_iou <= 1.0) {
            return err(format!("`tau_iou` is {}, must be in (0, 1]", self.tau_iou));
        }
        if let TextMatch::Levenshtein { threshold: Some(t) } = self.text {
            if !(0.0..=1.0).contains(&t) {
                return err(format!("`text.threshold` is {t}, must be in [0, 1]"));
            }
        }
        if self.point_tolerance.is_nan() || self.point_tolerance < 0.0 {
            return err("`point_tolerance` must be non-negative".into());
        }
        Ok(())
    }
}

/// Which criterion R_param used (metric labels, reports).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParamKind {
    Point,
    Bbox,
    Direction,
    Text,
    /// The action takes no parameter.
    Free,
    /// Not evaluated: bad format or a different action type.
    Skipped,
}

/// Every component of one reward, for metrics and tests.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardBreakdown {
    pub format: f64,
    pub type_match: f64,
    pub param: f64,
    pub param_kind: ParamKind,
    pub acc: f64,
    pub total: f64,
}

/// R(y, x) of one output against its reference.
pub fn reward(cfg: &RewardConfig, output: &str, reference: &Reference) -> RewardBreakdown {
    reward_on(cfg, output, reference, None)
}

/// [`reward`] of an output of a label-grounded template, whose taps resolve against `screen`
/// (the step's accessibility text, [`prompt::parse_on`]); `None` is [`reward`].
pub fn reward_on(
    cfg: &RewardConfig,
    output: &str,
    reference: &Reference,
    screen: Option<&str>,
) -> RewardBreakdown {
    let skipped = |format: f64| RewardBreakdown {
        format,
        type_match: 0.0,
        param: 0.0,
        param_kind: ParamKind::Skipped,
        acc: 0.0,
        total: cfg.w_format * format,
    };
    let parsed = match prompt::parse_on(output, screen) {
        Ok(p) if format_holds(cfg.format, &p.repairs) => p,
        _ => return skipped(0.0),
    };
    let predicted = &parsed.action;
    if predicted.kind() != reference.action.kind() {
        return skipped(1.0);
    }
    let (param, param_kind) = param_reward(cfg, predicted, reference);
    let acc = cfg.w_type + cfg.w_param * param;
    RewardBreakdown {
        format: 1.0,
        type_match: 1.0,
        param,
        param_kind,
        acc,
        total: cfg.w_format + cfg.w_acc * acc,
    }
}

fn format_holds(rule: FormatRule, repairs: &[Repair]) -> bool {
    match rule {
        FormatRule::Parsable => true,
        FormatRule::AnswerTagged => !repairs.iter().any(|r| {
            matches!(
                r,
                Repair::MalformedTags(Section::Answer) | Repair::UntaggedAnswer
            )
        }),
        FormatRule::Tagged => !repairs.iter().any(|r| {
            matches!(
                r,
                Repair::MissingSection(_) | Repair::MalformedTags(_) | Repair::UntaggedAnswer
            )
        }),
    }
}

/// R_param for a prediction of the reference's own action type.
fn param_reward(cfg: &RewardConfig, predicted: &Action, reference: &Reference) -> (f64, ParamKind) {
    let indicator = |b: bool| if b { 1.0 } else { 0.0 };
    match (predicted, &reference.action) {
        (Action::Click { x, y }, Action::Click { x: rx, y: ry })
        | (Action::LongPress { x, y }, Action::LongPress { x: rx, y: ry }) => {
            let t = cfg.point_tolerance;
            let target = reference
                .target
                .unwrap_or_else(|| NormBox::new(rx - t, ry - t, rx + t, ry + t));
            (
                indicator(target.contains_half_open(Point::new(*x, *y))),
                ParamKind::Point,
            )
        }
        (
            Action::Scroll {
                direction,
                from,
                to,
                ..
            },
            Action::Scroll { direction: rd, .. },
        ) => {
            if direction != rd {
                return (0.0, ParamKind::Direction);
            }
            match (reference.region, from.zip(*to)) {
                (Some(gt), Some((f, t))) => (
                    bbox_reward(NormBox::spanned(f, t).iou(&gt), cfg.tau_iou),
                    ParamKind::Bbox,
                ),
                _ => (1.0, ParamKind::Direction),
            }
        }
        (Action::InputText { text }, Action::InputText { text: rt }) => {
            (text_reward(cfg.text, text, rt), ParamKind::Text)
        }
        (Action::OpenApp { app }, Action::OpenApp { app: ra }) => {
            (text_reward(cfg.text, app, ra), ParamKind::Text)
        }
        (Action::Complete { answer }, Action::Complete { answer: Some(ra) }) => (
            text_reward(cfg.text, answer.as_deref().unwrap_or(""), ra),
            ParamKind::Text,
        ),
        _ => (1.0, ParamKind::Free),
    }
}

/// R_bbox: 1 at or above τ_IoU, IoU/τ_IoU below it.
pub fn bbox_reward(iou: f64, tau: f64) -> f64 {
    if iou >= tau {
        1.0
    } else {
        iou / tau
    }
}

fn normalise(s: &str) -> String {
    s.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

/// R_other for one text parameter.
pub fn text_reward(rule: TextMatch, predicted: &str, reference: &str) -> f64 {
    let (p, r) = (normalise(predicted), normalise(reference));
    match rule {
        TextMatch::ExactOrMath => {
            let math = matches!(
                (numeric_value(&p), numeric_value(&r)),
                (Some(a), Some(b)) if (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
            );
            if p == r || math {
                1.0
            } else {
                0.0
            }
        }
        TextMatch::Levenshtein { threshold } => {
            let s = strsim::normalized_levenshtein(&p, &r);
            match threshold {
                Some(t) if s >= t => 1.0,
                Some(_) => 0.0,
                None => s,
            }
        }
    }
}

/// The number a short answer states, for the numeric-equivalence half of R_other: a decimal
/// with optional sign, thousands separators (`1,234.5`), a leading currency sign (`$`, `€`,
/// `£`), a trailing `%` (divided by 100), or a fraction `a/b`. Text that is not one of these is
/// `None` (then only the exact match can score). This is equivalence of stated values, not a
/// symbolic algebra check.
pub fn numeric_value(text: &str) -> Option<f64> {
    let t = text.trim();
    let t = t.trim_start_matches(['$', '€', '£']).trim();
    if let Some((a, b)) = t.split_once('/') {
        let (a, b) = (numeric_value(a)?, numeric_value(b)?);
        return (b != 0.0).then(|| a / b);
    }
    let (t, scale) = match t.strip_suffix('%') {
        Some(rest) => (rest.trim(), 0.01),
        None => (t, 1.0),
    };
    // Thousands separators only between digit groups of three.
    let plain: String = if t.contains(',') {
        let (int, frac) = t.split_once('.').map_or((t, None), |(i, f)| (i, Some(f)));
        let groups: Vec<&str> = int.trim_start_matches(['-', '+']).split(',').collect();
        let ok = groups.len() > 1
            && !groups[0].is_empty()
            && groups[0].len() <= 3
            && groups[1..].iter().all(|g| g.len() == 3);
        if !ok {
            return None;
        }
        let int: String = int.chars().filter(|c| *c != ',').collect();
        match frac {
            Some(f) => format!("{int}.{f}"),
            None => int,
        }
    } else {
        t.to_string()
    };
    if plain.is_empty()
        || !plain
            .chars()
            .all(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | '+' | 'e' | 'E'))
    {
        return None;
    }
    plain
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .map(|v| v * scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::ScrollDirection;
    use crate::prompt::{render_answer, render_answer_object};

    fn click_ref() -> Reference {
        Reference {
            action: Action::click(0.5, 0.5),
            target: Some(NormBox::new(0.4, 0.45, 0.6, 0.55)),
            region: None,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn click_inside_the_box_earns_everything_outside_only_type_and_format() {
        let cfg = RewardConfig::paper();
        let r = reward(
            &cfg,
            &render_answer(&Action::click(0.41, 0.54), None),
            &click_ref(),
        );
        assert_eq!(r.param_kind, ParamKind::Point);
        // 0.5·1 + 0.5·(0.5·1 + 0.5·1) = 1.
        assert!(close(r.total, 1.0), "{r:?}");
        let r = reward(
            &cfg,
            &render_answer(&Action::click(0.7, 0.5), None),
            &click_ref(),
        );
        // 0.5 + 0.5·(0.5 + 0) = 0.75.
        assert!(close(r.param, 0.0) && close(r.acc, 0.5) && close(r.total, 0.75));
        // The box is right/bottom exclusive.
        let r = reward(
            &cfg,
            &render_answer(&Action::click(0.6, 0.5), None),
            &click_ref(),
        );
        assert!(close(r.total, 0.75));
    }

    #[test]
    fn a_tap_by_label_is_judged_where_its_element_is() {
        let cfg = RewardConfig::paper();
        let rule = FormatRule::Tagged.for_output(OutputForm::Answer);
        let cfg = RewardConfig {
            format: rule,
            ..cfg
        };
        let screen = "'Cancel' [0.2, 0.5]\n'OK' [0.5, 0.5]";
        let ok = "<Answer>\n{'action': 'click', 'value': 'OK'}\n</Answer>";
        let r = reward_on(&cfg, ok, &click_ref(), Some(screen));
        assert_eq!(r.param_kind, ParamKind::Point);
        assert!(close(r.total, 1.0), "{r:?}");
        let wrong = ok.replace("OK", "Cancel");
        let r = reward_on(&cfg, &wrong, &click_ref(), Some(screen));
        assert!(close(r.param, 0.0) && close(r.total, 0.75), "{r:?}");
        // A label the screen lacks, or no screen to resolve against: no format reward.
        let absent = ok.replace("OK", "Apply");
        assert!(close(
            reward_on(&cfg, &absent, &click_ref(), Some(screen)).total,
            0.0
        ));
        assert!(close(reward(&cfg, ok, &click_ref()).total, 0.0));
    }

    #[test]
    fn accuracy_is_not_evaluated_without_format() {
        let cfg = RewardConfig::paper();
        // A right action but no tags: the untagged answer is a repair the Tagged rule refuses.
        let bare = render_answer_object(&Action::click(0.5, 0.5), None);
        let r = reward(&cfg, &bare, &click_ref());
        assert_eq!(
            r,
            RewardBreakdown {
                format: 0.0,
                type_match: 0.0,
                param: 0.0,
                param_kind: ParamKind::Skipped,
                acc: 0.0,
                total: 0.0,
            }
        );
        // The Parsable rule accepts it: full reward.
        let lax = RewardConfig {
            format: FormatRule::Parsable,
            ..cfg
        };
        assert!(close(reward(&lax, &bare, &click_ref()).total, 1.0));
        assert!(close(
            reward(&cfg, "no answer at all", &click_ref()).total,
            0.0
        ));
    }

    #[test]
    fn an_answer_only_template_is_held_to_its_answer_section() {
        let tagged = RewardConfig::paper();
        let rule = tagged.format.for_output(OutputForm::Answer);
        assert_eq!(rule, FormatRule::AnswerTagged);
        assert_eq!(
            FormatRule::Parsable.for_output(OutputForm::Answer),
            FormatRule::Parsable
        );
        assert_eq!(
            rule.for_output(OutputForm::Sections),
            FormatRule::AnswerTagged
        );
        let cfg = RewardConfig {
            format: rule,
            ..tagged
        };
        let object = render_answer_object(&Action::click(0.5, 0.5), None);
        let answer = format!("<Answer>\n{object}\n</Answer>");
        // The paper's rule refuses the missing sections; the answer-only rule does not.
        assert!(close(reward(&tagged, &answer, &click_ref()).total, 0.0));
        assert!(close(reward(&cfg, &answer, &click_ref()).total, 1.0));
        // An untagged or unclosed answer still fails the format under either.
        assert!(close(reward(&cfg, &object, &click_ref()).total, 0.0));
        let open = format!("<Answer>\n{object}");
        assert!(close(reward(&cfg, &open, &click_ref()).format, 0.0));
    }

    #[test]
    fn wrong_type_gets_format_only() {
        let cfg = RewardConfig {
            w_format: 0.2,
            w_acc: 0.8,
            w_type: 0.3,
            w_param: 0.7,
            ..RewardConfig::paper()
        };
        let r = reward(
            &cfg,
            &render_answer(&Action::NavigateBack, None),
            &click_ref(),
        );
        assert!(close(r.total, 0.2) && r.param_kind == ParamKind::Skipped);
        // Right type, wrong point: 0.2 + 0.8·0.3 = 0.44.
        let r = reward(
            &cfg,
            &render_answer(&Action::click(0.9, 0.9), None),
            &click_ref(),
        );
        assert!(close(r.total, 0.44), "{r:?}");
        // Parameter-free actions: R_param = 1 on a type match.
        let back = Reference {
            action: Action::NavigateBack,
            target: None,
            region: None,
        };
        let r = reward(&cfg, &render_answer(&Action::NavigateBack, None), &back);
        assert!(close(r.total, 1.0) && r.param_kind == ParamKind::Free);
    }

    #[test]
    fn bbox_reward_saturates_at_tau_and_scales_below() {
        assert!(close(bbox_reward(0.8, 0.5), 1.0));
        assert!(close(bbox_reward(0.5, 0.5), 1.0));
        assert!(close(bbox_reward(0.3, 0.5), 0.6));
        assert!(close(bbox_reward(0.0, 0.5), 0.0));
        // Two unit-width boxes overlapping by half: IoU = 0.5 / 1.5 = 1/3.
        let a = NormBox::new(0.0, 0.0, 0.2, 0.2);
        let b = NormBox::new(0.1, 0.0, 0.3, 0.2);
        assert!((a.iou(&b) - 1.0 / 3.0).abs() < 1e-6);
        let cfg = RewardConfig::paper();
        let swipe = |x0: f32, x1: f32| Action::Scroll {
            direction: ScrollDirection::Down,
            at: None,
            from: Some(Point::new(x0, 0.8)),
            to: Some(Point::new(x1, 0.2)),
        };
        let reference = Reference {
            action: swipe(0.0, 0.2),
            target: None,
            region: Some(NormBox::spanned(Point::new(0.0, 0.8), Point::new(0.2, 0.2))),
        };
        // Predicted sweep box [0.1, 0.3] x [0.2, 0.8] vs [0, 0.2] x [0.2, 0.8]: IoU 1/3, /0.5.
        let r = reward(&cfg, &render_answer(&swipe(0.1, 0.3), None), &reference);
        assert_eq!(r.param_kind, ParamKind::Bbox);
        assert!((r.param - 2.0 / 3.0).abs() < 1e-6, "{r:?}");
        // The wrong direction scores no parameter; a direction-only scroll is judged by direction.
        let up = Action::scroll(ScrollDirection::Up);
        assert!(close(
            reward(&cfg, &render_answer(&up, None), &reference).param,
            0.0
        ));
        let dir_ref = Reference {
            action: Action::scroll(ScrollDirection::Up),
            target: None,
            region: None,
        };
        let r = reward(&cfg, &render_answer(&up, None), &dir_ref);
        assert!(close(r.total, 1.0) && r.param_kind == ParamKind::Direction);
    }

    #[test]
    fn text_exact_math_and_levenshtein() {
        let exact = TextMatch::ExactOrMath;
        assert!(close(text_reward(exact, "  Buy   Milk ", "buy milk"), 1.0));
        assert!(close(text_reward(exact, "buy milk!", "buy milk"), 0.0));
        assert!(close(text_reward(exact, "1,000", "1000.0"), 1.0));
        assert!(close(text_reward(exact, "$12.50", "12.5"), 1.0));
        assert!(close(text_reward(exact, "50%", "0.5"), 1.0));
        assert!(close(text_reward(exact, "3/4", "0.75"), 1.0));
        assert!(close(text_reward(exact, "12", "13"), 0.0));
        assert_eq!(numeric_value("1,00"), None);
        assert_eq!(numeric_value("twelve"), None);
        assert_eq!(numeric_value("1/0"), None);
        // "kitten" → "sitting": distance 3 over 7.
        let lev = TextMatch::Levenshtein { threshold: None };
        assert!(close(
            text_reward(lev, "kitten", "sitting"),
            1.0 - 3.0 / 7.0
        ));
        let thr = TextMatch::Levenshtein {
            threshold: Some(0.5),
        };
        assert!(close(text_reward(thr, "kitten", "sitting"), 1.0));
        assert!(close(text_reward(thr, "abc", "xyz"), 0.0));
        // Through the whole reward: an answer off by one letter.
        let reference = Reference {
            action: Action::InputText {
                text: "groceries".into(),
            },
            target: None,
            region: None,
        };
        let typo = render_answer(
            &Action::InputText {
                text: "grocerie".into(),
            },
            None,
        );
        let paper = reward(&RewardConfig::paper(), &typo, &reference);
        let released = reward(&RewardConfig::released(), &typo, &reference);
        assert!(close(paper.total, 0.75));
        assert!(close(released.param, 1.0 - 1.0 / 9.0));
        assert!(close(released.total, 0.5 + 0.5 * (0.5 + 0.5 * (8.0 / 9.0))));
    }

    #[test]
    fn point_tolerance_stands_in_for_a_missing_box() {
        let cfg = RewardConfig::paper();
        let reference = Reference {
            action: Action::click(0.5, 0.5),
            target: None,
            region: None,
        };
        let hit = render_answer(&Action::click(0.53, 0.47), None);
        let miss = render_answer(&Action::click(0.55, 0.5), None);
        assert!(close(reward(&cfg, &hit, &reference).param, 1.0));
        assert!(close(reward(&cfg, &miss, &reference).param, 0.0));
    }

    #[test]
    fn bad_configs_are_refused_with_the_field() {
        let bad = RewardConfig {
            w_format: 0.6,
            ..RewardConfig::paper()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("w_format"));
        let bad = RewardConfig {
            tau_iou: 0.0,
            ..RewardConfig::paper()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("tau_iou"));
        assert!(RewardConfig::paper().validate().is_ok());
        assert!(RewardConfig::released().validate().is_ok());
        let json = serde_json::to_string(&RewardConfig::released()).unwrap();
        let back: RewardConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, RewardConfig::released());
        assert!(serde_json::from_str::<RewardConfig>(&json.replace("tau_iou", "tau")).is_err());
    }

    proptest::proptest! {
        #[test]
        fn reward_stays_in_unit_range(text in ".{0,200}", x in 0f32..1.0, y in 0f32..1.0) {
            let cfg = RewardConfig::paper();
            for out in [text.clone(), render_answer(&Action::click(x, y), None)] {
                let r = reward(&cfg, &out, &click_ref());
                proptest::prop_assert!((0.0..=1.0).contains(&r.total));
                proptest::prop_assert!(r.format == 1.0 || r.acc == 0.0);
            }
        }
    }
}
