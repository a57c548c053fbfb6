//! Environments: the [`env::Env`] trait every backend implements, the synchronous episode
//! loop ([`episode`]), and the backends themselves (SimWorld, the embedded simulated phone,
//! in [`sim`]).

pub mod adb;
pub mod chaos;
pub mod env;
pub mod env_thread;
pub mod episode;
pub mod factory;
pub mod playthrough;
pub mod sim;
pub mod simdevice;
pub mod worker;
