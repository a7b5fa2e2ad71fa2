//! `calflow mark slide --axis x --distance 0.2503 | pose --up +z | ignore`: the operator's
//! reference for a motion, sent live to the estimator. References are matched to motions in
//! order, so a mark may come before or after its motion.

use std::time::{Duration, Instant};

use crate::io::references::{self, parse_axis, Reference};
use crate::runtime::port::{Flavour, Input, Output};
use crate::runtime::records::{MarkAck, ReferenceRecord};
use crate::stages::live_marks::{acks_service, MARKS_PORT, OPERATOR};

#[derive(clap::Subcommand, Debug)]
pub enum MarkKind {
    /// The motion was a slide along the rail.
    Slide {
        /// Rail direction in the fixture frame: x y z -x -y -z.
        #[arg(long, allow_hyphen_values = true)]
        axis: String,
        /// Measured displacement along it, metres (signed).
        #[arg(long, allow_hyphen_values = true)]
        distance: f64,
    },
    /// The motion was a turn: the rest after it has this face up.
    Pose {
        #[arg(long, allow_hyphen_values = true)]
        up: String,
    },
    /// The motion was neither (an accident): it gives no equation.
    Ignore,
}

#[derive(clap::Args, Debug)]
pub struct MarkArgs {
    #[command(subcommand)]
    pub kind: MarkKind,
    /// The pipeline, when several are running.
    #[arg(long, global = true)]
    pub pipeline: Option<String>,
    /// The mark's id (16 hex digits), to retry a mark that was not confirmed: the estimator
    /// takes a mark once by its id. Default: a new id.
    #[arg(long, global = true)]
    pub id: Option<String>,
}

pub fn reference(kind: &MarkKind) -> anyhow::Result<Reference> {
    let axis =
        |text: &str, option: &str| parse_axis(text).map_err(|m| anyhow::anyhow!("{option}: {m}"));
    Ok(match kind {
        MarkKind::Slide {
            axis: text,
            distance,
        } => {
            if !distance.is_finite() {
                anyhow::bail!("--distance must be a finite number of metres");
            }
            Reference::Slide {
                direction: axis(text, "--axis")?,
                distance: *distance,
            }
        }
        MarkKind::Pose { up } => Reference::Pose {
            up: axis(up, "--up")?,
        },
        MarkKind::Ignore => Reference::Ignore,
    })
}

pub fn run(args: &MarkArgs) -> anyhow::Result<()> {
    let reference = reference(&args.kind)?;
    let id = match &args.id {
        Some(text) => parse_id(text)?,
        None => new_id(),
    };
    let streams = super::discover::streams()?;
    let node = super::discover::tool_node("mark")?;
    let pipeline = super::discover::choose_pipeline(&node, args.pipeline.as_deref(), &streams)?;
    let mut marks: Output<ReferenceRecord> = Output::open(&node, &pipeline, OPERATOR, MARKS_PORT)?;
    if marks.readers() == 0 {
        anyhow::bail!(
            "no estimator in pipeline `{pipeline}` takes live marks (its rls stage reads references from a file, or none)"
        );
    }
    let answers = Input::<MarkAck>::open_existing(&node, &acks_service(&pipeline), Flavour::Public)
        .map_err(|_| {
            anyhow::anyhow!("the estimator of pipeline `{pipeline}` does not answer marks")
        })?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0);
    let record = ReferenceRecord::from_reference(&reference, now, id);
    // Sent again until answered: the estimator takes a mark once by its id, so a copy that
    // arrives twice changes nothing.
    let deadline = Instant::now() + ACK_TIMEOUT;
    let mut next_send = Instant::now();
    loop {
        if Instant::now() >= next_send {
            marks.send(&mut [record])?;
            next_send += RESEND_EVERY;
        }
        let mut answer = None;
        answers
            .drain(|batch, _| {
                answer = answer.or(batch.iter().rev().find(|a| a.id == id).copied());
            })
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Some(answer) = answer {
            println!("{}", confirmation(&reference, &answer));
            return Ok(());
        }
        let now = Instant::now();
        if now >= deadline {
            break;
        }
        let _ = answers.listener().timed_wait(
            |_| {},
            next_send.min(deadline).saturating_duration_since(now),
        );
    }
    anyhow::bail!(
        "pipeline `{pipeline}` did not confirm the mark within {}s; retry with the same id, so that it cannot be taken twice: {} --id {id:016x}",
        ACK_TIMEOUT.as_secs(),
        references::mark_command(&reference)
    )
}

/// What the estimator did with the mark, in words.
pub fn confirmation(reference: &Reference, answer: &MarkAck) -> String {
    let n = answer.reference;
    let what = references::describe(reference);
    let head = if answer.repeated != 0 {
        format!("reference {n} ({what}) was taken already; nothing changed:")
    } else {
        format!("reference {n} ({what})")
    };
    if answer.t0.is_finite() && answer.t1.is_finite() {
        let later = answer.motions.saturating_sub(n);
        let tail = match later {
            0 => String::new(),
            1 => "; 1 later motion has no reference yet".into(),
            k => format!("; {k} later motions have no reference yet"),
        };
        format!(
            "{head} → motion {n} ({:.1}–{:.1} s){tail}",
            answer.t0, answer.t1
        )
    } else {
        let seen = answer.motions;
        let ahead = n.saturating_sub(seen);
        if ahead <= 1 {
            format!("{head} → the next motion, motion {n} (the detector has seen {seen})")
        } else {
            format!("{head} → motion {n}, {ahead} motions from now (the detector has seen {seen})")
        }
    }
}

/// A mark id given with `--id`: the 16 hex digits a timed-out mark prints.
fn parse_id(text: &str) -> anyhow::Result<u64> {
    match u64::from_str_radix(text.trim(), 16) {
        Ok(id) if id != 0 => Ok(id),
        _ => anyhow::bail!(
            "--id `{}`: expected the 16 hex digits of a mark id",
            text.escape_debug()
        ),
    }
}

/// An id no other mark has: the time in nanoseconds and the process id, mixed.
fn new_id() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    // splitmix64 of both, so that ids do not share their high digits.
    let mut z = nanos ^ (u64::from(std::process::id())).rotate_left(40);
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)).max(1)
}

/// How long to wait for the estimator to answer a mark.
const ACK_TIMEOUT: Duration = Duration::from_secs(5);
/// How often the mark is sent again meanwhile.
const RESEND_EVERY: Duration = Duration::from_secs(1);
