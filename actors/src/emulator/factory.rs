//! Environment factories: what builds a worker's environment and the verifier's judge.

use std::time::Duration;

use crate::action::Action;
use crate::emulator::chaos::{ChaosConfig, ChaosEnv};
use crate::emulator::env::{EmulatorError, Env, StepOutcome, TaskJudge};
use crate::emulator::sim::{SimConfig, SimWorld};
use crate::observation::Observation;
use crate::task::{StateProbe, TaskInstance};
use crate::verifier::hindsight::Hindsight;

/// Builds environments for workers and judges for the verifier.
pub trait EnvFactory: Send + Sync + 'static {
    /// A fresh environment for worker `slot`, incarnation `incarnation` (restarts count up).
    fn env(&self, slot: usize, incarnation: u32) -> Result<Box<dyn Env>, EmulatorError>;
    /// Judges task instances for the verifier.
    fn judge(&self) -> Box<dyn TaskJudge + Send>;
    /// How the verifier establishes the sub-goals an episode reached (goal-shifting); none by
    /// default.
    fn hindsight(&self) -> Hindsight {
        Hindsight::Off
    }
    /// Whether a device can be opened now, asked (blocking) before a failed worker is started
    /// again. A local device always says yes and is tried; a node's host answers a greeting.
    fn reachable(&self) -> Result<(), EmulatorError> {
        Ok(())
    }
}

/// SimWorld devices, optionally with injected faults.
pub struct SimFactory {
    pub sim: SimConfig,
    pub chaos: ChaosConfig,
    /// Extra simulated device latency per step (emulators are slow; the benchmark uses this).
    pub step_delay: Duration,
}

/// SimWorld with a fixed extra latency per step.
struct Delayed<E> {
    inner: E,
    delay: Duration,
}

impl<E: Env> Env for Delayed<E> {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        self.inner.reset(task)
    }
    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        self.inner.observe()
    }
    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        std::thread::sleep(self.delay);
        self.inner.step(action)
    }
    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        self.inner.probe()
    }
    fn close(&mut self) -> Result<(), EmulatorError> {
        self.inner.close()
    }
}

impl EnvFactory for SimFactory {
    fn env(&self, slot: usize, incarnation: u32) -> Result<Box<dyn Env>, EmulatorError> {
        let sim = SimWorld::new(self.sim.clone());
        let stream = ((slot as u64) << 32) | u64::from(incarnation);
        let env: Box<dyn Env> = match (self.chaos.is_active(), self.step_delay.is_zero()) {
            (false, true) => Box::new(sim),
            (false, false) => Box::new(Delayed {
                inner: sim,
                delay: self.step_delay,
            }),
            (true, true) => Box::new(ChaosEnv::new(sim, self.chaos.clone(), stream)),
            (true, false) => Box::new(ChaosEnv::new(
                Delayed {
                    inner: sim,
                    delay: self.step_delay,
                },
                self.chaos.clone(),
                stream,
            )),
        };
        Ok(env)
    }

    fn judge(&self) -> Box<dyn TaskJudge + Send> {
        Box::new(SimWorld::new(self.sim.clone()))
    }

    fn hindsight(&self) -> Hindsight {
        Hindsight::Replay(self.sim.clone())
    }
}
