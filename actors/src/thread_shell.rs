//! A thread an actor owns and feeds through a channel (the Memory bank's, the Learner's, an
//! EnvWorker's env): work that blocks or computes for long never runs on the async
//! executor. Stopping the shell closes the channel, so the thread ends once it has served what
//! it holds, and joins it on the blocking pool.
//!
//! The channel is std's: a thread waiting on it parks at once. crossbeam-channel's `recv`
//! spins and calls `sched_yield` up to four times first, and an env thread waits between
//! every two steps: on two cores oversubscribed by eight env threads those yields were 2.5
//! syscalls and as many extra context switches a step (`perf record -e
//! syscalls:sys_enter_sched_yield`), which is why the plain-threads baseline, which never waits,
//! used less CPU a step than the same env on an EnvWorker's thread.

use std::sync::mpsc::{self, Receiver, Sender};

/// The sending half of a channel and the thread that receives from it.
pub struct ThreadShell<T> {
    tx: Sender<T>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl<T: Send + 'static> ThreadShell<T> {
    /// Starts thread `name` running `serve` over an unbounded channel.
    pub fn spawn(
        name: &str,
        serve: impl FnOnce(Receiver<T>) + Send + 'static,
    ) -> std::io::Result<ThreadShell<T>> {
        let (tx, rx) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || serve(rx))?;
        Ok(ThreadShell {
            tx,
            thread: Some(thread),
        })
    }

    /// Hands `msg` to the thread; gives it back when the thread is gone.
    pub fn send(&self, msg: T) -> Result<(), T> {
        self.tx.send(msg).map_err(|e| e.0)
    }

    /// Closes the channel and waits for the thread to finish what it holds.
    pub async fn stop(&mut self) {
        let (dead, _) = mpsc::channel();
        self.tx = dead;
        if let Some(t) = self.thread.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn stopping_serves_what_was_sent_then_refuses_more() {
        let (seen_tx, seen) = mpsc::channel();
        let mut shell = ThreadShell::spawn("test-shell", move |rx: Receiver<u32>| {
            for n in rx {
                std::thread::yield_now();
                seen_tx.send(n).unwrap();
            }
        })
        .unwrap();
        for n in 0..100 {
            shell.send(n).unwrap();
        }
        shell.stop().await;
        assert_eq!(
            seen.try_iter().collect::<Vec<_>>(),
            (0..100).collect::<Vec<_>>()
        );
        assert_eq!(
            shell.send(7),
            Err(7),
            "a stopped shell gives the message back"
        );
    }
}
