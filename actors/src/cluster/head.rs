//! The head's side of the cluster: its NodeServer (cookie-authenticated, loopback unless told
//! otherwise), the node events it logs (a refused connection included), and the Membership
//! actor that turns ractor_cluster's process-group events on [`ENV_HOSTS`] into worker slots.

use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ractor::pg::{self, GroupChangeMessage};
use ractor::{Actor, ActorCell, ActorId, ActorProcessingErr, ActorRef, SupervisionEvent};
use ractor_cluster::node::NodeServerSessionInformation;
use ractor_cluster::{NodeEventSubscription, NodeServerMessage};

use crate::cluster::remote_env::{call, RemoteFactory, WireStats};
use crate::cluster::{node_server, ClusterError};
use crate::emulator::factory::EnvFactory;
use crate::protocol::cluster::{EnvHostMessage, EnvReply, EnvRequest, MembershipMessage};
use crate::protocol::cluster::{ENV_HOSTS, WIRE_VERSION};
use crate::protocol::{NodeEnv, SupervisorMessage};
use crate::telemetry;

/// How the head listens for nodes.
#[derive(Clone, Debug)]
pub struct HeadConfig {
    /// Port 0 picks a free one; [`Head::addr`] says which.
    pub listen: SocketAddr,
    pub cookie: String,
    /// How long one env call on a node may take (the worker's step timeout).
    pub timeout: Duration,
    /// Accept only TLS sessions from nodes with a certificate of the cluster's CA.
    pub tls: Option<crate::cluster::tls::Tls>,
}

/// A listening head.
pub struct Head {
    pub addr: SocketAddr,
    pub server: ActorRef<NodeServerMessage>,
    pub membership: ActorRef<MembershipMessage>,
    /// What crossed the wire so far.
    pub wire: Arc<WireStats>,
    /// Whether nodes must speak TLS.
    pub tls: bool,
}

impl Head {
    /// How many node env hosts serve the head now.
    pub async fn hosts(&self) -> usize {
        let r = self
            .membership
            .call(|reply| MembershipMessage::Hosts { reply }, None)
            .await;
        match r {
            Ok(ractor::rpc::CallResult::Success(n)) => n,
            _ => 0,
        }
    }

    /// Stops the node server and the membership actor (nodes see the session close).
    pub fn stop(&self) {
        self.membership.stop(None);
        self.server.stop(None);
    }
}

/// Starts listening for nodes; their env hosts become worker slots of `supervisor`. `local` is
/// the head's own env factory: the Verifier judges with it.
pub async fn listen(
    cfg: HeadConfig,
    supervisor: ActorRef<SupervisorMessage>,
    local: Arc<dyn EnvFactory>,
) -> Result<Head, ClusterError> {
    let log = NodeLog::default();
    let tls = cfg.tls.as_ref();
    let (addr, server) = node_server(cfg.listen, &cfg.cookie, "segactl-head", tls, log).await?;
    let wire = Arc::new(WireStats::default());
    let args = MembershipArgs {
        supervisor,
        runtime: tokio::runtime::Handle::current(),
        timeout: cfg.timeout,
        wire: wire.clone(),
        local,
    };
    let (membership, _) = Actor::spawn(None, MembershipActor, args)
        .await
        .map_err(|e| ClusterError::Spawn("the membership actor", e))?;
    Ok(Head {
        addr,
        server,
        membership,
        wire,
        tls: cfg.tls.is_some(),
    })
}

/// Logs node sessions: who joined, who left, and who was refused before authenticating (a
/// wrong cookie: ractor_cluster closes such a session during its handshake).
#[derive(Default)]
struct NodeLog {
    authenticated: Mutex<HashSet<u64>>,
}

fn peer(ses: &NodeServerSessionInformation) -> String {
    match &ses.peer_name {
        Some(n) => format!("{} ({})", n.name, ses.peer_addr),
        None => ses.peer_addr.clone(),
    }
}

impl NodeEventSubscription for NodeLog {
    fn node_session_opened(&self, ses: NodeServerSessionInformation) {
        tracing::info!("cluster: connection from {}", ses.peer_addr);
    }

    fn node_session_disconnected(&self, ses: NodeServerSessionInformation) {
        let was = self
            .authenticated
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .remove(&ses.node_id);
        if was {
            tracing::warn!("cluster: node {} left", peer(&ses));
            metrics::counter!(telemetry::CLUSTER_SESSIONS, "event" => "left").increment(1);
        } else {
            tracing::warn!(
                "cluster: refused node {}: it did not authenticate (wrong cookie?)",
                peer(&ses)
            );
            metrics::counter!(telemetry::CLUSTER_SESSIONS, "event" => "refused").increment(1);
        }
    }

    fn node_session_authenticated(&self, ses: NodeServerSessionInformation) {
        self.authenticated
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .insert(ses.node_id);
        tracing::info!("cluster: node {} authenticated", peer(&ses));
        metrics::counter!(telemetry::CLUSTER_SESSIONS, "event" => "joined").increment(1);
    }
}

pub struct MembershipArgs {
    pub supervisor: ActorRef<SupervisorMessage>,
    pub runtime: tokio::runtime::Handle,
    pub timeout: Duration,
    pub wire: Arc<WireStats>,
    pub local: Arc<dyn EnvFactory>,
}

pub struct MembershipActor;

pub struct MembershipState {
    args: MembershipArgs,
    /// Hosts serving the head, with their node's name.
    hosts: HashMap<ActorId, Arc<str>>,
}

impl MembershipState {
    /// Greets hosts that appeared in the group and hands the valid ones to the supervisor.
    async fn joined(&mut self, cells: Vec<ActorCell>) {
        let mut envs = Vec::new();
        for cell in cells {
            let id = cell.get_id();
            if id.is_local() || self.hosts.contains_key(&id) {
                continue;
            }
            let host: ActorRef<EnvHostMessage> = cell.into();
            let (timeout, wire) = (self.args.timeout, &self.args.wire);
            let hello = call(&host, "?", &EnvRequest::Hello, timeout, wire).await;
            let node: Arc<str> = match hello {
                Ok(EnvReply::Hello { node, version }) if version == WIRE_VERSION => node.into(),
                Ok(EnvReply::Hello { node, version }) => {
                    tracing::error!(
                        "cluster: refused {node}'s host {id}: wire version {version}, this head speaks {WIRE_VERSION}"
                    );
                    continue;
                }
                Ok(_) => continue,
                Err(e) => {
                    tracing::error!("cluster: host {id} did not answer hello: {e}");
                    continue;
                }
            };
            tracing::info!("cluster: {node} serves env host {id}");
            self.hosts.insert(id, node.clone());
            envs.push(NodeEnv {
                host: id,
                node: node.clone(),
                factory: Arc::new(RemoteFactory {
                    host,
                    node: node.to_string(),
                    runtime: self.args.runtime.clone(),
                    timeout: self.args.timeout,
                    wire: self.args.wire.clone(),
                    local: self.args.local.clone(),
                }),
            });
        }
        metrics::gauge!(telemetry::CLUSTER_HOSTS).set(self.hosts.len() as f64);
        if !envs.is_empty() {
            let _ = self
                .args
                .supervisor
                .cast(SupervisorMessage::EnvsJoined(envs));
        }
    }

    fn left(&mut self, cells: Vec<ActorCell>) {
        let gone: Vec<ActorId> = cells
            .iter()
            .map(ActorCell::get_id)
            .filter(|id| self.hosts.remove(id).is_some())
            .collect();
        metrics::gauge!(telemetry::CLUSTER_HOSTS).set(self.hosts.len() as f64);
        if !gone.is_empty() {
            tracing::warn!("cluster: {} env hosts left", gone.len());
            let _ = self.args.supervisor.cast(SupervisorMessage::EnvsLeft(gone));
        }
    }
}

impl Actor for MembershipActor {
    type Msg = MembershipMessage;
    type State = MembershipState;
    type Arguments = MembershipArgs;

    async fn pre_start(
        &self,
        myself: ActorRef<Self::Msg>,
        args: MembershipArgs,
    ) -> Result<MembershipState, ActorProcessingErr> {
        pg::monitor(ENV_HOSTS.to_string(), myself.get_cell());
        Ok(MembershipState {
            args,
            hosts: HashMap::new(),
        })
    }

    async fn post_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut MembershipState,
    ) -> Result<(), ActorProcessingErr> {
        state.joined(pg::get_members(&ENV_HOSTS.to_string())).await;
        Ok(())
    }

    async fn post_stop(
        &self,
        myself: ActorRef<Self::Msg>,
        _state: &mut MembershipState,
    ) -> Result<(), ActorProcessingErr> {
        pg::demonitor(ENV_HOSTS.to_string(), myself.get_id());
        Ok(())
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: MembershipMessage,
        state: &mut MembershipState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            MembershipMessage::Hosts { reply } => {
                let _ = reply.send(state.hosts.len());
            }
        }
        Ok(())
    }

    async fn handle_supervisor_evt(
        &self,
        _myself: ActorRef<Self::Msg>,
        event: SupervisionEvent,
        state: &mut MembershipState,
    ) -> Result<(), ActorProcessingErr> {
        match event {
            SupervisionEvent::ProcessGroupChanged(GroupChangeMessage::Join(_, group, cells))
                if group == ENV_HOSTS =>
            {
                state.joined(cells).await;
            }
            SupervisionEvent::ProcessGroupChanged(GroupChangeMessage::Leave(_, group, cells))
                if group == ENV_HOSTS =>
            {
                state.left(cells);
            }
            _ => {}
        }
        Ok(())
    }
}
