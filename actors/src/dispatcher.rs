//! The Dispatcher: the episode queue (task instances x G replicas, handed to idle workers that
//! ask for work) and the in-flight ledger that makes every assignment count exactly once
//! ([`ledger`], the functional core; [`actor`], the shell).

pub mod actor;
pub mod ledger;
