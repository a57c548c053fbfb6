//! The Inference actor's remote backend (`segactl rollout --remote-inference`): each step goes
//! to an inference host on a node (`segactl node --serve-inference`), found in the process
//! group [`INFERENCE_HOSTS`]. The wire format and the reason for the cut are in
//! [`crate::protocol::cluster::inference`].
//!
//! An episode sticks to the host that took its first step (a scripted policy there keeps the
//! episode's session); a host that left is replaced by the least loaded live one, whose policy
//! then decides whether it can go on (a model can: the worker carries the history; a scripted
//! policy refuses a session it never began, and the episode is retried).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::{pg, ActorId, ActorRef, ActorStatus};
use tokio::time::Instant;

use crate::inference::policy::{Decision, InferenceError};
use crate::protocol::cluster::inference::{
    decode_inference_reply, encode_inference_request, InferenceHostMessage, InferenceReply,
    InferenceRequest, StepRequest, INFERENCE_HOSTS, INFERENCE_WIRE_VERSION,
};
use crate::telemetry;

/// Which host serves which episode: plain bookkeeping, tested alone.
#[derive(Debug, Default)]
pub struct Router {
    by_episode: HashMap<String, ActorId>,
    load: HashMap<ActorId, usize>,
}

impl Router {
    /// The host for `episode` among the `live` ones: the one it had while that one lives, else
    /// the live host with the fewest episodes (the first listed on a tie); `None` when no host
    /// lives.
    pub fn place(&mut self, episode: &str, live: &[ActorId]) -> Option<ActorId> {
        if let Some(h) = self.by_episode.get(episode).filter(|h| live.contains(h)) {
            return Some(*h);
        }
        self.release(episode);
        let host = *live
            .iter()
            .min_by_key(|h| self.load.get(h).copied().unwrap_or(0))?;
        self.by_episode.insert(episode.to_string(), host);
        *self.load.entry(host).or_default() += 1;
        Some(host)
    }

    /// The episode ended: the host it had, if any.
    pub fn release(&mut self, episode: &str) -> Option<ActorId> {
        let host = self.by_episode.remove(episode)?;
        if let Some(n) = self.load.get_mut(&host) {
            *n = n.saturating_sub(1);
        }
        Some(host)
    }

    /// Episodes placed on `host` now.
    pub fn load(&self, host: &ActorId) -> usize {
        self.load.get(host).copied().unwrap_or(0)
    }
}

/// What the remote backend did, for the run's summary.
#[derive(Debug, Default)]
pub struct RemoteStats {
    bytes_out: AtomicU64,
    bytes_in: AtomicU64,
    /// Decisions by node name.
    decisions: Mutex<HashMap<Arc<str>, u64>>,
}

impl RemoteStats {
    /// (bytes to nodes, bytes from nodes) so far.
    pub fn bytes(&self) -> (u64, u64) {
        (
            self.bytes_out.load(Ordering::Relaxed),
            self.bytes_in.load(Ordering::Relaxed),
        )
    }

    /// Decisions each node made, by name.
    pub fn decisions(&self) -> Vec<(String, u64)> {
        let d = self
            .decisions
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut v: Vec<(String, u64)> = d.iter().map(|(k, v)| (k.to_string(), *v)).collect();
        v.sort();
        v
    }
}

/// The backend: hosts come from the process group, each greeted once.
pub struct RemoteInference {
    /// How long one request may take on the node.
    pub timeout: Duration,
    /// How long a step waits for a host to serve it (none joined yet, or all left).
    pub wait: Duration,
    pub stats: RemoteStats,
    router: Mutex<Router>,
    /// Greeted hosts, by their node's name.
    names: Mutex<HashMap<ActorId, Arc<str>>>,
}

fn remote(node: &str, detail: impl Into<String>) -> InferenceError {
    InferenceError::Remote {
        node: node.to_string(),
        detail: detail.into(),
    }
}

/// The inference hosts of nodes that serve this head now.
fn live_hosts() -> Vec<ActorRef<InferenceHostMessage>> {
    pg::get_members(&INFERENCE_HOSTS.to_string())
        .into_iter()
        .filter(|c| !c.get_id().is_local() && c.get_status() == ActorStatus::Running)
        .map(ActorRef::from)
        .collect()
}

impl RemoteInference {
    pub fn new(timeout: Duration, wait: Duration) -> RemoteInference {
        RemoteInference {
            timeout,
            wait,
            stats: RemoteStats::default(),
            router: Mutex::new(Router::default()),
            names: Mutex::new(HashMap::new()),
        }
    }

    fn router(&self) -> std::sync::MutexGuard<'_, Router> {
        self.router
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn name(&self, id: &ActorId) -> Option<Arc<str>> {
        let names = self
            .names
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        names.get(id).cloned()
    }

    /// The host for `episode`, waiting up to `wait` for one to join, greeted.
    async fn host_for(
        &self,
        episode: &str,
    ) -> Result<(ActorRef<InferenceHostMessage>, Arc<str>), InferenceError> {
        let deadline = Instant::now() + self.wait;
        loop {
            let live = live_hosts();
            let ids: Vec<ActorId> = live.iter().map(|h| h.get_id()).collect();
            let placed = self.router().place(episode, &ids);
            if let Some(id) = placed {
                let host = live
                    .into_iter()
                    .find(|h| h.get_id() == id)
                    .expect("placed among the live hosts");
                let node = self.greet(&host).await?;
                return Ok((host, node));
            }
            if Instant::now() >= deadline {
                return Err(InferenceError::NoRemote {
                    waited_ms: self.wait.as_millis() as u64,
                });
            }
            tokio::time::sleep(crate::protocol::PEER_POLL).await;
        }
    }

    /// The host's node name, asking it (and checking its wire version) the first time.
    async fn greet(
        &self,
        host: &ActorRef<InferenceHostMessage>,
    ) -> Result<Arc<str>, InferenceError> {
        if let Some(n) = self.name(&host.get_id()) {
            return Ok(n);
        }
        let id = host.get_id();
        match self.call(host, "?", &InferenceRequest::Hello).await? {
            InferenceReply::Hello { node, version } if version == INFERENCE_WIRE_VERSION => {
                tracing::info!("cluster: {node} serves inference host {id}");
                let node: Arc<str> = node.into();
                self.names
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .insert(id, node.clone());
                Ok(node)
            }
            InferenceReply::Hello { node, version } => Err(remote(
                &node,
                format!(
                    "inference wire version {version}, this head speaks {INFERENCE_WIRE_VERSION}"
                ),
            )),
            _ => Err(remote("?", "the hello was answered with something else")),
        }
    }

    /// One request: encoded off the executor, sent, awaited at most `timeout`, checked.
    async fn call(
        &self,
        host: &ActorRef<InferenceHostMessage>,
        node: &str,
        request: &InferenceRequest,
    ) -> Result<InferenceReply, InferenceError> {
        let op = request.op();
        let owned = request.clone();
        let bytes = tokio::task::spawn_blocking(move || encode_inference_request(&owned))
            .await
            .map_err(|e| remote(node, format!("encoding the {op} request: {e}")))?
            .map_err(|e| remote(node, format!("encoding the {op} request: {e}")))?;
        self.count(node, "out", bytes.len());
        let answered = host
            .call(
                |reply| InferenceHostMessage::Call(bytes, reply),
                Some(self.timeout),
            )
            .await;
        let bytes = match answered {
            Ok(CallResult::Success(b)) => b,
            Ok(CallResult::Timeout) => {
                return Err(remote(
                    node,
                    format!("no {op} answer within {:?}", self.timeout),
                ))
            }
            Ok(CallResult::SenderError) => {
                return Err(remote(
                    node,
                    format!("the node left the cluster during {op}"),
                ))
            }
            Err(e) => return Err(remote(node, format!("sending {op}: {e}"))),
        };
        self.count(node, "in", bytes.len());
        decode_inference_reply(&bytes)
            .and_then(|r| r.expect(request))
            .map_err(|e| remote(node, e.to_string()))
    }

    fn count(&self, node: &str, direction: &'static str, n: usize) {
        let total = match direction {
            "out" => &self.stats.bytes_out,
            _ => &self.stats.bytes_in,
        };
        total.fetch_add(n as u64, Ordering::Relaxed);
        metrics::counter!(telemetry::CLUSTER_BYTES, "node" => node.to_string(), "direction" => direction)
            .increment(n as u64);
    }

    /// A step's decision from the episode's host.
    pub async fn act(&self, step: StepRequest) -> Result<Decision, InferenceError> {
        let (host, node) = self.host_for(&step.episode).await?;
        let request = InferenceRequest::Generate(Box::new(step));
        match self.call(&host, &node, &request).await? {
            InferenceReply::Decided(d) => {
                *self
                    .stats
                    .decisions
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .entry(node)
                    .or_default() += 1;
                Ok(d)
            }
            _ => Err(remote(&node, "a generate answered with something else")),
        }
    }

    /// The episode ended: its host drops the session (no answer awaited).
    pub fn end(&self, episode: &str) {
        let Some(id) = self.router().release(episode) else {
            return;
        };
        let Some(host) = live_hosts().into_iter().find(|h| h.get_id() == id) else {
            return;
        };
        let request = InferenceRequest::End {
            episode: episode.to_string(),
        };
        if let Ok(bytes) = encode_inference_request(&request) {
            let _ = host.cast(InferenceHostMessage::Tell(bytes));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(n: u64) -> ActorId {
        ActorId::Remote { node_id: 1, pid: n }
    }

    #[test]
    fn an_episode_sticks_to_its_host_and_new_ones_go_to_the_least_loaded() {
        let mut r = Router::default();
        let live = [id(1), id(2)];
        assert_eq!(r.place("a", &live), Some(id(1)));
        assert_eq!(r.place("b", &live), Some(id(2)));
        assert_eq!(r.place("a", &live), Some(id(1)), "sticky");
        assert_eq!(r.place("c", &live), Some(id(1)));
        assert_eq!((r.load(&id(1)), r.load(&id(2))), (2, 1));
        assert_eq!(r.release("c"), Some(id(1)));
        assert_eq!(r.release("c"), None);
        assert_eq!(r.place("d", &live), Some(id(1)), "a tie goes to the first");
    }

    #[test]
    fn a_host_that_left_hands_its_episodes_to_a_live_one() {
        let mut r = Router::default();
        assert_eq!(r.place("a", &[id(1), id(2)]), Some(id(1)));
        assert_eq!(r.place("a", &[id(2)]), Some(id(2)));
        assert_eq!((r.load(&id(1)), r.load(&id(2))), (0, 1));
        assert_eq!(r.place("b", &[]), None);
        assert_eq!(r.place("a", &[]), None);
        assert_eq!(r.load(&id(2)), 0, "an episode with no live host holds none");
    }
}
