//! `calflow mark slide --axis x --distance 0.2503 | pose --up +z | ignore`: the operator's
//! reference for a motion, sent live to the estimator. References are matched to motions in
//! order, so a mark may come before or after its motion.

use std::time::{Duration, Instant};

use crate::io::references::{parse_axis, Reference};
use crate::runtime::port::{Flavour, Input, Output};
use crate::runtime::records::{CalibrationRecord, Record, ReferenceRecord};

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
    let streams = super::discover::streams()?;
    let node = super::discover::tool_node("mark")?;
    let pipeline = super::discover::choose_pipeline(&node, args.pipeline.as_deref(), &streams)?;
    let mut marks: Output<ReferenceRecord> = Output::open(&node, &pipeline, "_operator", "marks")?;
    if marks.readers() == 0 {
        anyhow::bail!(
            "no estimator in pipeline `{pipeline}` takes live marks (its rls stage reads references from a file, or none)"
        );
    }
    // The estimator's calibration stream counts the references it has; the mark is in when
    // that count grows. Until then this process (and so its sample) must stay alive.
    let estimates = streams
        .iter()
        .find(|s| s.pipeline == pipeline && s.type_name == CalibrationRecord::TYPE_NAME)
        .ok_or_else(|| anyhow::anyhow!("pipeline `{pipeline}` has no estimator stream"))?;
    let estimates =
        Input::<CalibrationRecord>::open_existing(&node, &estimates.service, Flavour::Public)?;
    let count = |timeout: Duration| -> Option<u64> {
        crate::runtime::status::wait_for_latest(std::slice::from_ref(&Some(&estimates)), timeout)[0]
            .map(|c| c.references)
    };
    let before = count(ACK_TIMEOUT / 4).unwrap_or(0);
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0);
    marks.send(&mut [ReferenceRecord::from_reference(&reference, now)])?;
    let deadline = Instant::now() + ACK_TIMEOUT;
    while Instant::now() < deadline {
        if let Some(n) = count(deadline.saturating_duration_since(Instant::now())) {
            if n > before {
                eprintln!("reference {n} taken by pipeline `{pipeline}`: {reference:?}");
                return Ok(());
            }
        }
    }
    anyhow::bail!("pipeline `{pipeline}` did not confirm the mark within {ACK_TIMEOUT:?}")
}

/// How long to wait for the estimator to count a mark.
const ACK_TIMEOUT: Duration = Duration::from_secs(5);
