//! Dynamic batching: after the first request arrives, keep collecting until the batch holds
//! `max_batch` requests or `max_wait` has passed since the first one, whichever comes first.

use std::time::{Duration, Instant};

use std::sync::mpsc::{Receiver, RecvTimeoutError};

/// Blocks for the first item, then collects a batch. `None` when the channel is closed and
/// empty.
pub fn next_batch<T>(rx: &Receiver<T>, max_batch: usize, max_wait: Duration) -> Option<Vec<T>> {
    let first = rx.recv().ok()?;
    let mut batch = Vec::with_capacity(max_batch.max(1));
    batch.push(first);
    let deadline = Instant::now() + max_wait;
    while batch.len() < max_batch.max(1) {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(item) => batch.push(item),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    Some(batch)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_are_bounded_by_size_and_wait() {
        let (tx, rx) = std::sync::mpsc::channel();
        for i in 0..10 {
            tx.send(i).unwrap();
        }
        assert_eq!(
            next_batch(&rx, 4, Duration::from_secs(5)).unwrap(),
            vec![0, 1, 2, 3]
        );
        assert_eq!(
            next_batch(&rx, 4, Duration::from_secs(5)).unwrap(),
            vec![4, 5, 6, 7]
        );
        // Fewer than max_batch waiting: the batch closes at max_wait.
        let t = Instant::now();
        assert_eq!(
            next_batch(&rx, 4, Duration::from_millis(30)).unwrap(),
            vec![8, 9]
        );
        assert!(t.elapsed() >= Duration::from_millis(30));
        drop(tx);
        assert!(next_batch(&rx, 4, Duration::from_millis(1)).is_none());
    }
}
