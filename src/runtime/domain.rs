//! The iceoryx2 domain a calflow process lives in.
//!
//! iceoryx2 keeps every node and service of a machine in one namespace, told apart by the
//! prefix of its files in /dev/shm and /tmp/iceoryx2. `--domain NAME` (or `CALFLOW_DOMAIN`,
//! which the launcher hands its stages) gives a process the prefix `iox2_NAME_`: two launchers
//! in two domains share nothing through shared memory, as if on two machines, and meet only
//! over Zenoh (docs/hosts.md). Without a domain, iceoryx2's own default prefix.

use std::sync::OnceLock;

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, SemanticString};

/// Environment variable naming the domain; set by `--domain` and inherited by stages.
pub const DOMAIN_ENV: &str = "CALFLOW_DOMAIN";

/// The domain's name, checked: it becomes part of file names.
pub fn check(name: &str) -> Result<(), String> {
    crate::pipeline::check_name(name).map_err(|m| format!("--domain {m}"))
}

/// This process's domain, if it has one (`--domain` checks the name it is given).
pub fn name() -> Option<String> {
    std::env::var(DOMAIN_ENV)
        .ok()
        .filter(|d| !d.is_empty() && check(d).is_ok())
}

/// Enters `domain` for this process and every process it starts. Call before the first
/// iceoryx2 node is made.
pub fn enter(domain: &str) -> Result<(), String> {
    check(domain)?;
    // SAFETY of set_var: called from `main` before any thread is started.
    std::env::set_var(DOMAIN_ENV, domain);
    Ok(())
}

/// The iceoryx2 configuration of this process's domain: every node, service listing and
/// clean-up of calflow uses it.
pub fn config() -> &'static Config {
    static CONFIG: OnceLock<Config> = OnceLock::new();
    CONFIG.get_or_init(|| {
        let mut config = Config::global_config().clone();
        if let Some(domain) = name() {
            config.global.prefix = FileName::new(format!("iox2_{domain}_").as_bytes())
                .expect("a checked domain makes a valid file name");
        }
        config
    })
}

/// A suffix for this process's files outside iceoryx2 (the pipeline's name lock, its run
/// directory), so that one pipeline runs once per domain: `@NAME`, or nothing.
pub fn suffix() -> String {
    name().map(|d| format!("@{d}")).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_domain_name_must_make_a_file_name() {
        assert!(check("sensor-1").is_ok());
        for bad in ["", "a/b", "a b", "..", &"x".repeat(33)] {
            let e = check(bad).unwrap_err();
            assert!(e.starts_with("--domain"), "{e}");
        }
    }
}
