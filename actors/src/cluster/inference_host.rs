//! The InferenceHost actor (on a node started with `--serve-inference`): answers the head's
//! step requests with its node's own Inference actor. Each request runs as a task of its own,
//! so the Inference actor sees every worker's step at once and batches them as it would
//! locally; the host only decodes, forwards and encodes.
//!
//! The host also supervises that Inference actor, as the head's supervisor does its own: the
//! actor is linked to the host, and one that fails (its model thread panicked, say) is started
//! again after a backoff while the host keeps answering (a step that reached the dead actor
//! fails, and the head replays its episode under the ledger). After
//! [`RestartPolicy::retire_after`] failures in a row with no decision served in between, the
//! host gives up and stops, and the node ends with an error rather than serve nothing.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::{Actor, ActorCell, ActorProcessingErr, ActorRef, SpawnErr, SupervisionEvent};

use crate::config::RestartPolicy;
use crate::protocol::cluster::inference::{
    decode_inference_request, encode_inference_reply, InferenceHostMessage, InferenceReply,
    InferenceRequest, StepRequest, INFERENCE_WIRE_VERSION,
};
use crate::protocol::InferenceMessage;

/// Starts the node's Inference actor linked to the given cell (the host, its supervisor).
/// The node supplies it: an actor file does not name another actor.
pub type SpawnInference = Arc<
    dyn Fn(
            ActorCell,
        )
            -> Pin<Box<dyn Future<Output = Result<ActorRef<InferenceMessage>, SpawnErr>> + Send>>
        + Send
        + Sync,
>;

pub struct InferenceHostArgs {
    /// This node's name (the head counts decisions by it).
    pub node: Arc<str>,
    pub spawn: SpawnInference,
    /// How long one request may take on this node's Inference actor.
    pub timeout: Duration,
    /// Decisions answered so far.
    pub served: Arc<AtomicU64>,
    /// Restarts of the Inference actor so far.
    pub restarts: tokio::sync::watch::Sender<u64>,
    /// Backoff between restarts, and how many failures in a row end the host.
    pub restart: RestartPolicy,
}

pub struct InferenceHostActor;

/// What every request's task needs.
struct Shared {
    node: Arc<str>,
    timeout: Duration,
    served: Arc<AtomicU64>,
}

pub struct InferenceHostState {
    shared: Arc<Shared>,
    spawn: SpawnInference,
    inference: ActorRef<InferenceMessage>,
    restarts: tokio::sync::watch::Sender<u64>,
    streak: Streak,
}

/// Consecutive failures of the Inference actor: a decision served since the last restart
/// ends a streak.
#[derive(Debug)]
struct Streak {
    policy: RestartPolicy,
    failures: u32,
    served_at_restart: u64,
}

impl Streak {
    fn new(policy: RestartPolicy) -> Streak {
        Streak {
            policy,
            failures: 0,
            served_at_restart: 0,
        }
    }

    /// A failure with `served` decisions answered so far: how long to wait before the
    /// restart, or `None` when the streak reached the limit.
    fn fail(&mut self, served: u64) -> Option<Duration> {
        if served > self.served_at_restart {
            self.failures = 0;
        }
        self.served_at_restart = served;
        self.failures += 1;
        if self.failures >= self.policy.retire_after.max(1) {
            return None;
        }
        let doubling = 2u32.saturating_pow(self.failures - 1);
        Some(
            self.policy
                .backoff
                .saturating_mul(doubling)
                .min(self.policy.max_backoff),
        )
    }
}

fn failed(op: &str, detail: impl Into<String>) -> InferenceReply {
    InferenceReply::Failed {
        op: op.to_string(),
        detail: detail.into(),
    }
}

/// Asks the node's Inference actor for a step's decision.
async fn generate(
    args: &Shared,
    inference: &ActorRef<InferenceMessage>,
    s: StepRequest,
) -> InferenceReply {
    let asked = inference
        .call(
            |reply| InferenceMessage::Generate {
                request: s,
                asked: std::time::Instant::now(),
                reply,
            },
            Some(args.timeout),
        )
        .await;
    match asked {
        Ok(CallResult::Success(Ok(d))) => {
            args.served.fetch_add(1, Ordering::Relaxed);
            InferenceReply::Decided(d)
        }
        Ok(CallResult::Success(Err(e))) => failed("generate", error_chain(&e)),
        Ok(CallResult::Timeout) => failed(
            "generate",
            format!("the node's inference took over {:?}", args.timeout),
        ),
        Ok(CallResult::SenderError) | Err(_) => failed("generate", "the node's inference is gone"),
    }
}

/// An error with its sources, as one line (it crosses the wire as text); a source whose text
/// its error already ends with is not repeated.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        let text = cause.to_string();
        if !s.ends_with(&text) {
            s.push_str(": ");
            s.push_str(&text);
        }
        source = cause.source();
    }
    s
}

/// Answers one encoded request; decoding (its screenshot inflated) runs off the executor.
async fn answer(
    args: Arc<Shared>,
    inference: ActorRef<InferenceMessage>,
    bytes: Vec<u8>,
) -> Option<Vec<u8>> {
    let decoded = tokio::task::spawn_blocking(move || decode_inference_request(&bytes)).await;
    let request = match decoded {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => {
            tracing::warn!("refused a malformed inference request from the head: {e}");
            return Some(encode_inference_reply(&failed("decode", e.to_string())));
        }
        Err(e) => return Some(encode_inference_reply(&failed("decode", e.to_string()))),
    };
    let reply = match request {
        InferenceRequest::Hello => InferenceReply::Hello {
            node: args.node.to_string(),
            version: INFERENCE_WIRE_VERSION,
        },
        InferenceRequest::Generate(s) => generate(&args, &inference, *s).await,
        InferenceRequest::End { episode } => {
            let _ = inference.cast(InferenceMessage::End { episode });
            return None;
        }
    };
    Some(encode_inference_reply(&reply))
}

impl Actor for InferenceHostActor {
    type Msg = InferenceHostMessage;
    type State = InferenceHostState;
    type Arguments = InferenceHostArgs;

    async fn pre_start(
        &self,
        myself: ActorRef<Self::Msg>,
        args: InferenceHostArgs,
    ) -> Result<InferenceHostState, ActorProcessingErr> {
        let inference = (args.spawn)(myself.get_cell()).await?;
        Ok(InferenceHostState {
            shared: Arc::new(Shared {
                node: args.node,
                timeout: args.timeout,
                served: args.served,
            }),
            spawn: args.spawn,
            inference,
            restarts: args.restarts,
            streak: Streak::new(args.restart),
        })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut InferenceHostState,
    ) -> Result<(), ActorProcessingErr> {
        state.inference.stop(None);
        Ok(())
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: InferenceHostMessage,
        state: &mut InferenceHostState,
    ) -> Result<(), ActorProcessingErr> {
        let (args, inference) = (state.shared.clone(), state.inference.clone());
        match message {
            InferenceHostMessage::Call(bytes, reply) => {
                tokio::spawn(async move {
                    let answer = answer(args, inference, bytes).await.unwrap_or_else(|| {
                        encode_inference_reply(&failed("end", "an end needs no answer"))
                    });
                    let _ = reply.send(answer);
                });
            }
            InferenceHostMessage::Tell(bytes) => {
                tokio::spawn(async move {
                    let _ = answer(args, inference, bytes).await;
                });
            }
        }
        Ok(())
    }

    async fn handle_supervisor_evt(
        &self,
        myself: ActorRef<Self::Msg>,
        event: SupervisionEvent,
        state: &mut InferenceHostState,
    ) -> Result<(), ActorProcessingErr> {
        let (cell, detail) = match event {
            SupervisionEvent::ActorFailed(cell, err) => (cell, err.to_string()),
            SupervisionEvent::ActorTerminated(cell, _, reason) => {
                (cell, reason.unwrap_or_else(|| "stopped".into()))
            }
            _ => return Ok(()),
        };
        if cell.get_id() != state.inference.get_id() {
            return Ok(());
        }
        self.restart(myself, state, detail).await
    }
}

impl InferenceHostActor {
    /// Starts the Inference actor again after its backoff, or gives up (the host fails) at the
    /// end of a streak; a start that fails counts as another failure.
    async fn restart(
        &self,
        myself: ActorRef<InferenceHostMessage>,
        state: &mut InferenceHostState,
        mut detail: String,
    ) -> Result<(), ActorProcessingErr> {
        let node = state.shared.node.clone();
        loop {
            let served = state.shared.served.load(Ordering::Relaxed);
            let Some(wait) = state.streak.fail(served) else {
                let n = state.streak.failures;
                tracing::error!(
                    "node {node}: its Inference actor failed {n} times in a row (last: {detail}); no longer serving inference"
                );
                return Err(
                    format!("the Inference actor failed {n} times in a row: {detail}").into(),
                );
            };
            tracing::warn!(
                "node {node}: its Inference actor stopped ({detail}); starting it again in {wait:?}"
            );
            tokio::time::sleep(wait).await;
            match (state.spawn)(myself.get_cell()).await {
                Ok(inference) => {
                    state.inference = inference;
                    state.restarts.send_modify(|n| *n += 1);
                    return Ok(());
                }
                Err(e) => detail = format!("starting it again: {e}"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::factory::{PolicyFactory, ScriptedPolicy};
    use crate::observation::Observation;
    use crate::protocol::cluster::inference::{decode_inference_reply, encode_inference_request};
    use std::sync::atomic::AtomicU32;

    #[derive(Debug, thiserror::Error)]
    #[error("generating")]
    struct Outer(#[source] std::io::Error);

    #[test]
    fn an_error_chain_is_one_line_without_repeats() {
        let e = Outer(std::io::Error::other("the model thread is gone"));
        assert_eq!(error_chain(&e), "generating: the model thread is gone");
        let io = std::io::Error::other("disk gone");
        let e = crate::protocol::cluster::WireError::Image(io);
        assert_eq!(error_chain(&e), "screenshot: disk gone");
    }

    fn policy(max_backoff_ms: u64, retire_after: u32) -> RestartPolicy {
        RestartPolicy {
            backoff: Duration::from_millis(10),
            max_backoff: Duration::from_millis(max_backoff_ms),
            retire_after,
            ..RestartPolicy::default()
        }
    }

    #[test]
    fn a_streak_backs_off_doubling_gives_up_and_ends_with_a_served_decision() {
        let mut s = Streak::new(policy(30, 4));
        assert_eq!(s.fail(0), Some(Duration::from_millis(10)));
        assert_eq!(s.fail(0), Some(Duration::from_millis(20)));
        assert_eq!(s.fail(0), Some(Duration::from_millis(30)), "capped");
        assert_eq!(s.fail(0), None, "the fourth failure in a row ends it");
        let mut s = Streak::new(policy(30, 4));
        s.fail(0);
        s.fail(0);
        assert_eq!(
            s.fail(5),
            Some(Duration::from_millis(10)),
            "decisions in between"
        );
    }

    /// Starts a scripted Inference actor linked to the host; after `working` starts every
    /// further start fails.
    fn spawner(starts: Arc<AtomicU32>, working: u32) -> SpawnInference {
        Arc::new(move |sup| {
            let n = starts.fetch_add(1, Ordering::SeqCst);
            Box::pin(async move {
                if n >= working {
                    return Err(SpawnErr::StartupFailed("the model is gone".into()));
                }
                let policy: Arc<dyn PolicyFactory> = Arc::new(ScriptedPolicy::Random { seed: 3 });
                let args = crate::inference::actor::InferenceArgs { policy, version: 0 };
                let actor = crate::inference::actor::InferenceActor;
                Actor::spawn_linked(None, actor, args, sup)
                    .await
                    .map(|(a, _)| a)
            })
        })
    }

    async fn host(
        spawn: SpawnInference,
        retire_after: u32,
    ) -> (
        ActorRef<InferenceHostMessage>,
        ractor::concurrency::JoinHandle<()>,
        tokio::sync::watch::Receiver<u64>,
    ) {
        let (restarts, seen) = tokio::sync::watch::channel(0);
        let args = InferenceHostArgs {
            node: "gpu".into(),
            spawn,
            timeout: Duration::from_secs(10),
            served: Arc::new(AtomicU64::new(0)),
            restarts,
            restart: policy(20, retire_after),
        };
        let (h, ended) = Actor::spawn(None, InferenceHostActor, args)
            .await
            .expect("host");
        (h, ended, seen)
    }

    async fn ask(host: &ActorRef<InferenceHostMessage>) -> InferenceReply {
        let task = crate::emulator::sim::tasks::suite(0, 1, &["contacts.".to_string()])[0].clone();
        let step = StepRequest {
            episode: "contacts.add#0/0".into(),
            task: Arc::new(task),
            obs: Observation {
                screenshot: Arc::new(image::RgbaImage::new(108, 240)),
                ui: None,
                foreground: None,
                time_ms: 0,
            },
            context: None,
            step: 0,
            history: None,
        };
        let bytes =
            encode_inference_request(&InferenceRequest::Generate(Box::new(step))).expect("encodes");
        let reply = host
            .call(|r| InferenceHostMessage::Call(bytes, r), None)
            .await
            .expect("host answers")
            .expect("a reply");
        decode_inference_reply(&reply).expect("decodes")
    }

    /// The Inference actor under the host, as the host's supervisor holds it.
    fn inference_of(host: &ActorRef<InferenceHostMessage>) -> ActorCell {
        let children = host.get_cell().get_children();
        assert_eq!(children.len(), 1, "the host supervises one Inference actor");
        children.into_iter().next().expect("one")
    }

    #[tokio::test]
    async fn a_killed_inference_actor_is_started_again_and_serves_the_next_step() {
        let starts = Arc::new(AtomicU32::new(0));
        let (host, _ended, mut restarts) = host(spawner(starts.clone(), u32::MAX), 4).await;
        assert!(matches!(ask(&host).await, InferenceReply::Decided(_)));
        let first = inference_of(&host);
        first.kill();
        restarts.wait_for(|n| *n == 1).await.expect("restarted");
        assert_ne!(inference_of(&host).get_id(), first.get_id());
        assert!(matches!(ask(&host).await, InferenceReply::Decided(_)));
        assert_eq!(starts.load(Ordering::SeqCst), 2);
        host.stop(None);
    }

    #[tokio::test]
    async fn a_host_whose_inference_cannot_start_again_gives_up_and_stops() {
        let starts = Arc::new(AtomicU32::new(0));
        let (host, ended, restarts) = host(spawner(starts.clone(), 1), 3).await;
        inference_of(&host).kill();
        tokio::time::timeout(Duration::from_secs(10), ended)
            .await
            .expect("the host stopped")
            .expect("joined");
        assert_eq!(*restarts.borrow(), 0);
        // The start it was killed from, then two failed starts: three failures in a row.
        assert_eq!(starts.load(Ordering::SeqCst), 3);
    }
}
