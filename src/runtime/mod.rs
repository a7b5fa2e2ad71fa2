//! The runtime: record types, ports over iceoryx2, the stage process loop, the launcher and
//! its supervisor. Stages (in `crate::stages`) are thin loops built on it.

pub mod launcher;
pub mod port;
pub mod records;
pub mod stage;
pub mod status;
