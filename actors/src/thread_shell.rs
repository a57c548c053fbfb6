//! A thread an actor owns and feeds through a channel (the Memory bank's, the Learner's, an
//! EnvWorker's env): work that blocks or computes for long never runs on the async
//! executor. Stopping the shell closes the channel, so the thread ends once it has served what
//! it holds, and joins it on the blocking pool.

use crossbeam_channel::{Receiver, Sender};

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
        let (tx, rx) = crossbeam_channel::unbounded();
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
        let (dead, _) = crossbeam_channel::bounded(0);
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
        let (seen_tx, seen) = crossbeam_channel::unbounded();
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
