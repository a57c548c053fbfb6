//! The matching rules that decide whether a predicted action equals the ground truth, each
//! selectable by name and each the rule of a published evaluation:
//!
//! | rule | verdict | source |
//! |---|---|---|
//! | click `in_box` | the point lies in the target element's box, edges included | ScreenSpot (SeeClick's `bbox[0] <= x <= bbox[2]` test) |
//! | click `distance` | normalised distance to the ground-truth point ≤ 0.14 | AITW's 14% screen threshold, as OS-Atlas/UI-TARS score AndroidControl and GUIOdyssey's `CLICK_COORD_THRESHOLD` |
//! | click `box_or_distance` | either of the two | GUIOdyssey (`sam2_bbox` hit, else ≤ 0.14); OS-Atlas on AndroidControl (a11y box of the target, else 14%) |
//! | text `exact` | equal after trimming and case folding | AndroidControl-style exact typing |
//! | text `token_f1` | SQuAD token F1 strictly above 0.5 | the OS-Atlas/Aguvis type-action check |
//! | text `anls` | one contains the other, or 1 − Levenshtein/longer ≥ 0.5 | GUIOdyssey's `text_matching` (`TEXT_ANLS_THRESHOLD`) |
//!
//! Scrolls match on direction in our (content) convention: each loader converts its dataset's
//! convention first, so a flipped direction is always a miss. Open-app names match exactly
//! (case folded); navigation, wait, complete and impossible match on type alone.
//!
//! Type accuracy counts steps whose predicted kind equals the ground truth's; grounding accuracy
//! counts, among steps whose ground truth touches a point (click, long press), those predicted
//! with the same kind at a matching point; step success needs type and parameters to match.

use serde::{Deserialize, Serialize};

use crate::action::{Action, Point};
pub use crate::observation::NormBox;

/// The 14% of the screen (normalised distance) that AITW introduced.
pub const SCREEN_DISTANCE: f32 = 0.14;
/// Token F1 must be strictly above this.
pub const TOKEN_F1_THRESHOLD: f32 = 0.5;
/// GUIOdyssey's ANLS threshold (inclusive).
pub const ANLS_THRESHOLD: f32 = 0.5;

/// How a click or long press is judged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClickRule {
    InBox,
    Distance,
    BoxOrDistance,
}

impl ClickRule {
    pub const ALL: [ClickRule; 3] = [
        ClickRule::InBox,
        ClickRule::Distance,
        ClickRule::BoxOrDistance,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ClickRule::InBox => "in_box",
            ClickRule::Distance => "distance",
            ClickRule::BoxOrDistance => "box_or_distance",
        }
    }

    pub fn parse(name: &str) -> Option<ClickRule> {
        ClickRule::ALL.into_iter().find(|r| r.as_str() == name)
    }

    /// Whether `pred` hits a target at `gt` with box `gt_box`. Without a box, `in_box` misses
    /// and `box_or_distance` falls back to the distance.
    pub fn matches(self, pred: Point, gt: Point, gt_box: Option<&NormBox>) -> bool {
        let in_box = gt_box.is_some_and(|b| b.contains(pred));
        let near = pred.distance(gt) <= SCREEN_DISTANCE;
        match self {
            ClickRule::InBox => in_box,
            ClickRule::Distance => near,
            ClickRule::BoxOrDistance => in_box || near,
        }
    }
}

/// How typed text is judged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TextRule {
    Exact,
    TokenF1,
    Anls,
}

impl TextRule {
    pub const ALL: [TextRule; 3] = [TextRule::Exact, TextRule::TokenF1, TextRule::Anls];

    pub fn as_str(self) -> &'static str {
        match self {
            TextRule::Exact => "exact",
            TextRule::TokenF1 => "token_f1",
            TextRule::Anls => "anls",
        }
    }

    pub fn parse(name: &str) -> Option<TextRule> {
        TextRule::ALL.into_iter().find(|r| r.as_str() == name)
    }

    pub fn matches(self, pred: &str, gt: &str) -> bool {
        match self {
            TextRule::Exact => fold(pred) == fold(gt),
            TextRule::TokenF1 => token_f1(pred, gt) > TOKEN_F1_THRESHOLD,
            TextRule::Anls => {
                let (p, g) = (pred.trim(), gt.trim());
                p.contains(g) || g.contains(p) || anls(p, g) >= ANLS_THRESHOLD
            }
        }
    }
}

fn fold(s: &str) -> String {
    s.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

/// SQuAD's token F1: lower-cased, punctuation and the articles a/an/the removed, tokens split
/// on whitespace and compared as multisets. Two empty strings agree (1.0).
pub fn token_f1(pred: &str, gt: &str) -> f32 {
    let tokens = |s: &str| -> Vec<String> {
        s.to_lowercase()
            .chars()
            .map(|c| if c.is_alphanumeric() { c } else { ' ' })
            .collect::<String>()
            .split_whitespace()
            .filter(|t| !matches!(*t, "a" | "an" | "the"))
            .map(str::to_string)
            .collect()
    };
    let (p, mut g) = (tokens(pred), tokens(gt));
    if p.is_empty() || g.is_empty() {
        return if p.is_empty() && g.is_empty() {
            1.0
        } else {
            0.0
        };
    }
    let (np, ng) = (p.len() as f32, g.len() as f32);
    let mut common = 0usize;
    for t in &p {
        if let Some(i) = g.iter().position(|x| x == t) {
            g.swap_remove(i);
            common += 1;
        }
    }
    if common == 0 {
        return 0.0;
    }
    let (precision, recall) = (common as f32 / np, common as f32 / ng);
    2.0 * precision * recall / (precision + recall)
}

/// 1 − Levenshtein distance / longer length, on characters, case-sensitive (as GUIOdyssey).
pub fn anls(a: &str, b: &str) -> f32 {
    let longest = a.chars().count().max(b.chars().count());
    if longest == 0 {
        return 1.0;
    }
    1.0 - strsim::levenshtein(a, b) as f32 / longest as f32
}

/// A named set of rules.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rules {
    pub name: String,
    pub click: ClickRule,
    pub text: TextRule,
}

impl Rules {
    /// The presets, by the evaluation they reproduce.
    pub const PRESETS: [&'static str; 4] = ["screenspot", "os-atlas", "guiodyssey", "strict"];

    /// `screenspot`: point in box. `os-atlas`: box or 14%, token F1 > 0.5 (AndroidControl as
    /// OS-Atlas and UI-TARS report it). `guiodyssey`: box or 14%, ANLS ≥ 0.5. `strict`: point in
    /// box and exact text.
    pub fn preset(name: &str) -> Option<Rules> {
        let (click, text) = match name {
            "screenspot" => (ClickRule::InBox, TextRule::Exact),
            "os-atlas" => (ClickRule::BoxOrDistance, TextRule::TokenF1),
            "guiodyssey" => (ClickRule::BoxOrDistance, TextRule::Anls),
            "strict" => (ClickRule::InBox, TextRule::Exact),
            _ => return None,
        };
        Some(Rules {
            name: name.to_string(),
            click,
            text,
        })
    }
}

/// The verdict on one step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepVerdict {
    pub type_ok: bool,
    /// `None` when the ground truth touches no point.
    pub grounding: Option<bool>,
    pub success: bool,
    /// Why the step failed (`wrong type`, `click missed`, …), empty on success.
    pub reason: String,
}

impl StepVerdict {
    /// A step with no usable prediction (missing, unparsable, or the policy failed).
    pub fn miss(gt: &Action, reason: impl Into<String>) -> StepVerdict {
        StepVerdict {
            type_ok: false,
            grounding: gt.point().filter(|_| has_target_point(gt)).map(|_| false),
            success: false,
            reason: reason.into(),
        }
    }
}

fn has_target_point(a: &Action) -> bool {
    matches!(a, Action::Click { .. } | Action::LongPress { .. })
}

/// Judges `pred` against the ground truth `gt` (whose target element box is `gt_box`).
pub fn judge(rules: &Rules, gt: &Action, gt_box: Option<&NormBox>, pred: &Action) -> StepVerdict {
    let type_ok = gt.kind() == pred.kind();
    let (params_ok, reason) = if !type_ok {
        (
            false,
            format!("wrong type: {} for {}", pred.kind(), gt.kind()),
        )
    } else {
        match (gt, pred) {
            (Action::Click { x, y }, Action::Click { x: px, y: py })
            | (Action::LongPress { x, y }, Action::LongPress { x: px, y: py }) => {
                let ok = rules
                    .click
                    .matches(Point::new(*px, *py), Point::new(*x, *y), gt_box);
                (ok, if ok { "" } else { "point missed" }.to_string())
            }
            (Action::Scroll { direction: g, .. }, Action::Scroll { direction: p, .. }) => {
                let ok = g == p;
                let why = format!("scrolled {} for {}", p.as_str(), g.as_str());
                (ok, if ok { String::new() } else { why })
            }
            (Action::InputText { text: g }, Action::InputText { text: p }) => {
                let ok = rules.text.matches(p, g);
                (ok, if ok { "" } else { "text differs" }.to_string())
            }
            (Action::OpenApp { app: g }, Action::OpenApp { app: p }) => {
                let ok = fold(g) == fold(p);
                (ok, if ok { "" } else { "other app" }.to_string())
            }
            _ => (true, String::new()),
        }
    };
    StepVerdict {
        type_ok,
        grounding: has_target_point(gt).then_some(type_ok && params_ok),
        success: type_ok && params_ok,
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::ScrollDirection;

    #[test]
    fn box_edges_are_inside_and_just_beyond_is_out() {
        let b = NormBox::new(0.2, 0.4, 0.6, 0.5);
        let gt = Point::new(0.4, 0.45);
        for edge in [
            Point::new(0.2, 0.45),
            Point::new(0.6, 0.45),
            Point::new(0.4, 0.4),
            Point::new(0.4, 0.5),
            Point::new(0.6, 0.5),
        ] {
            assert!(ClickRule::InBox.matches(edge, gt, Some(&b)), "{edge:?}");
        }
        assert!(!ClickRule::InBox.matches(Point::new(0.6001, 0.45), gt, Some(&b)));
        assert!(!ClickRule::InBox.matches(Point::new(0.4, 0.3999), gt, Some(&b)));
        assert!(
            !ClickRule::InBox.matches(gt, gt, None),
            "no box, no in-box hit"
        );
    }

    #[test]
    fn fourteen_percent_boundary() {
        let gt = Point::new(0.5, 0.5);
        assert!(ClickRule::Distance.matches(Point::new(0.5, 0.639), gt, None));
        assert!(!ClickRule::Distance.matches(Point::new(0.5, 0.641), gt, None));
        // Diagonal: 0.1 x 0.1 is 0.1414 away: just outside.
        assert!(!ClickRule::Distance.matches(Point::new(0.6, 0.6), gt, None));
        assert!(ClickRule::Distance.matches(Point::new(0.598, 0.598), gt, None));
        // box_or_distance: far from the point but inside a large box still counts.
        let b = NormBox::new(0.0, 0.0, 1.0, 0.9);
        assert!(ClickRule::BoxOrDistance.matches(Point::new(0.9, 0.1), gt, Some(&b)));
        assert!(!ClickRule::BoxOrDistance.matches(Point::new(0.9, 0.95), gt, Some(&b)));
    }

    #[test]
    fn token_f1_exactly_half_is_a_miss() {
        assert_eq!(token_f1("buy milk", "buy eggs"), 0.5);
        assert!(!TextRule::TokenF1.matches("buy milk", "buy eggs"));
        assert!(TextRule::TokenF1.matches("buy fresh milk", "buy milk"));
        assert!(TextRule::TokenF1.matches("The Meeting!", "meeting"));
        assert_eq!(token_f1("", ""), 1.0);
        assert_eq!(token_f1("x", ""), 0.0);
    }

    #[test]
    fn anls_and_exact() {
        assert!(TextRule::Anls.matches("hello world", "hello"), "substring");
        // 1 - 2/4 = 0.5: inclusive threshold.
        assert_eq!(anls("abcd", "abxy"), 0.5);
        assert!(TextRule::Anls.matches("abcd", "abxy"));
        assert!(!TextRule::Anls.matches("abcd", "axyz"));
        assert!(TextRule::Exact.matches("  Hello  World ", "hello world"));
        assert!(!TextRule::Exact.matches("hello", "hello!"));
    }

    #[test]
    fn flipped_scroll_is_a_miss() {
        let rules = Rules::preset("guiodyssey").unwrap();
        let gt = Action::scroll(ScrollDirection::Down);
        let v = judge(&rules, &gt, None, &Action::scroll(ScrollDirection::Up));
        assert!(v.type_ok && !v.success, "{v:?}");
        assert!(v.grounding.is_none());
        assert!(judge(&rules, &gt, None, &Action::scroll(ScrollDirection::Down)).success);
    }

    #[test]
    fn judge_counts_type_grounding_and_success() {
        let rules = Rules::preset("screenspot").unwrap();
        let b = NormBox::new(0.1, 0.1, 0.2, 0.2);
        let gt = Action::click(0.15, 0.15);
        let hit = judge(&rules, &gt, Some(&b), &Action::click(0.2, 0.2));
        assert_eq!(
            (hit.type_ok, hit.grounding, hit.success),
            (true, Some(true), true)
        );
        let long = judge(
            &rules,
            &gt,
            Some(&b),
            &Action::LongPress { x: 0.15, y: 0.15 },
        );
        assert_eq!((long.type_ok, long.grounding), (false, Some(false)));
        let back = judge(&rules, &Action::NavigateBack, None, &Action::NavigateBack);
        assert!(back.success && back.grounding.is_none());
        assert_eq!(StepVerdict::miss(&gt, "missing").grounding, Some(false));
    }

    #[test]
    fn presets_and_names_round_trip() {
        for p in Rules::PRESETS {
            assert_eq!(Rules::preset(p).unwrap().name, p);
        }
        assert!(Rules::preset("nope").is_none());
        for r in ClickRule::ALL {
            assert_eq!(ClickRule::parse(r.as_str()), Some(r));
        }
        for r in TextRule::ALL {
            assert_eq!(TextRule::parse(r.as_str()), Some(r));
        }
    }
}
