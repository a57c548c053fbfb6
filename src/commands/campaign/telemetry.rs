//! The campaign's Prometheus metrics (the dashboard's Campaign row).

use metrics::{counter, gauge};

use super::phase::{Marker, Phase};

use sega_actors::telemetry::{
    CAMPAIGN_PHASE as PHASE, CAMPAIGN_PHASES as PHASES, CAMPAIGN_PHASE_SECONDS as PHASE_SECONDS,
    CAMPAIGN_ROUND as ROUND, CAMPAIGN_SUCCESS as SUCCESS,
};

const ALL: [Phase; 7] = [
    Phase::Init,
    Phase::Rollout,
    Phase::Data,
    Phase::Sft,
    Phase::Grpo,
    Phase::Merge,
    Phase::Eval,
];

/// The round and phase now running (the phase gauge is 1 for it, 0 for the others).
pub fn phase_started(variant: &str, round: u32, phase: Phase) {
    gauge!(ROUND, "variant" => variant.to_string()).set(f64::from(round));
    for p in ALL {
        let on = if p == phase { 1.0 } else { 0.0 };
        gauge!(PHASE, "phase" => p.as_str()).set(on);
    }
}

/// A finished phase: its count and wall time, and an evaluation's held-out success.
pub fn phase_done(m: &Marker) {
    counter!(PHASES, "phase" => m.phase.as_str()).increment(1);
    gauge!(PHASE_SECONDS, "phase" => m.phase.as_str()).set(m.wall_s);
    gauge!(PHASE, "phase" => m.phase.as_str()).set(0.0);
    if m.phase == Phase::Eval {
        if let Some(rate) = success(&m.summary) {
            gauge!(SUCCESS, "variant" => m.variant.clone(), "round" => m.round.to_string())
                .set(rate);
        }
    }
}

/// Held-out success (0-1) of an evaluation marker's summary.
pub fn success(summary: &serde_json::Value) -> Option<f64> {
    let total = &summary["online"]["total"];
    let episodes = total["episodes"].as_f64()?;
    (episodes > 0.0).then(|| total["success"].as_f64().unwrap_or(0.0) / episodes)
}
