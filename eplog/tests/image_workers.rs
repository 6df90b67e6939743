//! The writer's image workers change when viewer images are made, never what
//! is written: files written with workers hold the same messages, in the
//! same order, with the same sequence numbers, cut into the same files, as
//! files written with the images made inline; and what shutdown, flushing
//! and abandoning write is whole (every image beside its capture frame).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use prost::Message;
use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};
use segdoom_eplog::Error;
use segdoom_eplog::read::LogFile;
use segdoom_eplog::write::{Images, LogWriter, WriterOptions};
use segdoom_proto::v1::{CaptureFrame, PolicyWeights};

const H: u32 = 24;
const W: u32 = 32;

/// A capture frame of `step` with pseudo-random pixels and mask (so images
/// and PNGs differ from frame to frame).
fn capture(step: u32, seed: u32) -> CaptureFrame {
    let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(step);
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        x
    };
    let pixels = (H * W) as usize;
    // Runs of colour, as in a game frame, so the codecs have something to do.
    let rgb: Vec<u8> = (0..pixels).flat_map(|i| [(i / 7) as u8, (next() % 4) as u8 * 60, (step * 3) as u8]).collect();
    let mask: Vec<u8> =
        (0..pixels).map(|i| if (next() % 5) == 0 { (next() % 13) as u8 } else { (i / 97) as u8 % 13 }).collect();
    CaptureFrame {
        step,
        env_index: seed % 3,
        episode_end: step % 20 == 19,
        policy_version: u64::from(step / 10),
        rgb: Some(encode_image(ImageCodec::Lz4Planar, &rgb, H, W, 3).unwrap()),
        ss: Some(encode_mask(MaskCodec::DEFAULT, &mask, MaskShape::new(H, W), 13).unwrap()),
        ..CaptureFrame::default()
    }
}

/// What a recorder sees: captures of two actors interleaved, frames that
/// do not decode, weights, stats and a key that carries nothing.
fn messages() -> Vec<(String, u64, Vec<u8>)> {
    let mut out = Vec::new();
    let mut t = 1_000u64;
    for step in 0..90u32 {
        for (actor, seed) in [("a", 1u32), ("b", 2)] {
            let mut frame = capture(step, seed);
            match (actor, step) {
                // An RGB frame cut short: written, without its RGB image.
                ("a", 10) => frame.rgb.as_mut().unwrap().data.truncate(5),
                // A mask that does not decode: written, without its mask image.
                ("b", 12) => frame.ss.as_mut().unwrap().data.truncate(3),
                // A shape above the codec's limit: no images, no panic.
                ("a", 14) => frame.rgb.as_mut().unwrap().height = u32::MAX,
                _ => {}
            }
            out.push((format!("segdoom/r/capture/{actor}"), t, frame.encode_to_vec()));
            t += 7;
        }
        if step == 30 {
            // Not a capture frame at all: written as it is, without images.
            out.push(("segdoom/r/capture/a".into(), t, vec![0xff, 0xff, 0xff, 0x01]));
            t += 1;
        }
        if step % 25 == 0 {
            let w = PolicyWeights {
                version: 100 + u64::from(step),
                safetensors: vec![9u8; 3000].into(),
                ..Default::default()
            };
            out.push(("segdoom/r/weights".into(), t, w.encode_to_vec()));
            out.push(("segdoom/r/stats/actor-a".into(), t, vec![]));
            t += 1;
        }
        if step == 40 {
            out.push(("segdoom/r/nothing".into(), t, vec![1, 2, 3]));
        }
    }
    out
}

fn options(image_workers: usize, rotate_bytes: Option<u64>, rotate_episodes: Option<u64>) -> WriterOptions {
    WriterOptions {
        // Small chunks and files: many flushes and rotations mid-stream.
        chunk_bytes: 20 << 10,
        rotate_bytes,
        rotate_episodes,
        images: Images::All,
        image_every: 2,
        image_workers,
        ..WriterOptions::default()
    }
}

/// Writes `messages()` into `dir`; returns the files and how many writes
/// were refused (unknown keys).
fn write_all(dir: &Path, options: WriterOptions, owned: bool) -> (Vec<PathBuf>, u64) {
    let mut w = LogWriter::create(dir, "t", options).unwrap();
    let mut unknown = 0;
    for (key, t, data) in messages() {
        let r = if owned { w.write_vec(&key, t, data) } else { w.write(&key, t, &data) };
        match r {
            Ok(()) => {}
            Err(Error::UnknownKey(_)) => unknown += 1,
            Err(e) => panic!("{e}"),
        }
    }
    let stats = w.finish().unwrap();
    (stats.files, unknown)
}

/// Every message of a finished file: channel topic, schema, sequence, log
/// time, bytes, in file order.
fn records(path: &Path) -> Vec<(String, String, u32, u64, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            (m.channel.topic.clone(), schema, m.sequence, m.log_time, m.data.into_owned())
        })
        .collect()
}

fn assert_same_files(inline: &[PathBuf], pooled: &[PathBuf]) {
    assert_eq!(inline.len(), pooled.len(), "as many files");
    for (a, b) in inline.iter().zip(pooled) {
        let (ra, rb) = (records(a), records(b));
        assert!(!ra.is_empty());
        assert_eq!(ra.len(), rb.len(), "{} vs {}", a.display(), b.display());
        for (i, (x, y)) in ra.iter().zip(&rb).enumerate() {
            assert!(x == y, "message {i} of {} differs: {:?} vs {:?}", a.display(), (&x.0, x.2, x.3), (&y.0, y.2, y.3));
        }
        let (la, lb) = (LogFile::open(a).unwrap(), LogFile::open(b).unwrap());
        assert!(la.truncated.is_none() && lb.truncated.is_none());
        assert_eq!(la.metadata, lb.metadata);
    }
}

#[test]
fn files_written_with_image_workers_hold_the_same_messages_as_inline() {
    for (rotate_bytes, rotate_episodes) in [(Some(120 << 10), None), (None, Some(3)), (None, None)] {
        let inline_dir = tempfile::tempdir().unwrap();
        let (inline, unknown) = write_all(inline_dir.path(), options(0, rotate_bytes, rotate_episodes), false);
        assert_eq!(unknown, 1);
        if rotate_bytes.is_some() || rotate_episodes.is_some() {
            assert!(inline.len() > 2, "the test rotates files: {}", inline.len());
        }
        for (workers, owned) in [(1, false), (2, true), (3, false)] {
            let dir = tempfile::tempdir().unwrap();
            let (pooled, unknown) = write_all(dir.path(), options(workers, rotate_bytes, rotate_episodes), owned);
            assert_eq!(unknown, 1, "unknown keys are refused at once");
            assert_same_files(&inline, &pooled);
        }
    }
    // The bad frames really were bad: images are missing exactly there.
    let dir = tempfile::tempdir().unwrap();
    let (files, _) = write_all(dir.path(), options(2, None, None), false);
    let log = LogFile::open(&files[0]).unwrap();
    let frames = log.of_type("segdoom.v1.CaptureFrame").count();
    let with_images = |topic: &str| log.messages.iter().filter(|m| m.topic == topic).count();
    assert_eq!(frames, 181);
    // 45 even steps per actor; a's RGB of step 10 and 14 and b's mask of 12 fail.
    assert_eq!(with_images("segdoom/r/capture/a/rgb"), 43);
    assert_eq!(with_images("segdoom/r/capture/a/ss"), 45);
    assert_eq!(with_images("segdoom/r/capture/b/rgb"), 45);
    assert_eq!(with_images("segdoom/r/capture/b/ss"), 44);
    assert_eq!(log.metadata.get("policy_versions").map(String::as_str), Some("0,1,2,3,4,5,6,7,8,100,125,150,175"));
}

/// Each capture frame followed, in the same file, by the images of its step.
fn assert_whole(log: &LogFile) {
    let mut expect: Vec<(String, u64)> = Vec::new();
    for m in &log.messages {
        match m.message_type.as_str() {
            "segdoom.v1.CaptureFrame" => {
                assert!(expect.is_empty(), "images missing before {} at {}: {expect:?}", m.topic, m.log_time);
                if let Ok(f) = m.decode::<CaptureFrame>()
                    && f.step % 2 == 0
                {
                    // The frames made bad above have no image of their own.
                    if f.rgb.as_ref().is_some_and(|r| r.data.len() > 5 && r.height == H) {
                        expect.push((format!("{}/rgb", m.topic), m.log_time));
                    }
                    if f.ss.as_ref().is_some_and(|s| s.data.len() > 3) {
                        expect.push((format!("{}/ss", m.topic), m.log_time));
                    }
                }
            }
            "foxglove.RawImage" | "foxglove.CompressedImage" => {
                assert_eq!(expect.first(), Some(&(m.topic.clone(), m.log_time)), "an image out of place");
                expect.remove(0);
            }
            _ => assert!(expect.is_empty(), "images missing before {}", m.topic),
        }
    }
}

#[test]
fn flush_abandon_finish_and_drop_write_every_image_of_what_came_before() {
    let all = messages();
    let known: Vec<_> = all.iter().filter(|(k, _, _)| !k.ends_with("nothing")).collect();

    // flush writes what is pending: after it the file holds every message so far.
    let dir = tempfile::tempdir().unwrap();
    let mut w = LogWriter::create(dir.path(), "t", options(2, None, None)).unwrap();
    for (key, t, data) in &known[..50] {
        w.write(key, *t, data).unwrap();
    }
    w.flush().unwrap();
    assert_eq!(w.pending(), 0);
    assert_eq!(w.stats().messages, 50);
    for (key, t, data) in &known[50..80] {
        w.write(key, *t, data).unwrap();
    }
    // Abandoned: the file reads to its last complete chunk, at least what
    // was flushed, and never a capture frame without its images.
    let path = w.abandon().unwrap();
    assert_eq!(w.pending(), 0, "abandon drops what was pending");
    let log = LogFile::open(&path).unwrap();
    assert!(log.truncated.is_some());
    let frames = log.messages.iter().filter(|m| !m.message_type.starts_with("foxglove")).count();
    assert!((50..80).contains(&frames), "{frames}");
    assert_whole(&log);

    // The writer goes on into a new file; finish writes all that is pending.
    for (key, t, data) in &known[80..] {
        w.write(key, *t, data).unwrap();
    }
    let stats = w.finish().unwrap();
    assert_eq!(stats.files.len(), 2);
    let log = LogFile::open(&stats.files[1]).unwrap();
    assert!(log.truncated.is_none());
    assert_eq!(log.messages.iter().filter(|m| !m.message_type.starts_with("foxglove")).count(), known.len() - 80);
    assert_whole(&log);

    // Rotation by size and by episodes keeps each frame's images in its file.
    for opts in [options(2, Some(50 << 10), None), options(2, None, Some(1))] {
        let dir = tempfile::tempdir().unwrap();
        let (files, _) = write_all(dir.path(), opts, true);
        assert!(files.len() > 3);
        for f in &files {
            assert_whole(&LogFile::open(f).unwrap());
        }
    }

    // Dropped without finish: every message taken still goes in.
    let dir = tempfile::tempdir().unwrap();
    {
        let mut w = LogWriter::create(dir.path(), "t", options(2, None, None)).unwrap();
        for (key, t, data) in &known {
            w.write(key, *t, data).unwrap();
        }
    }
    let file = std::fs::read_dir(dir.path()).unwrap().next().unwrap().unwrap().path();
    let log = LogFile::open(&file).unwrap();
    assert_eq!(log.messages.iter().filter(|m| !m.message_type.starts_with("foxglove")).count(), known.len());
    assert_whole(&log);
}
