//! Episodic memory M^EPI (paper §4.1): the transitions m_k = ⟨o_k, a_k, o_{k+1}⟩ of the
//! running episode, of which the prompt sees the sliding window C^epi_t = [m_k] for
//! k = ε..t−1, ε = max(1, t−H).
//!
//! The window lives with the episode in its worker (it is short-lived and per-episode), so it
//! survives a Memory actor restart. Observations enter it as short text summaries — the app
//! and the screen's title — because that is what the prompt renders; the screenshots stay in
//! the run directory.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::action::Action;
use crate::observation::{Observation, UiElement};

/// One rendered transition m_k.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Transition {
    /// k, 1-based as in the paper.
    pub step: u32,
    /// Summary of o_k.
    pub before: String,
    /// a_k as [`Action::describe`] writes it.
    pub action: String,
    /// The label of the element a_k touched, when the screen's UI tree names one.
    pub target: Option<String>,
    /// Summary of o_{k+1}.
    pub after: String,
}

/// H of the episodic window unless a memory configures it: the released SE-GA code's 10.
pub const DEFAULT_HORIZON: usize = 10;

/// The sliding window of the last `horizon` transitions of one episode.
#[derive(Clone, Debug)]
pub struct EpisodicWindow {
    horizon: usize,
    recorded: u32,
    window: VecDeque<Transition>,
}

impl EpisodicWindow {
    /// A window of horizon H (at least 1).
    pub fn new(horizon: usize) -> EpisodicWindow {
        let horizon = horizon.max(1);
        EpisodicWindow {
            horizon,
            recorded: 0,
            window: VecDeque::with_capacity(horizon),
        }
    }

    /// Records m_k for the step just taken; the oldest falls out past H.
    pub fn push(&mut self, before: &Observation, action: &Action, after: &Observation) {
        self.recorded += 1;
        if self.window.len() == self.horizon {
            self.window.pop_front();
        }
        self.window.push_back(Transition {
            step: self.recorded,
            before: describe_screen(before),
            action: action.describe(),
            target: target_label(before, action),
            after: describe_screen(after),
        });
    }

    /// C^epi_t: the window, oldest first. At time step t (1-based, t−1 transitions recorded)
    /// it holds m_ε..m_{t−1} with ε = max(1, t−H).
    pub fn context(&self) -> Vec<Transition> {
        self.window.iter().cloned().collect()
    }

    /// Transitions recorded so far in the episode (t − 1).
    pub fn recorded(&self) -> u32 {
        self.recorded
    }
}

/// The window's first step index ε for time step `t` (1-based) and horizon `h`.
pub fn window_start(t: u32, h: u32) -> u32 {
    1.max(t.saturating_sub(h))
}

/// A short summary of a screen: the app (last part of its package) and the screen's title.
pub fn describe_screen(obs: &Observation) -> String {
    let app = obs
        .foreground
        .as_deref()
        .map(app_label)
        .unwrap_or_else(|| "unknown app".to_string());
    match screen_title(obs.elements()) {
        Some(title) if !title.eq_ignore_ascii_case(&app) => format!("{app} › {title}"),
        _ => app,
    }
}

fn app_label(package: &str) -> String {
    let last = package.rsplit('.').next().unwrap_or(package);
    let mut chars = last.chars();
    match chars.next() {
        Some(c) => c.to_uppercase().chain(chars).collect(),
        None => package.to_string(),
    }
}

/// Android toolbars name their title view `…:id/title` (or `…:id/toolbar_title`).
fn screen_title(elements: &[UiElement]) -> Option<String> {
    elements
        .iter()
        .find(|e| {
            let id = e.resource_id.rsplit('/').next().unwrap_or("");
            (id == "title" || id == "toolbar_title") && !e.text.trim().is_empty()
        })
        .map(|e| e.text.trim().to_string())
}

/// The label (text, else content description) of the smallest element under a click or long
/// press, when the observation has a UI tree.
pub fn target_label(obs: &Observation, action: &Action) -> Option<String> {
    let p = action.point()?;
    let (w, h) = (obs.width() as f32, obs.height() as f32);
    let (x, y) = (p.x * w, p.y * h);
    obs.elements()
        .iter()
        .filter(|e| {
            let b = &e.bounds;
            (b.left as f32) <= x
                && x < b.right as f32
                && (b.top as f32) <= y
                && y < b.bottom as f32
                && !(e.text.trim().is_empty() && e.content_desc.trim().is_empty())
        })
        .min_by_key(|e| (e.bounds.right - e.bounds.left) * (e.bounds.bottom - e.bounds.top))
        .map(|e| {
            let t = e.text.trim();
            if t.is_empty() {
                e.content_desc.trim().to_string()
            } else {
                t.to_string()
            }
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_start_matches_the_paper() {
        // ε = max(1, t − H)
        assert_eq!(window_start(1, 10), 1);
        assert_eq!(window_start(5, 10), 1);
        assert_eq!(window_start(11, 10), 1);
        assert_eq!(window_start(12, 10), 2);
        assert_eq!(window_start(30, 10), 20);
        assert_eq!(window_start(4, 2), 2);
    }

    #[test]
    fn app_labels_come_from_packages() {
        assert_eq!(app_label("com.android.settings"), "Settings");
        assert_eq!(app_label("org.sega.expenses"), "Expenses");
        assert_eq!(app_label(""), "");
    }
}
