//! Retries with exponential backoff: a failed attempt that may succeed later (the engine was
//! unreachable, slow, overloaded or answered garbage) is tried again after `base · 2^attempt`
//! (capped at `max`), at most `retries` more times; a refusal (4xx) is not retried.

use std::future::Future;
use std::time::Duration;

use super::EngineError;
use crate::telemetry;

#[derive(Clone, Debug, PartialEq)]
pub struct RetryPolicy {
    /// Attempts after the first.
    pub retries: u32,
    pub base: Duration,
    pub max: Duration,
}

impl Default for RetryPolicy {
    fn default() -> RetryPolicy {
        RetryPolicy {
            retries: 3,
            base: Duration::from_millis(200),
            max: Duration::from_secs(5),
        }
    }
}

impl RetryPolicy {
    /// The wait before retry number `attempt + 1`.
    pub fn delay(&self, attempt: u32) -> Duration {
        let factor = 1u32.checked_shl(attempt).unwrap_or(u32::MAX);
        self.base.saturating_mul(factor).min(self.max)
    }

    /// Runs `op` (given the attempt number) until it succeeds, fails for good, or the retries
    /// are spent; the last error of a spent run is kept inside [`EngineError::Exhausted`].
    pub async fn run<T, F, Fut>(&self, op_name: &'static str, mut op: F) -> Result<T, EngineError>
    where
        F: FnMut(u32) -> Fut,
        Fut: Future<Output = Result<T, EngineError>>,
    {
        let mut attempt = 0;
        loop {
            match op(attempt).await {
                Ok(v) => return Ok(v),
                Err(e) if !e.retryable() => return Err(e),
                Err(e) if attempt >= self.retries => {
                    return Err(EngineError::Exhausted {
                        op: op_name,
                        attempts: attempt + 1,
                        last: Box::new(e),
                    })
                }
                Err(e) => {
                    metrics::counter!(telemetry::ENGINE_RETRIES, "kind" => e.kind()).increment(1);
                    tracing::debug!("{op_name}: attempt {} failed ({e}); retrying", attempt + 1);
                    tokio::time::sleep(self.delay(attempt)).await;
                    attempt += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU32, Ordering};

    #[test]
    fn delays_double_and_stop_at_the_cap() {
        let p = RetryPolicy::default();
        let ms: Vec<u128> = (0..7).map(|a| p.delay(a).as_millis()).collect();
        assert_eq!(ms, [200, 400, 800, 1600, 3200, 5000, 5000]);
        assert_eq!(p.delay(40), p.max);
    }

    #[tokio::test(start_paused = true)]
    async fn transient_failures_are_retried_after_backoff_then_exhausted() {
        let p = RetryPolicy::default();
        let calls = AtomicU32::new(0);
        let t0 = tokio::time::Instant::now();
        let r: Result<(), _> = p
            .run("test", |_| {
                calls.fetch_add(1, Ordering::SeqCst);
                async { Err(EngineError::Malformed("garbage".into())) }
            })
            .await;
        assert_eq!(calls.load(Ordering::SeqCst), 4);
        // 200 + 400 + 800 ms of virtual time.
        assert_eq!(t0.elapsed(), Duration::from_millis(1400));
        let e = r.unwrap_err();
        assert_eq!(e.kind(), "exhausted");
        assert!(e.to_string().contains("4 attempts"), "{e}");
        // The second attempt succeeds: one backoff.
        let t0 = tokio::time::Instant::now();
        let v = p
            .run("test", |a| async move {
                if a == 0 {
                    Err(EngineError::Timeout { op: "x" })
                } else {
                    Ok(a)
                }
            })
            .await
            .unwrap();
        assert_eq!((v, t0.elapsed()), (1, Duration::from_millis(200)));
    }

    #[tokio::test(start_paused = true)]
    async fn refusals_are_not_retried() {
        let calls = AtomicU32::new(0);
        let r: Result<(), _> = RetryPolicy::default()
            .run("test", |_| {
                calls.fetch_add(1, Ordering::SeqCst);
                async {
                    Err(EngineError::Status {
                        op: "x",
                        code: 401,
                        body: "no".into(),
                    })
                }
            })
            .await;
        assert_eq!(calls.load(Ordering::SeqCst), 1);
        assert_eq!(r.unwrap_err().kind(), "status_4xx");
    }
}
