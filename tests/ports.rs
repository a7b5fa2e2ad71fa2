//! Ports over real iceoryx2 shared memory in one process: what a reader knows at the end of a
//! stream whose writer was replaced by a successor.

mod common;

use std::time::Duration;

use calflow::runtime::port::{lossless_name, public_name, Flavour, Input, Output};
use calflow::runtime::records::Sample;
use common::*;
use iceoryx2::prelude::*;

fn node(name: &str) -> Node<ipc::Service> {
    NodeBuilder::new()
        .name(&NodeName::new(name).unwrap())
        .create::<ipc::Service>()
        .unwrap()
}

fn samples(n: usize) -> Vec<Sample> {
    (0..n)
        .map(|i| Sample::new(i as f64 * 0.01, [0.0, 0.0, 9.81]))
        .collect()
}

/// A pipeline edge `writer/samples` of a fresh pipeline tagged `tag`: its node, the pipeline's
/// name and the edge's reader (a writer opens later, as in a pipeline).
fn edge(tag: &str) -> (Node<ipc::Service>, String, Input<Sample>) {
    let pipeline = unique_name(tag);
    let node = node(&format!("calflow/{pipeline}/test"));
    let service = lossless_name(&pipeline, "writer", "samples");
    let input = Input::<Sample>::open(&node, &service, Flavour::Lossless).unwrap();
    (node, pipeline, input)
}

/// Drains `input` until its stream ends; the number of records received.
fn drain_to_end(input: &Input<Sample>) -> usize {
    let mut received = 0;
    let ended = eventually(Duration::from_secs(5), || {
        received += input.drain(|batch, _| assert!(!batch.is_empty())).unwrap();
        input.ended()
    });
    assert!(ended, "the stream never ended");
    received
}

/// A writer's successor resumed past records its reader never got (they went with the dead
/// writer): no later record shows the jump, so the end does.
#[test]
fn a_reader_that_missed_the_tail_counts_it_at_the_end() {
    let (node, pipeline, input) = edge("ports_tail");
    {
        let mut writer = Output::<Sample>::open(&node, &pipeline, "writer", "samples").unwrap();
        writer.send(&mut samples(10)).unwrap();
        assert!(eventually(Duration::from_secs(5), || {
            input.drain(|_, _| {}).unwrap();
            input.next_seq() == Some(10)
        }));
    }
    // The successor numbers on from its checkpoint, 15: records 10 to 14 never came.
    let mut successor = Output::<Sample>::open(&node, &pipeline, "writer", "samples").unwrap();
    successor.resume_at(15);
    successor.end();
    assert_eq!(drain_to_end(&input), 0);
    let counters = input.counters();
    assert_eq!((counters.gaps, counters.lost), (1, 5));
    assert_eq!(counters.records, 10, "the end record is no record");
}

/// A stream received whole ends without a loss, and its end record reaches no stage.
#[test]
fn a_stream_received_whole_ends_without_a_loss() {
    let (node, pipeline, input) = edge("ports_whole");
    let mut writer = Output::<Sample>::open(&node, &pipeline, "writer", "samples").unwrap();
    writer.send(&mut samples(10)).unwrap();
    writer.end();
    assert_eq!(drain_to_end(&input), 10);
    let counters = input.counters();
    assert_eq!((counters.records, counters.gaps, counters.lost), (10, 0, 0));
    // Told again (a writer reminds its readers while it lingers): still nothing lost.
    writer.remind_end();
    input.drain(|_, _| panic!("nothing more")).unwrap();
    assert_eq!(input.counters().lost, 0);
}

/// A reader restarted after its writer ended asks for a replay; the writer's reminder that the
/// stream ended, which comes before the replay, is not the end: the replay and then the end
/// follow, and the reader has the stream whole.
#[test]
fn an_end_seen_while_a_replay_is_awaited_is_not_the_end() {
    let (node, pipeline, first) = edge("ports_replay_end");
    first.resume(&node, None).unwrap();
    let mut writer = Output::<Sample>::open(&node, &pipeline, "writer", "samples").unwrap();
    writer.send(&mut samples(10)).unwrap();
    // The first reader received all ten, but had checkpointed only five when it crashed.
    let mut taken = 0;
    assert!(eventually(Duration::from_secs(5), || {
        taken += first.drain(|_, _| {}).unwrap();
        taken == 10
    }));
    drop(first);
    writer.end();

    let service = lossless_name(&pipeline, "writer", "samples");
    let successor = Input::<Sample>::open(&node, &service, Flavour::Lossless).unwrap();
    successor.resume(&node, Some(5)).unwrap();
    // The lingering writer reminds its readers that the stream ended, before it looks at
    // replay requests.
    writer.remind_end();
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(successor.drain(|_, _| {}).unwrap(), 0);
    assert!(!successor.ended(), "ended before its replay came");
    assert!(successor.replaying());

    writer.serve_replays().unwrap();
    assert_eq!(drain_to_end(&successor), 5, "records 5 to 9, sent again");
    let counters = successor.counters();
    assert_eq!((counters.gaps, counters.lost), (0, 0));
}

/// A history handed to a reader that joins late comes with a notification, as every record
/// does: a stage driver that marks inputs without notifications quiet would otherwise leave
/// it unread until its next tick (a restarted `correct` passing samples on uncorrected).
#[test]
fn a_history_handed_to_a_new_reader_is_announced() {
    use calflow::runtime::records::CalibrationRecord;
    let pipeline = unique_name("ports_history");
    let node = node(&format!("calflow/{pipeline}/test"));
    let mut writer =
        Output::<CalibrationRecord>::open(&node, &pipeline, "rls", "calibration").unwrap();
    writer.send(&mut [CalibrationRecord::default()]).unwrap();
    let service = lossless_name(&pipeline, "rls", "calibration");
    let input = Input::<CalibrationRecord>::open(&node, &service, Flavour::Lossless).unwrap();
    writer.update_connections();
    let mut notifications = 0;
    input.listener().try_wait(|_| notifications += 1).unwrap();
    assert!(notifications > 0, "the history came unannounced");
    let mut received = 0;
    input.drain(|batch, _| received += batch.len()).unwrap();
    assert_eq!(received, 1, "the history holds the record sent before");
}

/// An input its driver marked quiet still takes what a writer that has finished left in its
/// buffer: no notification will come for it any more.
#[test]
fn a_quiet_input_whose_writer_finished_takes_what_it_left() {
    let (node, pipeline, input) = edge("ports_quiet");
    let mut writer = Output::<Sample>::open(&node, &pipeline, "writer", "samples").unwrap();
    writer.send(&mut samples(5)).unwrap();
    input.listener_handle().set_quiet(true);
    input.writer_finished();
    let received = input.drain(|_, _| {}).unwrap();
    assert_eq!(received, 5, "records left behind");
    assert!(input.ended());
}

/// A stream only taps read is written straight into the taps' loan, and still kept: a
/// pipeline reader that comes (or comes back) and asks for a replay gets all of it.
#[test]
fn what_only_taps_read_is_kept_for_a_replay() {
    let (node, pipeline, tap) = {
        let pipeline = unique_name("ports_tapped");
        let node = node(&format!("calflow/{pipeline}/test"));
        let service = public_name(&pipeline, "writer", "samples");
        let tap = Input::<Sample>::open(&node, &service, Flavour::Public).unwrap();
        (node, pipeline, tap)
    };
    let mut writer = Output::<Sample>::open(&node, &pipeline, "writer", "samples").unwrap();
    writer.send(&mut samples(10)).unwrap();
    let mut tapped = 0;
    assert!(eventually(Duration::from_secs(5), || {
        tapped += tap.drain(|_, _| {}).unwrap();
        tapped == 10
    }));
    let service = lossless_name(&pipeline, "writer", "samples");
    let reader = Input::<Sample>::open(&node, &service, Flavour::Lossless).unwrap();
    reader.resume(&node, Some(0)).unwrap();
    let mut replayed = 0;
    assert!(
        eventually(Duration::from_secs(5), || {
            writer.serve_replays().unwrap();
            replayed += reader.drain(|_, _| {}).unwrap();
            !reader.replaying()
        }),
        "the replay never came"
    );
    assert_eq!(replayed, 10, "every record the taps had, sent again");
    let counters = reader.counters();
    assert_eq!((counters.gaps, counters.lost), (0, 0));
}

/// A writer that no stage of its pipeline reads (`Output::open_keeping` with `keep` false,
/// as a stage with no readers in its spec opens its outputs) keeps nothing for a replay: its
/// taps get every record, a reader that asks for a replay gets none, and it does not linger
/// for one. A keeping writer, beside it, does both.
#[test]
fn a_writer_no_stage_reads_keeps_nothing_for_a_replay() {
    for keep in [false, true] {
        let pipeline = unique_name(if keep {
            "ports_keeping"
        } else {
            "ports_unread"
        });
        let node = node(&format!("calflow/{pipeline}/test"));
        let tap = Input::<Sample>::open(
            &node,
            &public_name(&pipeline, "writer", "samples"),
            Flavour::Public,
        )
        .unwrap();
        let mut writer =
            Output::<Sample>::open_keeping(&node, &pipeline, "writer", "samples", keep).unwrap();
        writer.send(&mut samples(10)).unwrap();
        let mut tapped = 0;
        assert!(eventually(Duration::from_secs(5), || {
            tapped += tap.drain(|_, _| {}).unwrap();
            tapped == 10
        }));
        assert_eq!(writer.linger_grace() > Duration::ZERO, keep);
        let service = lossless_name(&pipeline, "writer", "samples");
        let reader = Input::<Sample>::open(&node, &service, Flavour::Lossless).unwrap();
        reader.resume(&node, Some(0)).unwrap();
        let mut replayed = 0;
        eventually(Duration::from_secs(1), || {
            writer.serve_replays().unwrap();
            replayed += reader.drain(|_, _| {}).unwrap();
            replayed == 10
        });
        assert_eq!(replayed, if keep { 10 } else { 0 }, "keep = {keep}");
    }
}
