//! The runtime: record types, ports over iceoryx2, the stage process loop, the launcher and
//! its supervisor, and the driver that runs every stage's life. Stages (in `crate::stages`)
//! are small implementations of [`driver::Stage`].

pub mod bridge;
pub mod checkpoint;
pub mod domain;
pub mod driver;
pub mod filter;
pub mod harness;
pub mod launcher;
pub mod links;
pub mod logs;
pub mod port;
pub mod records;
pub mod stage;
pub mod status;

/// Logs go to stderr through `tracing`; `RUST_LOG` sets the level (default `info`).
pub fn init_logging() {
    // Zenoh's sessions (hosts, remote taps) say at info level what they open and close.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(
            "info,zenoh=warn,zenoh_transport=warn,zenoh_link_commons=warn,zenoh_link_tcp=warn,zenoh_link_tls=warn",
        )
    });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        // Through `logs::LogWriter`: `calflow run` on a terminal sends its log to a file.
        // Plain text either way, so the files read cleanly.
        .with_writer(|| logs::LogWriter)
        .with_target(false)
        .with_ansi(false)
        .try_init();
    // iceoryx2 logs through its own logger; keep it to errors (it warns that it runs
    // without a config file, which is how calflow uses it).
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
}
