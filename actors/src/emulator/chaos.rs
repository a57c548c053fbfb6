//! Seeded fault injection (`--chaos`): an [`Env`] wrapper that, per episode, may pick one fault
//! and inject it at a random step — a panic, a hang (the step sleeps far past the step
//! timeout), a slow step, or an environment error — so the supervisor's recovery can be tested
//! and demonstrated. `memory=RATE` also makes the Memory actor's thread panic (per episode
//! remembered), as a real bug in it would, so its restart is exercised under load.

use std::str::FromStr;
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::action::Action;
use crate::emulator::env::{EmulatorError, Env, StepOutcome};
use crate::observation::Observation;
use crate::task::{splitmix64, StateProbe, TaskInstance};
use crate::telemetry;

/// The kinds of fault.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    Panic,
    Hang,
    Slow,
    Error,
}

impl Fault {
    pub fn as_str(self) -> &'static str {
        match self {
            Fault::Panic => "panic",
            Fault::Hang => "hang",
            Fault::Slow => "slow",
            Fault::Error => "error",
        }
    }
}

/// Per-episode probabilities of each fault, and how long hangs and slow steps last.
#[derive(Clone, Debug, PartialEq)]
pub struct ChaosConfig {
    pub panic: f64,
    pub hang: f64,
    pub slow: f64,
    pub error: f64,
    /// Per remembered episode: the Memory thread panics with the batch it holds.
    pub memory: f64,
    pub hang_for: Duration,
    pub slow_for: Duration,
    pub seed: u64,
}

impl Default for ChaosConfig {
    fn default() -> ChaosConfig {
        ChaosConfig {
            panic: 0.0,
            hang: 0.0,
            slow: 0.0,
            error: 0.0,
            memory: 0.0,
            hang_for: Duration::from_secs(60),
            slow_for: Duration::from_millis(300),
            seed: 0,
        }
    }
}

impl ChaosConfig {
    /// The same rate for every kind of environment fault (the Memory fault is named alone).
    pub fn uniform(rate: f64, seed: u64) -> ChaosConfig {
        ChaosConfig {
            panic: rate,
            hang: rate,
            slow: rate,
            error: rate,
            seed,
            ..ChaosConfig::default()
        }
    }

    pub fn is_active(&self) -> bool {
        self.panic + self.hang + self.slow + self.error > 0.0
    }
}

/// The Memory fault's dice: one throw per remembered episode. Each incarnation of the Memory
/// thread throws from a stream of its own, so a restarted memory does not replay the throw
/// that killed its predecessor.
#[derive(Debug)]
pub struct MemoryFaults {
    rate: f64,
    rng: ChaCha8Rng,
}

impl MemoryFaults {
    pub fn new(rate: f64, seed: u64) -> MemoryFaults {
        static INCARNATIONS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = INCARNATIONS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        MemoryFaults {
            rate,
            rng: ChaCha8Rng::seed_from_u64(splitmix64(seed ^ splitmix64(n ^ 0x6d656d))),
        }
    }

    /// Panics (an injected fault) with probability `rate` for each of `episodes`.
    pub fn strike(&mut self, episodes: usize) {
        if self.rate <= 0.0 {
            return;
        }
        for _ in 0..episodes {
            if self.rng.random_bool(self.rate) {
                metrics::counter!(telemetry::CHAOS, "kind" => "memory").increment(1);
                panic!("chaos: injected memory panic");
            }
        }
    }
}

impl FromStr for ChaosConfig {
    type Err = String;

    /// `0.1` (every environment kind at 10%) or
    /// `panic=0.1,hang=0.05,slow=0.1,error=0.1,memory=0.01[,seed=7]`.
    fn from_str(s: &str) -> Result<ChaosConfig, String> {
        let mut cfg = ChaosConfig::default();
        if let Ok(rate) = s.trim().parse::<f64>() {
            if !(0.0..=1.0).contains(&rate) {
                return Err(format!("chaos rate {rate} is outside [0, 1]"));
            }
            return Ok(ChaosConfig::uniform(rate, 0));
        }
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (k, v) = part
                .split_once('=')
                .ok_or_else(|| format!("chaos entry {part:?} is not kind=rate"))?;
            if k == "seed" {
                cfg.seed = v
                    .parse()
                    .map_err(|_| format!("chaos seed {v:?} is not a number"))?;
                continue;
            }
            let rate: f64 = v
                .parse()
                .map_err(|_| format!("chaos rate {v:?} for {k} is not a number"))?;
            if !(0.0..=1.0).contains(&rate) {
                return Err(format!("chaos rate {rate} for {k} is outside [0, 1]"));
            }
            match k {
                "panic" => cfg.panic = rate,
                "hang" => cfg.hang = rate,
                "slow" => cfg.slow = rate,
                "error" => cfg.error = rate,
                "memory" => cfg.memory = rate,
                other => {
                    return Err(format!(
                        "unknown chaos kind {other:?} (panic, hang, slow, error, memory, seed)"
                    ))
                }
            }
        }
        Ok(cfg)
    }
}

/// An environment with seeded faults.
pub struct ChaosEnv<E> {
    inner: E,
    cfg: ChaosConfig,
    rng: ChaCha8Rng,
    /// The fault planned for this episode and the step it strikes at.
    planned: Option<(Fault, u32)>,
    step: u32,
}

impl<E: Env> ChaosEnv<E> {
    /// `stream` separates the fault sequences of different workers and incarnations.
    pub fn new(inner: E, cfg: ChaosConfig, stream: u64) -> ChaosEnv<E> {
        let rng = ChaCha8Rng::seed_from_u64(splitmix64(cfg.seed ^ splitmix64(stream)));
        ChaosEnv {
            inner,
            cfg,
            rng,
            planned: None,
            step: 0,
        }
    }

    fn strike(&mut self) -> Result<(), EmulatorError> {
        let Some((fault, at)) = self.planned else {
            return Ok(());
        };
        if self.step != at {
            return Ok(());
        }
        self.planned = None;
        metrics::counter!(telemetry::CHAOS, "kind" => fault.as_str()).increment(1);
        match fault {
            Fault::Panic => panic!("chaos: injected worker panic at step {at}"),
            Fault::Hang => {
                std::thread::sleep(self.cfg.hang_for);
                Err(EmulatorError::Timeout {
                    op: "chaos hang",
                    ms: self.cfg.hang_for.as_millis() as u64,
                })
            }
            Fault::Slow => {
                std::thread::sleep(self.cfg.slow_for);
                Ok(())
            }
            Fault::Error => Err(EmulatorError::device(
                "step",
                format!("chaos: injected environment error at step {at}"),
            )),
        }
    }
}

impl<E: Env> Env for ChaosEnv<E> {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        self.step = 0;
        let c = &self.cfg;
        let draw: f64 = self.rng.random();
        let fault = [
            (Fault::Panic, c.panic),
            (Fault::Hang, c.hang),
            (Fault::Slow, c.slow),
            (Fault::Error, c.error),
        ]
        .into_iter()
        .scan(0.0, |acc, (f, p)| {
            *acc += p;
            Some((f, *acc))
        })
        .find(|(_, cum)| draw < *cum)
        .map(|(f, _)| f);
        let at = self.rng.random_range(0..task.step_budget.clamp(1, 4));
        self.planned = fault.map(|f| (f, at));
        self.inner.reset(task)
    }

    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        self.inner.observe()
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        self.strike()?;
        self.step += 1;
        self.inner.step(action)
    }

    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        self.inner.probe()
    }

    fn close(&mut self) -> Result<(), EmulatorError> {
        self.inner.close()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_rates() {
        let c: ChaosConfig = "0.1".parse().unwrap();
        assert_eq!((c.panic, c.hang, c.slow, c.error), (0.1, 0.1, 0.1, 0.1));
        let c: ChaosConfig = "panic=0.2, error=0.05,seed=9".parse().unwrap();
        assert_eq!((c.panic, c.hang, c.error, c.seed), (0.2, 0.0, 0.05, 9));
        assert!("boom=0.1"
            .parse::<ChaosConfig>()
            .unwrap_err()
            .contains("unknown chaos kind"));
        assert!("panic=2"
            .parse::<ChaosConfig>()
            .unwrap_err()
            .contains("outside"));
        assert!("1.5".parse::<ChaosConfig>().is_err());
    }
}
