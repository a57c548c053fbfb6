//! An EnvWorker's environment on a thread of its own, for the environment's whole life.
//!
//! The env is opened, stepped and closed on one OS thread, as the plain-threads baseline plays
//! it: its frames and glyph canvases are allocated and freed by the thread that uses them (a
//! blocking pool hands each call to whichever thread is free, so a 10 MB frame allocated on one
//! thread was freed on another and came back as fresh pages), and its caches stay warm. The
//! worker sends each call as a job and awaits the answer with the step timeout; a call that
//! never returns leaves the env with its stuck thread, which closes it and exits if the call
//! ever does, once the worker has dropped its end.

use std::any::Any;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use std::sync::mpsc::Receiver;
use tokio::sync::oneshot;

use crate::emulator::env::{EmulatorError, Env};
use crate::thread_shell::ThreadShell;

type Job = Box<dyn FnOnce(&mut dyn Env) + Send>;

/// CPU time of every env thread that has ended (an EnvWorker's or a plain-threads baseline's),
/// ns, and how many are running now.
static ENDED_CPU_NS: AtomicU64 = AtomicU64::new(0);
static RUNNING: AtomicU64 = AtomicU64::new(0);

/// Counts the calling thread as an env thread until the guard drops, when its CPU time is
/// added to [`env_cpu`]: which share of a run's CPU its envs took, and so what the rest cost.
pub struct EnvCpu(());

impl EnvCpu {
    pub fn start() -> EnvCpu {
        RUNNING.fetch_add(1, Ordering::SeqCst);
        EnvCpu(())
    }
}

impl Drop for EnvCpu {
    fn drop(&mut self) {
        // SAFETY: clock_gettime writes one plain struct it is handed.
        let mut t: libc::timespec = unsafe { std::mem::zeroed() };
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
        let ns = t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64;
        ENDED_CPU_NS.fetch_add(ns, Ordering::SeqCst);
        RUNNING.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The CPU time of the env threads that have ended so far, and how many are still running.
pub fn env_cpu() -> (Duration, u64) {
    (
        Duration::from_nanos(ENDED_CPU_NS.load(Ordering::SeqCst)),
        RUNNING.load(Ordering::SeqCst),
    )
}

/// How a call on the env's thread ended.
pub enum Ran<T> {
    /// The call returned.
    Done(Result<T, EmulatorError>),
    /// The call panicked; the payload, to resume the panic where it was awaited.
    Panicked(Box<dyn Any + Send>),
    /// No answer within the timeout: the thread is stuck in the call.
    TimedOut,
    /// The thread is gone (it panicked outside a call).
    Gone,
}

/// The sending end of an env's thread.
pub struct EnvThread {
    shell: ThreadShell<Job>,
}

impl EnvThread {
    /// Starts thread `name` and opens the env on it with `open` (which may block: an adb
    /// connection, a rebooting phone). The thread serves calls until the `EnvThread` is dropped,
    /// then closes the env.
    pub async fn open(
        name: &str,
        open: impl FnOnce() -> Result<Box<dyn Env>, EmulatorError> + Send + 'static,
    ) -> Result<EnvThread, EmulatorError> {
        let (ready, opened) = oneshot::channel();
        let shell = ThreadShell::spawn(name, move |jobs: Receiver<Job>| {
            let _cpu = EnvCpu::start();
            let mut env = match open() {
                Ok(env) => env,
                Err(e) => {
                    let _ = ready.send(Err(e));
                    return;
                }
            };
            let _ = ready.send(Ok(()));
            for job in jobs {
                job(env.as_mut());
            }
            // A close that panics must not take down anything but this thread's last act.
            let _ = catch_unwind(AssertUnwindSafe(|| env.close()));
        })
        .map_err(|e| EmulatorError::device_from("open", "starting the env thread", e))?;
        match opened.await {
            Ok(Ok(())) => Ok(EnvThread { shell }),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(EmulatorError::device(
                "open",
                "the env thread died opening the env",
            )),
        }
    }

    /// Runs `f` on the env's thread and waits at most `timeout` for its answer.
    pub async fn run<T: Send + 'static>(
        &self,
        timeout: Duration,
        f: impl FnOnce(&mut dyn Env) -> Result<T, EmulatorError> + Send + 'static,
    ) -> Ran<T> {
        let (tx, rx) = oneshot::channel();
        let job: Job = Box::new(move |env| {
            let _ = tx.send(catch_unwind(AssertUnwindSafe(|| f(env))));
        });
        if self.shell.send(job).is_err() {
            return Ran::Gone;
        }
        match tokio::time::timeout(timeout, rx).await {
            Err(_) => Ran::TimedOut,
            Ok(Err(_)) => Ran::Gone,
            Ok(Ok(Ok(r))) => Ran::Done(r),
            Ok(Ok(Err(payload))) => Ran::Panicked(payload),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};

    fn sim() -> Box<dyn Env> {
        Box::new(SimWorld::new(SimConfig::default()))
    }

    /// Every call runs on the one thread that opened the env, whichever tokio thread awaits it.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn every_call_runs_on_the_thread_that_opened_the_env() {
        let opened_on = std::sync::Arc::new(std::sync::Mutex::new(None));
        let seen = opened_on.clone();
        let env = EnvThread::open("env-test", move || {
            *seen.lock().unwrap() = Some(std::thread::current().id());
            Ok(sim())
        })
        .await
        .unwrap();
        let task = tasks::suite(1, 1, &[]).remove(0);
        let t = Duration::from_secs(30);
        let Ran::Done(Ok(_)) = env.run(t, move |e| e.reset(&task)).await else {
            panic!("reset failed")
        };
        for _ in 0..4 {
            let here = env.run(t, |_| Ok(std::thread::current().id())).await;
            let Ran::Done(Ok(id)) = here else {
                panic!("call failed")
            };
            assert_eq!(Some(id), *opened_on.lock().unwrap());
            assert_ne!(id, std::thread::current().id());
        }
    }

    /// A panic in a call comes back as its payload; a call past the timeout is reported as
    /// timed out, not waited for (the stuck call is released only after the verdict).
    #[tokio::test]
    async fn a_panicking_call_returns_its_payload_and_a_stuck_one_times_out() {
        let env = EnvThread::open("env-test", || Ok(sim())).await.unwrap();
        match env
            .run(Duration::from_secs(30), |_| -> Result<(), _> {
                panic!("boom")
            })
            .await
        {
            Ran::Panicked(p) => assert_eq!(p.downcast_ref::<&str>(), Some(&"boom")),
            _ => panic!("the panic was not returned"),
        }
        let (release, stuck) = crossbeam_channel::bounded::<()>(0);
        let r = env.run(Duration::from_millis(50), move |_| {
            stuck.recv().map_err(|_| EmulatorError::NotReset)
        });
        assert!(matches!(r.await, Ran::TimedOut));
        drop(release);
    }

    /// An env that cannot be opened gives its error, and no thread is left serving.
    #[tokio::test]
    async fn an_env_that_fails_to_open_gives_its_error() {
        let r = EnvThread::open("env-test", || {
            Err(EmulatorError::Unavailable("offline".into()))
        });
        match r.await {
            Err(EmulatorError::Unavailable(why)) => assert_eq!(why, "offline"),
            _ => panic!("the open error was lost"),
        }
    }
}
