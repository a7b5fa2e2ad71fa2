//! `kind = "allan"`: the Allan deviation of a live static recording (docs/noise.md). Folds
//! every sample into the streaming estimator; every `every` seconds of recording and at the
//! end (its input's, or Ctrl-C) it rewrites the ALLAN.json atomically, publishes the deviation
//! and the figures on its `noise` stream and logs them with how much longer to record for the
//! random walk.
//!
//! Its state is the estimator's ring of running sums (tens of megabytes at 1 kHz), too big to
//! checkpoint twice a second, so a restarted stage starts the deviation over, as it does after
//! a gap in the stream: the deviation is that of an unbroken recording or nothing.

use std::path::PathBuf;
use std::rc::Rc;

use super::{KeyDefault, KeyError, Keys, KindSpec, PortSpec, ValueType};
use crate::io::allan_file::AllanFile;
use crate::noise::Recording;
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::{drive, stats, Ending, Fatal, Stage, Step};
use crate::runtime::port::{Input, InputEvents, Output, OutputPort};
use crate::runtime::records::{NoiseRecord, Record, Sample, CURVE_POINTS};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

pub const SPEC: KindSpec = KindSpec {
    kind: "allan",
    summary: "Allan deviation and noise figures of a static recording, written as it grows",
    latency_ms: 10.0,
    inputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: true,
        help: "the sensor at rest",
    }],
    outputs: &[PortSpec {
        name: "noise",
        record: NoiseRecord::TYPE_NAME,
        required: false,
        help: "the Allan deviation and the noise figures so far, after every rewrite of `output`",
    }],
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[PathKey::new("output", Access::Replace)],
    run: Some(run),
};

stage_keys! {
    struct Config {
        output: String = KeyDefault::Required(ValueType::String),
            "the ALLAN.json kept current (rewritten atomically)";
        every: f64 = KeyDefault::Float(60.0),
            "seconds of recording between rewrites of `output` and progress lines in the log";
        max_tau: f64 = KeyDefault::Float(1000.0),
            "longest averaging time, s; memory is 48 bytes per sample in it";
    }
}

impl Keys for Config {
    fn check(&self) -> Result<(), KeyError> {
        super::positive("every", self.every, 86_400.0)?;
        super::positive("max_tau", self.max_tau, 86_400.0)
    }

    fn check_files(&self) -> Result<(), KeyError> {
        super::writable("output", &self.output)
    }
}

struct Allan {
    config: Config,
    input: Input<Sample>,
    noise: Output<NoiseRecord>,
    recording: Recording,
    /// Recording time at which `output` is next rewritten, s.
    next_write: f64,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Allan::open)
}

impl Allan {
    fn open(ctx: &StageContext, _: Option<()>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let input = ctx.input::<Sample>("samples")?;
        input.resume(ctx.node(), None)?;
        // A restart starts the deviation over (see above), and so numbers its figures anew.
        let noise = ctx.output::<NoiseRecord>("noise")?;
        Ok(Self {
            noise,
            recording: Recording::new(config.max_tau),
            next_write: config.every,
            config,
            input,
        })
    }

    fn start_over(&mut self, why: &str) {
        tracing::error!("{why}: the Allan deviation starts over from here");
        self.recording = Recording::new(self.config.max_tau);
        self.next_write = self.config.every;
    }

    fn write(&mut self) -> anyhow::Result<()> {
        let allan = AllanFile::of(&self.recording);
        let path = PathBuf::from(&self.config.output);
        // a disk that refuses the file will refuse it again after a restart
        allan.save(&path).map_err(|e| Fatal(e.into()))?;
        self.noise.send(&mut [record(&allan)])?;
        for line in allan.summary() {
            tracing::info!("{line}");
        }
        tracing::info!(
            seconds = allan.duration.round(),
            "{}",
            allan.walk_progress()
        );
        Ok(())
    }
}

impl Stage for Allan {
    type State = ();

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        vec![self.input.listener_handle()]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let mut batches: Vec<(Vec<Sample>, u64)> = Vec::new();
        self.input
            .drain(|batch, lost| batches.push((batch.to_vec(), lost)))?;
        for (batch, lost) in batches {
            if lost > 0 {
                self.start_over(&format!("{lost} samples lost before seq {}", batch[0].seq));
            }
            for sample in &batch {
                if let Err(e) = self.recording.push(sample.t, sample.a()) {
                    self.start_over(&format!("seq {}: {e}", sample.seq));
                    // the first sample of a recording has no interval to refuse
                    self.recording.push(sample.t, sample.a())?;
                }
            }
            if self.recording.duration() >= self.next_write {
                self.write()?;
                self.next_write += self.config.every;
            }
        }
        Ok(Step::done_if(self.input.ended()))
    }

    fn finish(&mut self, _: &StageContext) -> anyhow::Result<()> {
        if self.recording.samples() > 0 {
            self.write()?;
        }
        Ok(())
    }

    /// Ctrl-C is how a live recording ends (a sensor's stream never does): the deviation of
    /// everything received is the result, unless the run failed.
    fn interrupted(&mut self, ctx: &StageContext) -> anyhow::Result<()> {
        if crate::runtime::checkpoint::run_failed() {
            return Ok(());
        }
        self.finish(ctx)
    }

    fn state(&mut self) -> anyhow::Result<&()> {
        Ok(&())
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.noise]
    }

    fn stats(&self) -> StageStats {
        stats(&[self.input.counters()], &[], 0)
    }
}

/// The figures of `allan` as a record.
fn record(allan: &AllanFile) -> NoiseRecord {
    let mut r = NoiseRecord {
        t: allan.duration,
        samples: allan.curve.samples,
        rate: allan.rate,
        walk_needed: allan.duration_for_walk.unwrap_or(f64::NAN),
        ..NoiseRecord::default()
    };
    let points = &allan.curve.points[..allan.curve.points.len().min(CURVE_POINTS)];
    r.points = points.len() as u32;
    for (i, point) in points.iter().enumerate() {
        (r.tau[i], r.adev[i], r.error[i]) = (point.tau, point.adev, point.error);
    }
    for (i, (_, axis)) in allan.axes.iter().enumerate() {
        if let Some(n) = axis.noise_density {
            (r.n[i], r.std_n[i]) = (n.value, n.std);
        }
        if let Some(b) = axis.bias_instability {
            (r.b[i], r.tau_b[i]) = (b.value, b.tau);
        }
        if let Some(k) = axis.random_walk {
            (r.k[i], r.std_k[i]) = (k.value, k.std);
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::harness::Harness;
    use crate::sim::{rest, RestConfig, SensorConfig};

    fn samples(duration: f64) -> Vec<Sample> {
        let scenario = rest(&RestConfig {
            seed: 4,
            duration,
            sensor: SensorConfig {
                noise_std: 0.0,
                noise_density: 1e-3,
                bias_walk: 1e-3,
                ..SensorConfig::default()
            },
            ..RestConfig::default()
        })
        .unwrap();
        scenario
            .readings
            .iter()
            .map(|r| Sample::new(r.t, [r.a.x, r.a.y, r.a.z]))
            .collect()
    }

    /// The stage writes what `calflow allan` computes from the same samples, and the file
    /// grows as the recording does.
    #[test]
    fn writes_the_deviation_as_it_grows_and_at_the_end() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("allan.json");
        let keys = format!("output = {:?}\nevery = 30.0", path.display().to_string());
        let mut stage = Harness::new("allan", &keys)
            .output::<NoiseRecord>("noise")
            .start()
            .unwrap();
        let all = samples(100.0);
        stage.send("samples", &all[..4000]).unwrap();
        let written = |path: &std::path::Path| {
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
            loop {
                if let Ok(file) = AllanFile::load(path) {
                    return file;
                }
                assert!(std::time::Instant::now() < deadline, "never written");
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        };
        let early = written(&path);
        assert!((30.0..40.0).contains(&early.duration), "{}", early.duration);
        stage.send("samples", &all[4000..]).unwrap();
        stage.end_input::<Sample>("samples").unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let last = AllanFile::load(&path).unwrap();
        assert_eq!(last.curve.samples, all.len() as u64);
        let mut offline = Recording::new(1000.0);
        for s in &all {
            offline.push(s.t, s.a()).unwrap();
        }
        assert_eq!(last, AllanFile::of(&offline));
        // The stream carries what the file holds, each time it is written.
        let sent = stage.received::<NoiseRecord>("noise");
        assert!(sent.len() >= 2, "{sent:?}");
        assert!((30.0..40.0).contains(&sent[0].t), "{:?}", sent[0]);
        let final_figures = sent.last().unwrap();
        // (by their text: a figure not seen yet is NaN on both sides)
        let expected = NoiseRecord {
            seq: final_figures.seq,
            ..record(&last)
        };
        assert_eq!(format!("{final_figures:?}"), format!("{expected:?}"));
        assert_eq!(final_figures.samples, all.len() as u64);
        let z = last.axes.z.noise_density.unwrap();
        assert_eq!(
            (final_figures.n[2], final_figures.std_n[2]),
            (z.value, z.std)
        );
        let points = &last.curve.points;
        assert_eq!(final_figures.points as usize, points.len());
        let point = points.len() - 1;
        assert_eq!(final_figures.tau[point], points[point].tau);
        assert_eq!(final_figures.adev[point], points[point].adev);
    }

    /// A gap (a sample missing from the stream) starts the deviation over: the file then
    /// holds the unbroken stretch after it.
    #[test]
    fn a_gap_starts_over() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("allan.json");
        let keys = format!("output = {:?}", path.display().to_string());
        let mut stage = Harness::new("allan", &keys).start().unwrap();
        let mut all = samples(20.0);
        all.remove(500);
        stage.send("samples", &all).unwrap();
        stage.end_input::<Sample>("samples").unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let file = AllanFile::load(&path).unwrap();
        assert_eq!(file.curve.samples, all.len() as u64 - 500);
    }

    #[test]
    fn bad_keys_are_refused() {
        let table: toml::Table =
            toml::from_str("output = \"a.json\"\nevery = 0\nmax_tau = 10").unwrap();
        let err = super::super::check::<Config>(&table, super::super::Checks::Values).unwrap_err();
        assert_eq!(
            err.to_string(),
            "`every` must be above 0 and at most 86400, not 0"
        );
    }
}
