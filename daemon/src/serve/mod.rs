//! The daemon: the TOML config, the sans-IO cycle controller, the pipeline
//! worker thread, cameras, the PLC links (serial, CAN) and the systemd
//! notifier, joined by the async shell in [`run`].

pub mod blackbox;
pub mod camera;
pub mod can_link;
pub mod config;
pub mod cycle;
pub mod link;
pub mod notify;
pub mod port;
pub mod run;
pub mod worker;
