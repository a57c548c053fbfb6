//! The EnvHost actor (on a node): owns one environment on a thread of its own and answers the
//! head's env calls ([`EnvRequest`]) with encoded [`EnvReply`]s. It keeps no episode state
//! beyond the device's own: which episode is played, and whether it counts, is the head's.

use std::sync::Arc;
use std::time::Duration;

use ractor::{Actor, ActorProcessingErr, ActorRef};

use crate::emulator::env::{EmulatorError, Env};
use crate::emulator::env_thread::{EnvThread, Ran};
use crate::emulator::factory::EnvFactory;
use crate::protocol::cluster::{
    decode_request, encode_reply, EnvHostMessage, EnvReply, EnvRequest, WIRE_VERSION,
};

pub struct EnvHostArgs {
    /// This node's name (the head labels metrics and episodes with it).
    pub node: Arc<str>,
    pub slot: usize,
    pub factory: Arc<dyn EnvFactory>,
    /// How long one env call may take on the device.
    pub timeout: Duration,
}

pub struct EnvHostActor;

pub struct EnvHostState {
    node: Arc<str>,
    slot: usize,
    factory: Arc<dyn EnvFactory>,
    timeout: Duration,
    /// None until the head opens it, and after a call on it hung.
    env: Option<EnvThread>,
}

impl EnvHostState {
    /// Serves one request; the reply is already encoded (a screenshot is compressed on the
    /// env's thread, off the executor).
    async fn serve(&mut self, request: EnvRequest) -> Vec<u8> {
        let op = request.op();
        let answer = match request {
            EnvRequest::Hello => Ok(EnvReply::Hello {
                node: self.node.to_string(),
                version: WIRE_VERSION,
            }),
            EnvRequest::Open { incarnation } => self.open(incarnation).await,
            other => return self.on_env(other).await,
        };
        let reply = answer.unwrap_or_else(|e| EnvReply::failed(op, &e));
        encode(op, &reply)
    }

    async fn open(&mut self, incarnation: u32) -> Result<EnvReply, EmulatorError> {
        drop(self.env.take());
        let (factory, slot) = (self.factory.clone(), self.slot);
        let name = format!("host-{slot}.{incarnation}");
        self.env = Some(EnvThread::open(&name, move || factory.env(slot, incarnation)).await?);
        Ok(EnvReply::Opened)
    }

    async fn on_env(&mut self, request: EnvRequest) -> Vec<u8> {
        let op = request.op();
        let Some(env) = &self.env else {
            let e = EmulatorError::device(op, "the head has not opened this host's env");
            return encode(op, &EnvReply::failed(op, &e));
        };
        let ran = env
            .run(self.timeout, move |e| {
                let reply = answer(e, request)?;
                Ok(encode(op, &reply))
            })
            .await;
        let e = match ran {
            Ran::Done(Ok(bytes)) => return bytes,
            Ran::Done(Err(e)) => e,
            Ran::Panicked(_) => EmulatorError::device(op, "the env panicked"),
            Ran::TimedOut => {
                // The env stays with its stuck thread; the head's worker fails and reopens.
                self.env = None;
                EmulatorError::Timeout {
                    op,
                    ms: self.timeout.as_millis() as u64,
                }
            }
            Ran::Gone => {
                self.env = None;
                EmulatorError::device(op, "the env thread is gone")
            }
        };
        encode(op, &EnvReply::failed(op, &e))
    }
}

/// Runs one env request on the env's thread.
fn answer(e: &mut dyn Env, request: EnvRequest) -> Result<EnvReply, EmulatorError> {
    Ok(match request {
        EnvRequest::Reset { task } => {
            let obs = e.reset(&task)?;
            EnvReply::Reset {
                obs,
                probe: e.probe()?,
            }
        }
        EnvRequest::Step { action } => {
            let outcome = e.step(&action)?;
            let probe = e.probe()?;
            let next = if outcome.done {
                None
            } else {
                Some(e.observe()?)
            };
            EnvReply::Stepped {
                outcome,
                probe,
                next,
            }
        }
        EnvRequest::Observe => EnvReply::Observed(e.observe()?),
        EnvRequest::Probe => EnvReply::Probed(e.probe()?),
        EnvRequest::Hello | EnvRequest::Open { .. } => {
            return Err(EmulatorError::device(request.op(), "not an env call"))
        }
    })
}

fn encode(op: &str, reply: &EnvReply) -> Vec<u8> {
    encode_reply(reply).unwrap_or_else(|e| {
        let failed = EnvReply::Failed {
            op: op.to_string(),
            kind: "device".into(),
            detail: format!("encoding the reply: {e}"),
        };
        encode_reply(&failed).expect("a reply without a screenshot always encodes")
    })
}

impl Actor for EnvHostActor {
    type Msg = EnvHostMessage;
    type State = EnvHostState;
    type Arguments = EnvHostArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: EnvHostArgs,
    ) -> Result<EnvHostState, ActorProcessingErr> {
        Ok(EnvHostState {
            node: args.node,
            slot: args.slot,
            factory: args.factory,
            timeout: args.timeout,
            env: None,
        })
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: EnvHostMessage,
        state: &mut EnvHostState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            EnvHostMessage::Call(bytes, reply) => {
                let answer = match decode_request(&bytes) {
                    Ok(request) => state.serve(request).await,
                    Err(e) => {
                        tracing::warn!("refused a malformed request from the head: {e}");
                        let failed = EnvReply::Failed {
                            op: "decode".into(),
                            kind: "device".into(),
                            detail: e.to_string(),
                        };
                        encode("decode", &failed)
                    }
                };
                let _ = reply.send(answer);
            }
        }
        Ok(())
    }
}
