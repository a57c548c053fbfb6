//! Writes recorded SimWorld episodes ([`super::fixtures`]) out in every benchmark format:
//! ScreenSpot, AndroidControl and GUI-Odyssey, each through its own module.

use std::path::Path;

use super::fixtures::RecordedEpisode;
use super::EvalError;

/// What [`write_all`] wrote.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FixtureSummary {
    pub episodes: usize,
    pub screenspot_samples: usize,
    pub android_control_episodes: usize,
    pub odyssey_episodes: usize,
}

/// Writes every format under `out`: `screenspot/`, `android_control/`, `guiodyssey/`.
pub fn write_all(out: &Path, episodes: &[RecordedEpisode]) -> Result<FixtureSummary, EvalError> {
    Ok(FixtureSummary {
        episodes: episodes.len(),
        screenspot_samples: super::screenspot::write(&out.join("screenspot"), episodes)?,
        android_control_episodes: super::android_control::write(
            &out.join("android_control"),
            episodes,
        )?,
        odyssey_episodes: super::odyssey::write(&out.join("guiodyssey"), episodes)?,
    })
}
