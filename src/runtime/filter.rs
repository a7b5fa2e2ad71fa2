//! The smallest stage a user writes: a [`Filter`] from samples to samples. The runtime runs
//! it as a [`Stage`] (see `examples/lowpass` and docs/custom-stage.md).

use std::rc::Rc;

use serde::{Deserialize, Serialize};

use super::driver::{stats, Stage, Step};
use super::port::{Input, InputEvents, Output, OutputPort, Qos};
use super::records::Sample;
use super::stage::StageContext;
use super::status::StageStats;

/// A stage that turns a stream of samples into another, one batch at a time.
pub trait Filter {
    /// Appends the output for `batch` to `out`. `lost` counts samples missing just before the
    /// batch (a gap upstream); a filter usually resets its state then.
    fn process(&mut self, batch: &[Sample], lost: u64, out: &mut Vec<Sample>)
        -> anyhow::Result<()>;

    /// Called once when the input has ended, to emit anything still held.
    fn finish(&mut self, _out: &mut Vec<Sample>) -> anyhow::Result<()> {
        Ok(())
    }

    /// The filter's state, saved with the stage's checkpoint. A filter that returns it (and
    /// takes it back in [`Filter::restore`]) carries on after a crash as if it had never
    /// stopped; one that does not starts afresh at the first sample after its checkpoint.
    fn save(&self) -> serde_json::Value {
        serde_json::Value::Null
    }

    /// Takes back what [`Filter::save`] returned, after a restart.
    fn restore(&mut self, _saved: serde_json::Value) -> anyhow::Result<()> {
        Ok(())
    }
}

/// What a restarted filter needs: its own state and where its streams stand. It asks its
/// writer to replay from `input_next` and numbers on from `output_next`, so what it sends
/// again carries the numbers it had and its readers drop it.
#[derive(Serialize, Deserialize)]
pub struct FilterState {
    input_next: u64,
    output_next: u64,
    /// The filter's own state, as the JSON text of its [`Filter::save`]: the checkpoint's
    /// binary form cannot hold a JSON value (which names its type as it goes).
    filter: String,
}

/// A [`Filter`] between the input `samples` and the output `samples`.
pub struct FilterStage<F: Filter> {
    filter: F,
    input: Input<Sample>,
    output: Output<Sample>,
    buffer: Vec<Sample>,
    state: FilterState,
}

impl<F: Filter> FilterStage<F> {
    /// Opens the ports around `filter`.
    pub fn open(
        ctx: &StageContext,
        filter: F,
        resumed: Option<FilterState>,
    ) -> anyhow::Result<Self> {
        let mut filter = filter;
        let input = ctx.input::<Sample>("samples")?;
        let mut output = ctx.output::<Sample>("samples")?;
        input.resume(ctx.node(), resumed.as_ref().map(|s| s.input_next))?;
        if let Some(saved) = resumed {
            output.resume_at(saved.output_next);
            filter.restore(serde_json::from_str(&saved.filter)?)?;
        }
        Ok(Self {
            filter,
            input,
            output,
            buffer: Vec::with_capacity(Qos::MAX_BATCH),
            state: FilterState {
                input_next: 0,
                output_next: 0,
                filter: String::new(),
            },
        })
    }
}

/// Runs `filter` as a stage until its input ends or the process is asked to stop: the body
/// of a custom stage's `main` (see [`super::stage::main`]).
pub fn run_filter<F: Filter>(
    ctx: &mut StageContext,
    filter: F,
) -> anyhow::Result<super::driver::Ending> {
    super::driver::drive(ctx, |ctx, resumed| FilterStage::open(ctx, filter, resumed))
}

impl<F: Filter> Stage for FilterStage<F> {
    type State = FilterState;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        vec![self.input.listener_handle()]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let mut failure = None;
        let (filter, output, buffer) = (&mut self.filter, &mut self.output, &mut self.buffer);
        self.input.drain(|batch, lost| {
            if failure.is_some() {
                return;
            }
            buffer.clear();
            let result = filter.process(batch, lost, buffer).and_then(|()| {
                Sample::flag_gap(buffer, lost > 0);
                Ok(output.send(buffer)?)
            });
            failure = result.err();
        })?;
        match failure {
            Some(e) => Err(e),
            None => Ok(Step::done_if(self.input.ended())),
        }
    }

    fn finish(&mut self, _: &StageContext) -> anyhow::Result<()> {
        self.buffer.clear();
        self.filter.finish(&mut self.buffer)?;
        Ok(self.output.send(&mut self.buffer)?)
    }

    fn state(&mut self) -> anyhow::Result<&FilterState> {
        self.state = FilterState {
            input_next: self.input.next_seq().unwrap_or(0),
            output_next: self.output.next_seq(),
            filter: self.filter.save().to_string(),
        };
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        stats(&[self.input.counters()], &[self.output.counters()], 0)
    }
}
