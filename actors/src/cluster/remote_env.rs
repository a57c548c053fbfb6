//! The head's side of a node's env host: an [`Env`] whose calls go over ractor_cluster to an
//! [`EnvHostMessage`] actor, and the [`EnvFactory`] a worker slot of that host is built from.
//!
//! A worker runs its env on a thread of its own, so these calls block that thread on the
//! runtime (`Handle::block_on`), never the executor. A step is one round trip: the host answers
//! with the probe and the next observation, which the following `probe` and `observe` take
//! without asking again.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::{ActorRef, ActorStatus};

use crate::action::Action;
use crate::emulator::env::{EmulatorError, Env, StepOutcome, TaskJudge};
use crate::emulator::factory::EnvFactory;
use crate::observation::Observation;
use crate::protocol::cluster::{
    decode_reply, encode_request, EnvHostMessage, EnvReply, EnvRequest, WireError,
};
use crate::task::{StateProbe, TaskInstance};
use crate::telemetry;
use crate::verifier::hindsight::Hindsight;

/// What crossed the wire, for the run's summary and the cluster bench (payload bytes of the
/// env calls, not ractor_cluster's own framing).
#[derive(Debug, Default)]
pub struct WireStats {
    pub calls: AtomicU64,
    /// Head to nodes.
    pub bytes_out: AtomicU64,
    /// Nodes to head.
    pub bytes_in: AtomicU64,
}

impl WireStats {
    /// (calls, bytes out, bytes in) so far.
    pub fn totals(&self) -> (u64, u64, u64) {
        (
            self.calls.load(Ordering::Relaxed),
            self.bytes_out.load(Ordering::Relaxed),
            self.bytes_in.load(Ordering::Relaxed),
        )
    }
}

/// One remote call: encodes, sends, waits at most `timeout`, decodes and checks the answer.
pub async fn call(
    host: &ActorRef<EnvHostMessage>,
    node: &str,
    request: &EnvRequest,
    timeout: Duration,
    wire: &WireStats,
) -> Result<EnvReply, EmulatorError> {
    let op = request.op();
    let bytes = encode_request(request);
    wire.calls.fetch_add(1, Ordering::Relaxed);
    wire.bytes_out
        .fetch_add(bytes.len() as u64, Ordering::Relaxed);
    metrics::counter!(telemetry::CLUSTER_BYTES, "node" => node.to_string(), "direction" => "out")
        .increment(bytes.len() as u64);
    let answered = host
        .call(|reply| EnvHostMessage::Call(bytes, reply), Some(timeout))
        .await;
    let bytes = match answered {
        Ok(CallResult::Success(b)) => b,
        Ok(CallResult::Timeout) => {
            return Err(EmulatorError::Timeout {
                op,
                ms: timeout.as_millis() as u64,
            })
        }
        Ok(CallResult::SenderError) => {
            return Err(EmulatorError::Unavailable(format!(
                "node {node} dropped the {op} call (it left the cluster)"
            )))
        }
        Err(e) => {
            return Err(EmulatorError::Unavailable(format!(
                "node {node}: sending {op}: {e}"
            )))
        }
    };
    metrics::counter!(telemetry::CLUSTER_BYTES, "node" => node.to_string(), "direction" => "in")
        .increment(bytes.len() as u64);
    wire.bytes_in
        .fetch_add(bytes.len() as u64, Ordering::Relaxed);
    decode_reply(&bytes)
        .and_then(|r| r.expect(request))
        .map_err(|e: WireError| e.into_env(op))
}

/// A node's env, driven from a worker's env thread on the head.
pub struct RemoteEnv {
    host: ActorRef<EnvHostMessage>,
    node: String,
    runtime: tokio::runtime::Handle,
    timeout: Duration,
    wire: Arc<WireStats>,
    /// What the last reset or step answered beyond its own result.
    probe: Option<StateProbe>,
    next: Option<Observation>,
}

impl RemoteEnv {
    fn ask(&self, request: EnvRequest) -> Result<EnvReply, EmulatorError> {
        self.runtime.block_on(call(
            &self.host,
            &self.node,
            &request,
            self.timeout,
            &self.wire,
        ))
    }
}

fn unexpected(op: &'static str) -> EmulatorError {
    EmulatorError::device(op, "the node's reply does not fit the request")
}

impl Env for RemoteEnv {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        self.next = None;
        let request = EnvRequest::Reset {
            task: Box::new(task.clone()),
        };
        match self.ask(request)? {
            EnvReply::Reset { obs, probe } => {
                self.probe = Some(probe);
                Ok(obs)
            }
            _ => Err(unexpected("reset")),
        }
    }

    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        if let Some(obs) = self.next.take() {
            return Ok(obs);
        }
        match self.ask(EnvRequest::Observe)? {
            EnvReply::Observed(obs) => Ok(obs),
            _ => Err(unexpected("observe")),
        }
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        let request = EnvRequest::Step {
            action: action.clone(),
        };
        match self.ask(request)? {
            EnvReply::Stepped {
                outcome,
                probe,
                next,
            } => {
                self.probe = Some(probe);
                self.next = next;
                Ok(outcome)
            }
            _ => Err(unexpected("step")),
        }
    }

    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        if let Some(p) = self.probe.take() {
            return Ok(p);
        }
        match self.ask(EnvRequest::Probe)? {
            EnvReply::Probed(p) => Ok(p),
            _ => Err(unexpected("probe")),
        }
    }

    fn close(&mut self) -> Result<(), EmulatorError> {
        Ok(())
    }
}

/// Builds a worker slot's env on a node's host; judging stays with the head's own factory
/// (the head's Verifier checks what the node's device reported).
pub struct RemoteFactory {
    pub host: ActorRef<EnvHostMessage>,
    pub node: String,
    pub runtime: tokio::runtime::Handle,
    pub timeout: Duration,
    pub wire: Arc<WireStats>,
    pub local: Arc<dyn EnvFactory>,
}

impl EnvFactory for RemoteFactory {
    /// Opens the host's env before the worker takes any work, so a node that stopped answering
    /// fails the worker's start (its slot takes no assignment and burns no attempt of one).
    /// The price: the supervisor waits for that start, up to the call timeout.
    fn env(&self, _slot: usize, incarnation: u32) -> Result<Box<dyn Env>, EmulatorError> {
        if self.host.get_status() != ActorStatus::Running {
            return Err(EmulatorError::Unavailable(format!(
                "node {} left the cluster",
                self.node
            )));
        }
        let env = RemoteEnv {
            host: self.host.clone(),
            node: self.node.clone(),
            runtime: self.runtime.clone(),
            timeout: self.timeout,
            wire: self.wire.clone(),
            probe: None,
            next: None,
        };
        // A restarted worker gets a fresh device, as a local one would.
        match env.ask(EnvRequest::Open { incarnation })? {
            EnvReply::Opened => Ok(Box::new(env)),
            _ => Err(unexpected("open")),
        }
    }

    fn judge(&self) -> Box<dyn TaskJudge + Send> {
        self.local.judge()
    }

    fn reachable(&self) -> Result<(), EmulatorError> {
        if self.host.get_status() != ActorStatus::Running {
            return Err(EmulatorError::Unavailable(format!(
                "node {} left the cluster",
                self.node
            )));
        }
        let hello = self.runtime.block_on(call(
            &self.host,
            &self.node,
            &EnvRequest::Hello,
            self.timeout,
            &self.wire,
        ));
        // Unavailable means the host left; a call that failed otherwise may be retried.
        let hello = hello.map_err(|e| match e {
            EmulatorError::Unavailable(why) => EmulatorError::device("hello", why),
            e => e,
        })?;
        match hello {
            EnvReply::Hello { .. } => Ok(()),
            _ => Err(unexpected("hello")),
        }
    }

    fn hindsight(&self) -> Hindsight {
        self.local.hindsight()
    }
}
