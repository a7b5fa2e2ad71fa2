//! The smallest stage a user writes: a [`Filter`] from samples to samples. The runtime runs
//! it as a [`Stage`] (see `examples/lowpass` and docs/custom-stage.md).

use std::rc::Rc;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::checkpoint::MAX_UNSAVED;
use super::driver::{stats, Stage, Step};
use super::port::{Input, Output, OutputPort, Qos};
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
}

/// Where a filter's output stands: a restarted filter numbers on from there.
#[derive(Serialize, Deserialize)]
pub struct FilterState {
    next_seq: u64,
}

/// A [`Filter`] between the input `samples` and the output `samples`.
pub struct FilterStage<F: Filter> {
    filter: F,
    input: Input<Sample>,
    output: Output<Sample>,
    /// The first batch after a restart is flagged GAP: what the crashed process held is gone.
    restarted: bool,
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
        let input = ctx.input::<Sample>("samples")?;
        let mut output = ctx.output::<Sample>("samples")?;
        // A filter may emit more or fewer samples than it reads, so its output has numbering
        // of its own: a restarted filter numbers on past anything its predecessor may have
        // sent, so readers take nothing new for something they already had.
        let restarted = resumed.is_some();
        if let Some(saved) = &resumed {
            output.resume_at(saved.next_seq + MAX_UNSAVED);
        }
        Ok(Self {
            filter,
            input,
            output,
            restarted,
            buffer: Vec::with_capacity(Qos::MAX_BATCH),
            state: FilterState { next_seq: 0 },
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

    fn listeners(&self) -> Vec<Rc<Listener<ipc::Service>>> {
        vec![self.input.listener_handle()]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let mut failure = None;
        let (filter, output, buffer, restarted) = (
            &mut self.filter,
            &mut self.output,
            &mut self.buffer,
            &mut self.restarted,
        );
        self.input.drain(|batch, lost| {
            if failure.is_some() {
                return;
            }
            buffer.clear();
            let result = filter.process(batch, lost, buffer).and_then(|()| {
                Sample::flag_gap(buffer, lost > 0 || std::mem::take(restarted));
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
        self.state.next_seq = self.output.next_seq();
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        stats(&[self.input.counters()], &[self.output.counters()], 0)
    }
}
