//! The estimator's side of `calflow mark`: reading the marks of every `calflow mark` process,
//! taking each once by its id, and answering each with what it became.
//!
//! Every `calflow mark` is its own writer and numbers its records from 0, so the marks edge
//! is read without the sequence check of the pipeline edges (which would take every mark
//! after the first for a repeat); a mark sent again with an id already taken (a retry after a
//! lost answer, or the same record delivered twice) changes nothing and is answered again.

use std::cell::RefCell;

use serde::{Deserialize, Serialize};

use crate::io::references::Reference;
use crate::runtime::port::{Flavour, Input, Output, PortCounters};
use crate::runtime::records::{MarkAck, ReferenceRecord};

/// The pseudo-stage under which marks and their answers travel.
pub const OPERATOR: &str = "_operator";
/// The port `calflow mark` writes marks to.
pub const MARKS_PORT: &str = "marks";
/// The port the estimator answers on (its public stream is what `calflow mark` reads).
pub const ACKS_PORT: &str = "acks";

/// What the estimator keeps of the marks, saved with its state so that a restart neither
/// takes a retried mark twice nor forgets which motion a reference went to.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TakenMarks {
    /// The id of each mark taken, with its reference number (from 1).
    ids: Vec<(u64, u64)>,
    /// Every motion seen, `(t0, t1)` in order.
    motions: Vec<(f64, f64)>,
}

impl TakenMarks {
    /// A motion the detector reported.
    pub fn motion(&mut self, t0: f64, t1: f64) {
        self.motions.push((t0, t1));
    }

    fn reference_of(&self, id: u64) -> Option<u64> {
        self.ids.iter().find(|(i, _)| *i == id).map(|(_, r)| *r)
    }

    fn answer(&self, id: u64, reference: u64, repeated: bool) -> MarkAck {
        let span = usize::try_from(reference)
            .ok()
            .and_then(|r| r.checked_sub(1))
            .and_then(|i| self.motions.get(i));
        MarkAck {
            id,
            reference,
            motions: self.motions.len() as u64,
            t0: span.map_or(f64::NAN, |s| s.0),
            t1: span.map_or(f64::NAN, |s| s.1),
            repeated: repeated as u32,
            ..MarkAck::default()
        }
    }
}

/// The marks input and the answers output of an estimator taking live marks. Methods take
/// `&self`, so that a wait loop can hold the listener meanwhile.
pub struct LiveMarks {
    input: Input<ReferenceRecord>,
    acks: RefCell<Output<MarkAck>>,
    /// Marks received and not answered yet: `(id, reference, repeated)`.
    unanswered: RefCell<Vec<(u64, u64, bool)>>,
}

impl LiveMarks {
    pub fn open(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        pipeline: &str,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            input: Input::open(node, &marks_service(pipeline), Flavour::Lossless)?,
            acks: RefCell::new(Output::open(node, pipeline, OPERATOR, ACKS_PORT)?),
            unanswered: RefCell::new(Vec::new()),
        })
    }

    pub fn listener_handle(&self) -> std::rc::Rc<crate::runtime::port::InputEvents> {
        self.input.listener_handle()
    }

    pub fn counters(&self) -> PortCounters {
        self.input.counters()
    }

    /// The new references among the marks received, in order; `used` references are taken
    /// already (the next one is number `used + 1`).
    pub fn receive(&self, taken: &mut TakenMarks, used: usize) -> anyhow::Result<Vec<Reference>> {
        let mut new = Vec::new();
        let mut records = Vec::new();
        self.input
            .drain_unsequenced(|batch| records.extend_from_slice(batch))?;
        for mark in records {
            let Some(reference) = mark.reference() else {
                tracing::warn!(kind = mark.kind, "a mark of unknown kind; ignored");
                continue;
            };
            if mark.id != 0 {
                if let Some(number) = taken.reference_of(mark.id) {
                    self.unanswered.borrow_mut().push((mark.id, number, true));
                    continue;
                }
            }
            new.push(reference);
            let number = (used + new.len()) as u64;
            if mark.id != 0 {
                taken.ids.push((mark.id, number));
            }
            self.unanswered.borrow_mut().push((mark.id, number, false));
        }
        Ok(new)
    }

    /// Answers the marks received since the last call, with the motions as they stand now.
    pub fn answer(&self, taken: &TakenMarks) -> anyhow::Result<()> {
        let mut unanswered = self.unanswered.borrow_mut();
        if unanswered.is_empty() {
            return Ok(());
        }
        let mut acks: Vec<MarkAck> = unanswered
            .drain(..)
            .map(|(id, reference, repeated)| taken.answer(id, reference, repeated))
            .collect();
        self.acks.borrow_mut().send(&mut acks)?;
        Ok(())
    }

    pub fn end(&self) {
        self.acks.borrow().end();
    }
}

/// The service `calflow mark` publishes to, and every `rls` stage of the pipeline reads.
pub fn marks_service(pipeline: &str) -> String {
    crate::runtime::port::lossless_name(pipeline, OPERATOR, MARKS_PORT)
}

/// The public stream of the estimator's answers, which `calflow mark` reads.
pub fn acks_service(pipeline: &str) -> String {
    crate::runtime::port::public_name(pipeline, OPERATOR, ACKS_PORT)
}
