//! Integration tests of `sega-actors`.

mod engine;
mod eval;
mod hindsight;
mod learner;
mod learner_actor;
mod memory;
mod model;
mod rollout;
mod sim;

/// SimWorld at 360x800, no chaos, no delay: the env of the model-policy rollouts (small screens
/// keep the vision tower's share of two cores small).
pub fn small_sim() -> std::sync::Arc<sega_actors::rollout::SimFactory> {
    small_sim_with_delay(std::time::Duration::ZERO)
}

/// SimWorld at 360x800, no chaos, each step taking at least `step_delay`.
pub fn small_sim_with_delay(
    step_delay: std::time::Duration,
) -> std::sync::Arc<sega_actors::rollout::SimFactory> {
    std::sync::Arc::new(sega_actors::rollout::SimFactory {
        sim: sega_actors::emulator::sim::SimConfig {
            width: 360,
            height: 800,
            ..Default::default()
        },
        chaos: sega_actors::emulator::chaos::ChaosConfig::default(),
        step_delay,
    })
}

/// The first screen of the first `prefix` task of suite `seed`, at 360x800.
pub fn small_first_screen(
    seed: u64,
    prefix: &str,
) -> (
    sega_actors::task::TaskInstance,
    sega_actors::observation::Observation,
) {
    use sega_actors::emulator::env::Env;
    let task = sega_actors::emulator::sim::tasks::suite(seed, 1, &[prefix.to_string()]).remove(0);
    let mut sim =
        sega_actors::emulator::sim::SimWorld::new(sega_actors::emulator::sim::SimConfig {
            width: 360,
            height: 800,
            ..Default::default()
        });
    let obs = sim.reset(&task).unwrap();
    (task, obs)
}
