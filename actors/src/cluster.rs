//! Beyond one machine: nodes (`segactl node --join`) host environments for a head
//! (`segactl rollout --listen-nodes`) over ractor_cluster.
//!
//! The wire protocol and the reason for the cut (nodes host devices, the head plays the
//! episodes, so the exactly-once ledger never hears a remote claim) are in
//! [`crate::protocol::cluster`]. Here: [`head`] (the head's node server and the Membership
//! actor that turns process-group events into worker slots), [`node`] (a node's server and its
//! env hosts), [`host`] (the EnvHost actor), [`remote_env`] (the head's `Env` over the wire) and
//! [`tls`] (optional mutual TLS under the cookie).

use std::net::{SocketAddr, TcpListener};

use ractor::{Actor, ActorRef};
use ractor_cluster::node::NodeConnectionMode;
use ractor_cluster::{
    IncomingEncryptionMode, NodeEventSubscription, NodeServer, NodeServerMessage,
};
use thiserror::Error;

pub mod head;
pub mod host;
pub mod inference_host;
pub mod node;
pub mod remote_env;
pub mod tls;

/// Why the cluster could not start or a node was not admitted.
#[derive(Debug, Error)]
pub enum ClusterError {
    #[error("binding {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("starting {0}: {1}")]
    Spawn(&'static str, #[source] ractor::SpawnErr),
    #[error("the node server refused a request: {0}")]
    Send(String),
    #[error("connecting to the head at {0}: {1}")]
    Connect(SocketAddr, String),
    #[error("connecting to the head at {head} ({what})")]
    Dial {
        head: SocketAddr,
        /// The step that failed: the TCP connection or the TLS handshake.
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("the head at {0} refused this node: it closed the session during authentication (a wrong cookie, or TLS on one side only: the head and every node need the same --tls-* settings)")]
    Refused(SocketAddr),
    #[error("TLS")]
    Tls(#[from] tls::TlsError),
}

/// `addr` with its port resolved: port 0 asks the OS for a free one. ractor_cluster's node
/// server does not report the port it bound, so the port is taken here and handed to it (a
/// small window in which another process could take it; the node server's bind then fails
/// loudly).
pub fn free_port(addr: SocketAddr) -> Result<SocketAddr, ClusterError> {
    if addr.port() != 0 {
        return Ok(addr);
    }
    let l = TcpListener::bind(addr).map_err(|source| ClusterError::Bind { addr, source })?;
    l.local_addr()
        .map_err(|source| ClusterError::Bind { addr, source })
}

/// Starts a node server named `name` on `addr` (port 0: a free one), in isolated mode (it
/// connects to no peer of its peers), accepting only TLS when `tls` is given, with `events`
/// subscribed; returns the address it listens on.
pub async fn node_server(
    addr: SocketAddr,
    cookie: &str,
    name: &str,
    tls: Option<&tls::Tls>,
    events: impl NodeEventSubscription,
) -> Result<(SocketAddr, ActorRef<NodeServerMessage>), ClusterError> {
    let addr = free_port(addr)?;
    let encryption = tls.map(|t| IncomingEncryptionMode::Tls(t.acceptor.clone()));
    let server = NodeServer::new(
        addr.port(),
        cookie.to_string(),
        name.to_string(),
        addr.ip().to_string(),
        encryption,
        Some(NodeConnectionMode::Isolated),
    )
    .with_listen_addr(addr.ip());
    let (server, _) = Actor::spawn(None, server, ())
        .await
        .map_err(|e| ClusterError::Spawn("the node server", e))?;
    server
        .cast(NodeServerMessage::SubscribeToEvents {
            id: name.to_string(),
            subscription: Box::new(events),
        })
        .map_err(|e| ClusterError::Send(e.to_string()))?;
    Ok((addr, server))
}

/// A cookie file's contents: the first line, trimmed; an empty one is refused.
pub fn read_cookie(path: &std::path::Path) -> std::io::Result<String> {
    let text = std::fs::read_to_string(path)?;
    let cookie = text.lines().next().unwrap_or("").trim().to_string();
    if cookie.is_empty() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "the cookie file is empty",
        ));
    }
    Ok(cookie)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cookie_file_gives_its_first_line_and_an_empty_one_is_refused() {
        let dir = std::env::temp_dir().join(format!("segactl-cookie-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let f = dir.join("cookie");
        std::fs::write(&f, "  s3cret \nignored\n").expect("write");
        assert_eq!(read_cookie(&f).expect("reads"), "s3cret");
        std::fs::write(&f, "\n").expect("write");
        assert!(read_cookie(&f).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn port_zero_becomes_a_free_loopback_port() {
        let a = free_port("127.0.0.1:0".parse().expect("addr")).expect("free port");
        assert!(a.ip().is_loopback());
        assert_ne!(a.port(), 0);
    }
}
