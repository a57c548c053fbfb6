//! The plain-threads rollout: N OS threads, each owning one environment and one policy, pull
//! task instances from a shared queue and play them with the synchronous episode loop.
//!
//! It is the baseline the actor runtime is measured against (same env, same policy, no
//! supervision, no batching), and what `segactl rollout` runs until the actor runtime lands.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::thread;

use crate::action::Action;
use crate::emulator::env::{EmulatorError, Env, StepOutcome, TaskJudge};
use crate::emulator::episode::{run_episode, EpisodeError, StepHook};
use crate::inference::policy::Policy;
use crate::observation::Observation;
use crate::rollout::{EnvFactory, PolicyFactory};
use crate::task::TaskInstance;
use crate::task::{StateProbe, Verdict};
use crate::trajectory::EpisodeRecord;

/// One unit of work: a task instance and its replica index within its group.
#[derive(Clone, Debug)]
pub struct Assignment {
    pub task: TaskInstance,
    pub replica: u32,
}

/// What a worker thread reports.
pub enum Report {
    Done(Box<EpisodeRecord>),
    Failed {
        assignment: Box<Assignment>,
        error: EpisodeError,
    },
}

/// Builds a worker's environment, policy and per-step hook.
pub trait WorkerFactory: Send + Sync {
    type Env: Env + TaskJudge;
    fn env(&self, worker: usize) -> Self::Env;
    fn policy(&self, worker: usize) -> Box<dyn Policy>;
    fn hook(&self, worker: usize) -> Box<dyn StepHook + Send>;
}

/// Plays every assignment on `workers` threads; reports arrive on the returned channel in
/// completion order, and the channel closes when all are done.
pub fn run<F: WorkerFactory + 'static>(
    factory: Arc<F>,
    assignments: Vec<Assignment>,
    workers: usize,
) -> mpsc::Receiver<Report> {
    let (tx, rx) = mpsc::channel();
    let queue = Arc::new(assignments);
    let next = Arc::new(AtomicUsize::new(0));
    for w in 0..workers.max(1) {
        let (tx, queue, next, factory) = (tx.clone(), queue.clone(), next.clone(), factory.clone());
        thread::Builder::new()
            .name(format!("env-worker-{w}"))
            .spawn(move || {
                let _cpu = crate::emulator::env_thread::EnvCpu::start();
                let mut env = factory.env(w);
                let mut policy = factory.policy(w);
                let mut hook = factory.hook(w);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(a) = queue.get(i) else { break };
                    let report = match run_episode(
                        &mut env,
                        policy.as_mut(),
                        &a.task,
                        a.replica,
                        hook.as_mut(),
                    ) {
                        Ok(rec) => Report::Done(Box::new(rec)),
                        Err(error) => Report::Failed {
                            assignment: Box::new(a.clone()),
                            error,
                        },
                    };
                    if tx.send(report).is_err() {
                        break;
                    }
                }
                let _ = env.close();
            })
            .expect("spawning a worker thread");
    }
    rx
}

/// An environment and a judge as one (what the plain-threads runner plays on).
pub struct Judged {
    pub env: Box<dyn Env>,
    pub judge: Box<dyn TaskJudge + Send>,
}

impl Env for Judged {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        self.env.reset(task)
    }
    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        self.env.observe()
    }
    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        self.env.step(action)
    }
    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        self.env.probe()
    }
    fn close(&mut self) -> Result<(), EmulatorError> {
        self.env.close()
    }
}

impl TaskJudge for Judged {
    fn judge(
        &self,
        task: &TaskInstance,
        before: &StateProbe,
        after: &StateProbe,
        answer: Option<&str>,
    ) -> Result<Verdict, EmulatorError> {
        self.judge.judge(task, before, after, answer)
    }
}

/// The same environments and policies the actor runtime uses, for the plain-threads runner.
pub struct Factories {
    pub env: Arc<dyn EnvFactory>,
    pub policy: Arc<dyn PolicyFactory>,
}

impl WorkerFactory for Factories {
    type Env = Judged;

    fn env(&self, worker: usize) -> Judged {
        Judged {
            env: self
                .env
                .env(worker, 0)
                .expect("SimWorld environments are built in memory"),
            judge: self.env.judge(),
        }
    }

    fn policy(&self, worker: usize) -> Box<dyn Policy> {
        self.policy.create(worker as u64)
    }

    fn hook(&self, _worker: usize) -> Box<dyn StepHook + Send> {
        Box::new(())
    }
}
