//! A custom stage: a first-order low-pass filter, `y += alpha·(x − y)`, per axis.
//!
//! Build it with `cargo build --release --example lowpass`, then wire it into a pipeline as a
//! `command` stage (see `README.md` beside this file).

use calflow::runtime::records::Sample;
use calflow::runtime::stage::{run_filter, Filter, StageContext};
use serde::Deserialize;

/// The stage's own keys, from its table in the pipeline file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    /// Smoothing factor in (0, 1]: 1 passes the input through unchanged.
    alpha: f64,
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
}

fn main() -> anyhow::Result<()> {
    calflow::runtime::init_logging();
    let mut ctx = StageContext::from_env()?;
    let config: Config = ctx.config()?;
    if !(config.alpha > 0.0 && config.alpha <= 1.0) {
        anyhow::bail!(
            "stage `{}`: `alpha` must be in (0, 1], not {}",
            ctx.name(),
            config.alpha
        );
    }
    run_filter(
        &mut ctx,
        &mut LowPass {
            alpha: config.alpha,
            state: None,
        },
    )
}
