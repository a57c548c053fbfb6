//! A node (`segactl node --join`): N env hosts, and with `--serve-inference` an inference host
//! in front of the node's own Inference actor, that join the head's cluster and serve its
//! workers until the head closes the session.

use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ractor::{pg, Actor, ActorRef};
use ractor_cluster::node::NodeServerSessionInformation;
use ractor_cluster::{ClientConnectErr, NodeEventSubscription};
use tokio::sync::mpsc;

use crate::cluster::host::{EnvHostActor, EnvHostArgs};
use crate::cluster::inference_host::{InferenceHostActor, InferenceHostArgs, SpawnInference};
use crate::cluster::{node_server, ClusterError};
use crate::config::RestartPolicy;
use crate::emulator::factory::EnvFactory;
use crate::inference::actor::{InferenceActor, InferenceArgs};
use crate::inference::factory::PolicyFactory;
use crate::protocol::cluster::inference::{InferenceHostMessage, INFERENCE_HOSTS};
use crate::protocol::cluster::{EnvHostMessage, ENV_HOSTS};

/// What a node runs.
#[derive(Clone, Debug)]
pub struct NodeConfig {
    /// The head's cluster address (`segactl rollout --listen-nodes`).
    pub head: SocketAddr,
    pub cookie: String,
    /// Unique in the cluster; labels this node's episodes and metrics on the head.
    pub name: String,
    pub workers: usize,
    /// Where this node's own node server listens (loopback unless told otherwise).
    pub listen: IpAddr,
    /// How long one env call may take on the device.
    pub timeout: Duration,
    /// How long the head has to admit this node.
    pub admit_timeout: Duration,
    /// Dial the head over TLS (and accept only TLS on this node's own server).
    pub tls: Option<crate::cluster::tls::Tls>,
    /// The name the head's certificate must hold: `--join`'s host (a name or an address).
    pub head_name: String,
    /// Serve an Inference actor to the head's workers (`--serve-inference`).
    pub inference: Option<ServedInference>,
    /// How long one step's decision may take on it.
    pub inference_timeout: Duration,
}

/// The Inference actor a node serves: how its inference host starts it (again, after a
/// failure), linked to the host.
#[derive(Clone)]
pub struct ServedInference {
    pub name: &'static str,
    pub spawn: SpawnInference,
    pub restart: RestartPolicy,
}

impl std::fmt::Debug for ServedInference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServedInference")
            .field("policy", &self.name)
            .field("restart", &self.restart)
            .finish_non_exhaustive()
    }
}

impl ServedInference {
    /// An Inference actor serving `policy`, as the head's would.
    pub fn new(policy: Arc<dyn PolicyFactory>) -> ServedInference {
        let name = policy.name();
        let spawn: SpawnInference = Arc::new(move |supervisor| {
            let args = InferenceArgs {
                policy: policy.clone(),
                version: 0,
            };
            Box::pin(async move {
                Actor::spawn_linked(None, InferenceActor, args, supervisor)
                    .await
                    .map(|(actor, _)| actor)
            })
        });
        ServedInference {
            name,
            spawn,
            restart: RestartPolicy::default(),
        }
    }
}

/// How a node's service ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Served {
    /// Decisions the inference host answered.
    pub decisions: u64,
    /// Restarts of the node's Inference actor.
    pub inference_restarts: u64,
    /// The inference host gave up (its Inference actor kept failing) before the head closed
    /// the session.
    pub inference_failed: bool,
}

/// A session event, as the node waits on it.
#[derive(Debug)]
enum Event {
    Ready,
    Closed { authenticated: bool },
}

struct Events {
    tx: mpsc::UnboundedSender<Event>,
    authenticated: std::sync::atomic::AtomicBool,
}

impl NodeEventSubscription for Events {
    fn node_session_opened(&self, _ses: NodeServerSessionInformation) {}

    fn node_session_disconnected(&self, _ses: NodeServerSessionInformation) {
        let authenticated = self.authenticated.load(std::sync::atomic::Ordering::SeqCst);
        let _ = self.tx.send(Event::Closed { authenticated });
    }

    fn node_session_authenticated(&self, _ses: NodeServerSessionInformation) {
        self.authenticated
            .store(true, std::sync::atomic::Ordering::SeqCst);
    }

    fn node_session_ready(&self, _ses: NodeServerSessionInformation) {
        let _ = self.tx.send(Event::Ready);
    }
}

/// What a node hosts for its head.
struct Hosted {
    env: Vec<ActorRef<EnvHostMessage>>,
    inference: Option<ActorRef<InferenceHostMessage>>,
    /// Ends when the inference host stops.
    inference_ended: Option<ractor::concurrency::JoinHandle<()>>,
    /// Decisions the inference host answered.
    served: Arc<AtomicU64>,
    restarts: tokio::sync::watch::Receiver<u64>,
}

/// A node admitted by its head.
pub struct Node {
    events: mpsc::UnboundedReceiver<Event>,
    hosted: Hosted,
    server: ActorRef<ractor_cluster::NodeServerMessage>,
}

impl Node {
    /// Waits until the head closes the session (its rollout ended, or it died), or until the
    /// inference host gives up; says what the node served.
    pub async fn serve(mut self) -> Served {
        let mut ended = self.hosted.inference_ended.take();
        let inference_failed = loop {
            let host_ended = async {
                match ended.as_mut() {
                    Some(h) => {
                        let _ = h.await;
                    }
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                e = self.events.recv() => {
                    if matches!(e, None | Some(Event::Closed { .. })) {
                        break false;
                    }
                }
                () = host_ended => break true,
            }
        };
        shut_down(&self.server, &self.hosted).await;
        Served {
            decisions: self.hosted.served.load(Ordering::Relaxed),
            inference_restarts: *self.hosted.restarts.borrow(),
            inference_failed,
        }
    }
}

/// Stops the hosts and the node server and waits for the server (whose listener would
/// otherwise be respawned, noisily, while the runtime shuts down).
async fn shut_down(server: &ActorRef<ractor_cluster::NodeServerMessage>, hosted: &Hosted) {
    for h in &hosted.env {
        h.stop(None);
    }
    if let Some(h) = &hosted.inference {
        h.stop(None);
    }
    let _ = server
        .stop_and_wait(None, Some(Duration::from_secs(2)))
        .await;
}

/// Spawns the env hosts (and the inference host) and joins them to their process groups,
/// which the head sees once the session is up.
async fn start_hosts(
    cfg: &NodeConfig,
    factory: Arc<dyn EnvFactory>,
) -> Result<Hosted, ClusterError> {
    let node: Arc<str> = cfg.name.clone().into();
    let mut env = Vec::with_capacity(cfg.workers);
    for slot in 0..cfg.workers {
        let args = EnvHostArgs {
            node: node.clone(),
            slot,
            factory: factory.clone(),
            timeout: cfg.timeout,
        };
        let (h, _) = Actor::spawn(None, EnvHostActor, args)
            .await
            .map_err(|e| ClusterError::Spawn("an env host", e))?;
        env.push(h);
    }
    if !env.is_empty() {
        let cells = env.iter().map(|h| h.get_cell()).collect();
        pg::join(ENV_HOSTS.to_string(), cells);
    }
    let served = Arc::new(AtomicU64::new(0));
    let (restarts_tx, restarts) = tokio::sync::watch::channel(0);
    let (inference, inference_ended) = match &cfg.inference {
        None => (None, None),
        Some(s) => {
            let args = InferenceHostArgs {
                node,
                spawn: s.spawn.clone(),
                timeout: cfg.inference_timeout,
                served: served.clone(),
                restarts: restarts_tx,
                restart: s.restart.clone(),
            };
            let (h, ended) = Actor::spawn(None, InferenceHostActor, args)
                .await
                .map_err(|e| ClusterError::Spawn("the inference host", e))?;
            pg::join(INFERENCE_HOSTS.to_string(), vec![h.get_cell()]);
            (Some(h), Some(ended))
        }
    };
    Ok(Hosted {
        env,
        inference,
        inference_ended,
        served,
        restarts,
    })
}

/// Opens the session to the head, over TLS when configured.
async fn dial(
    server: &ActorRef<ractor_cluster::NodeServerMessage>,
    cfg: &NodeConfig,
) -> Result<(), ClusterError> {
    let head = cfg.head;
    let dialed = match &cfg.tls {
        Some(tls) => {
            let name = crate::cluster::tls::server_name(&cfg.head_name)?;
            ractor_cluster::client_connect_enc(server, head, tls.connector.clone(), name).await
        }
        None => ractor_cluster::client_connect(server, head).await,
    };
    dialed.map_err(|e| match e {
        ClientConnectErr::Socket(source) => ClusterError::Dial {
            head,
            what: "TCP",
            source,
        },
        ClientConnectErr::Encryption(source) => ClusterError::Dial {
            head,
            what: "TLS handshake",
            source,
        },
        ClientConnectErr::Messaging(e) => ClusterError::Send(e.to_string()),
    })
}

/// Starts the node's server and hosts and connects to the head; returns once the head
/// admitted it (authenticated and exchanged groups), or why it did not.
pub async fn join(cfg: NodeConfig, factory: Arc<dyn EnvFactory>) -> Result<Node, ClusterError> {
    let (tx, mut events) = mpsc::unbounded_channel();
    let subscription = Events {
        tx,
        authenticated: false.into(),
    };
    let own = SocketAddr::new(cfg.listen, 0);
    let tls = cfg.tls.as_ref();
    let (_, server) = node_server(own, &cfg.cookie, &cfg.name, tls, subscription).await?;
    let hosted = start_hosts(&cfg, factory).await?;
    if let Err(e) = dial(&server, &cfg).await {
        shut_down(&server, &hosted).await;
        return Err(e);
    }
    let admitted = tokio::time::timeout(cfg.admit_timeout, events.recv()).await;
    if !matches!(admitted, Ok(Some(Event::Ready))) {
        shut_down(&server, &hosted).await;
    }
    match admitted {
        Ok(Some(Event::Ready)) => Ok(Node {
            events,
            hosted,
            server,
        }),
        Ok(Some(Event::Closed {
            authenticated: false,
        })) => Err(ClusterError::Refused(cfg.head)),
        Ok(Some(Event::Closed { .. })) | Ok(None) => Err(ClusterError::Connect(
            cfg.head,
            "the session closed before it was ready".into(),
        )),
        Err(_) => Err(ClusterError::Connect(
            cfg.head,
            format!("not admitted within {:?}", cfg.admit_timeout),
        )),
    }
}
