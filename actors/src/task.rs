//! Tasks as the rest of the system sees them: a [`TaskInstance`] names a template and a seed,
//! and everything else (instruction, step budget, success check, sub-goals) is derived from
//! them by the backend's task suite, so an instance can be dispatched, recorded and replayed by
//! value.
//!
//! The contract follows AndroidWorld: per-instance seeds derive from (suite seed, template,
//! instance index); the step budget is 10 x the task's complexity; success is a pure function
//! of the final [`StateProbe`] against the initial one and counts only when the agent itself
//! declared the episode finished.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::emulator::sim::state::PhoneData;

/// What kind of work a task asks for (AndroidWorld's task tags, trimmed to what SimWorld has).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    DataEntry,
    Toggle,
    Deletion,
    Search,
    Retrieval,
    Editing,
    Navigation,
    Verification,
}

/// One task instance: enough to rebuild the task exactly.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskInstance {
    /// The template's name, e.g. `contacts.add`.
    pub template: String,
    /// The instance index within its template in the suite.
    pub index: u32,
    /// The per-instance seed (derived with [`instance_seed`]).
    pub seed: u64,
    /// The natural-language instruction given to the agent.
    pub instruction: String,
    /// AndroidWorld-style complexity (1–12); the step budget is 10x this.
    pub complexity: u32,
    pub step_budget: u32,
    /// The app family (`settings`, `contacts`, …, or `cross_app`).
    pub family: String,
    pub kinds: Vec<TaskKind>,
    /// The apps the task touches.
    pub apps: Vec<String>,
    /// The sampled parameters, for the record.
    pub params: serde_json::Value,
}

/// The state an environment exposes for verification: cheap to gather, serialisable, and all a
/// success check or sub-goal may look at.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StateProbe {
    /// Device time, milliseconds since the episode started.
    pub time_ms: u64,
    /// The foreground app's package (`None` on the home screen or when unknown).
    pub foreground: Option<String>,
    /// The current screen (SimWorld route or Android activity).
    pub screen: String,
    /// All text on the screen now.
    pub screen_text: Vec<String>,
    /// Editable fields on the screen: resource id -> current text (unsaved drafts).
    pub fields: BTreeMap<String, String>,
    /// Whether the soft keyboard is showing.
    pub keyboard: bool,
    /// The apps' data.
    pub device: PhoneData,
}

impl StateProbe {
    /// Whether `needle` appears (case-insensitively) in any text on the screen.
    pub fn screen_has(&self, needle: &str) -> bool {
        let n = needle.to_lowercase();
        self.screen_text
            .iter()
            .any(|t| t.to_lowercase().contains(&n))
    }
}

/// A check's verdict: a score in `[0, 1]` (composite tasks give partial credit per part) and,
/// for the record, which parts held.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    pub score: f32,
    pub parts: Vec<(String, bool)>,
}

impl Verdict {
    /// A verdict from named parts: the score is the fraction that hold.
    pub fn from_parts(parts: Vec<(String, bool)>) -> Verdict {
        let score = if parts.is_empty() {
            0.0
        } else {
            parts.iter().filter(|(_, ok)| *ok).count() as f32 / parts.len() as f32
        };
        Verdict { score, parts }
    }

    pub fn all(parts: &[(&str, bool)]) -> Verdict {
        Verdict::from_parts(parts.iter().map(|(n, ok)| (n.to_string(), *ok)).collect())
    }

    pub fn passed(&self) -> bool {
        self.score >= 1.0 - 1e-6
    }
}

/// Derives a per-instance seed from (suite seed, template name, instance index), stable across
/// platforms and Rust versions (FNV-1a over the name, then SplitMix64 mixing).
pub fn instance_seed(suite_seed: u64, template: &str, index: u32) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in template.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    splitmix64(splitmix64(suite_seed ^ h) ^ u64::from(index))
}

/// One round of SplitMix64: a cheap, well-mixed bijection on u64.
pub fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// Normalised similarity of two strings in `[0, 1]` (1 − Levenshtein distance / longer length,
/// on lower-cased, whitespace-collapsed text): the fuzzy match AndroidWorld uses for free text,
/// where ≥ 0.9 counts as equal.
pub fn text_similarity(a: &str, b: &str) -> f32 {
    let norm = |s: &str| {
        s.split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
            .to_lowercase()
    };
    let (a, b) = (norm(a), norm(b));
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    let longest = a.len().max(b.len());
    if longest == 0 {
        return 1.0;
    }
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, ca) in a.iter().enumerate() {
        cur[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    1.0 - prev[b.len()] as f32 / longest as f32
}

/// Free-text equality as AndroidWorld judges it (similarity ≥ 0.9).
pub fn fuzzy_eq(a: &str, b: &str) -> bool {
    text_similarity(a, b) >= 0.9
}

/// Matches an agent's answer against the expected one the way AndroidWorld's information
/// retrieval tasks do: both are split on commas and matched item by item (order-insensitive),
/// numbers with a small tolerance, everything else fuzzily.
///
/// ```
/// use sega_actors::task::answer_matches;
/// assert!(answer_matches("Gym, dentist appointment", "Dentist appointment, Gym"));
/// assert!(answer_matches("$1,250.50", "1250.5"));
/// assert!(!answer_matches("41", "42"));
/// ```
pub fn answer_matches(given: &str, expected: &str) -> bool {
    let items = |s: &str| -> Vec<String> {
        split_items(s)
            .into_iter()
            .map(|p| p.trim().trim_end_matches('.').to_string())
            .filter(|p| !p.is_empty())
            .collect()
    };
    let (mut given, expected) = (items(given), items(expected));
    if given.len() != expected.len() {
        return false;
    }
    for e in &expected {
        let pos = given.iter().position(|g| item_matches(g, e));
        match pos {
            Some(i) => {
                given.swap_remove(i);
            }
            None => return false,
        }
    }
    true
}

/// Splits an answer on commas, except thousands separators (`1,250.50` is one number).
fn split_items(s: &str) -> Vec<&str> {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut start = 0;
    for (i, &c) in b.iter().enumerate() {
        if c != b',' {
            continue;
        }
        let thousands = i > 0
            && b[i - 1].is_ascii_digit()
            && b.len() >= i + 4
            && b[i + 1..i + 4].iter().all(u8::is_ascii_digit)
            && b.get(i + 4).is_none_or(|n| !n.is_ascii_digit());
        if !thousands {
            out.push(&s[start..i]);
            start = i + 1;
        }
    }
    out.push(&s[start..]);
    out
}

fn item_matches(given: &str, expected: &str) -> bool {
    let num = |s: &str| {
        s.trim_start_matches(['$', '€', '£'])
            .replace(',', "")
            .parse::<f64>()
            .ok()
    };
    match (num(given), num(expected)) {
        // Half a cent absolute, or 0.01% relative for large numbers.
        (Some(g), Some(e)) => (g - e).abs() <= 5e-3_f64.max(1e-4 * e.abs()),
        _ => fuzzy_eq(given, expected),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_stable_and_distinct() {
        // Pinned: changing the derivation silently changes every suite.
        assert_eq!(
            instance_seed(0, "contacts.add", 0),
            instance_seed(0, "contacts.add", 0)
        );
        assert_ne!(
            instance_seed(0, "contacts.add", 0),
            instance_seed(0, "contacts.add", 1)
        );
        assert_ne!(
            instance_seed(0, "contacts.add", 0),
            instance_seed(1, "contacts.add", 0)
        );
        assert_ne!(
            instance_seed(0, "contacts.add", 0),
            instance_seed(0, "contacts.delete", 0)
        );
        assert_eq!(splitmix64(0), 0xe220_a839_7b1d_cdaf);
    }

    #[test]
    fn fuzzy_text() {
        assert_eq!(text_similarity("kitten", "sitting"), 1.0 - 3.0 / 7.0);
        assert!(fuzzy_eq("Buy milk and eggs", "buy  milk and eggs"));
        assert!(!fuzzy_eq("Buy milk", "Sell milk"));
        assert_eq!(text_similarity("", ""), 1.0);
    }

    #[test]
    fn answers() {
        assert!(answer_matches("42", "42.0"));
        assert!(answer_matches("$1,250.50", "1250.5"));
        assert!(answer_matches("Dentist, Gym", "gym, dentist"));
        assert!(
            answer_matches("3,5", "5, 3"),
            "digits around a comma that is no separator"
        );
        assert!(!answer_matches("Dentist", "Dentist, Gym"));
        assert!(!answer_matches("41", "42"));
    }

    #[test]
    fn verdict_scores_parts() {
        let v = Verdict::all(&[("a", true), ("b", false)]);
        assert_eq!(v.score, 0.5);
        assert!(!v.passed());
        assert!(Verdict::all(&[("a", true)]).passed());
        assert!(!Verdict::from_parts(vec![]).passed());
    }
}
