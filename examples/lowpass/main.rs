//! A custom stage: a first-order low-pass filter, `y += alpha·(x − y)`, per axis.
//!
//! Build it with `cargo build --release --example lowpass`, then wire it into a pipeline as a
//! `command` stage (see `README.md` beside this file).

use calflow::runtime::filter::{run_filter, Filter};
use calflow::runtime::records::Sample;
use calflow::stages::{KeyError, Keys};
use serde::Deserialize;

/// The stage's own keys, from its table in the pipeline file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// Smoothing factor in (0, 1]: 1 passes the input through unchanged.
    alpha: f64,
}

impl Keys for Config {
    fn check(&self) -> Result<(), KeyError> {
        if self.alpha > 0.0 && self.alpha <= 1.0 {
            Ok(())
        } else {
            Err(KeyError::new(
                "alpha",
                format!("must be in (0, 1], not {}", self.alpha),
            ))
        }
    }
}

struct LowPass {
    alpha: f64,
    state: Option<[f64; 3]>,
}

impl Filter for LowPass {
    fn process(
        &mut self,
        batch: &[Sample],
        lost: u64,
        out: &mut Vec<Sample>,
    ) -> anyhow::Result<()> {
        if lost > 0 {
            // Samples are missing: restart from the next one rather than smooth across the gap.
            self.state = None;
        }
        for sample in batch {
            let x = sample.a();
            let y = match self.state {
                Some(y) => [0, 1, 2].map(|i| y[i] + self.alpha * (x[i] - y[i])),
                None => x,
            };
            self.state = Some(y);
            let mut filtered = *sample;
            filtered.set_a(y);
            out.push(filtered);
        }
        Ok(())
    }

    // Saved with the stage's checkpoint, so that a restarted filter goes on smoothly.
    fn save(&self) -> serde_json::Value {
        serde_json::json!(self.state)
    }

    fn restore(&mut self, saved: serde_json::Value) -> anyhow::Result<()> {
        self.state = serde_json::from_value(saved)?;
        Ok(())
    }
}

fn main() -> std::process::ExitCode {
    calflow::runtime::init_logging();
    // The runtime does the rest: readiness, waiting, checkpoints, end of stream, SIGTERM,
    // and the exit code that tells the launcher how the stage ended.
    calflow::runtime::stage::main(|ctx| {
        let config: Config = ctx.config()?;
        let filter = LowPass {
            alpha: config.alpha,
            state: None,
        };
        run_filter(ctx, filter)
    })
}
