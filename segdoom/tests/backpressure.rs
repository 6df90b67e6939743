//! Bounded memory under a flood (issue 16, item 6), the lean CI version:
//! 20 requests of 50 MB, plausible in form (a `SegmentRequest` with one
//! 256x144 frame whose data is 50 MB of noise), put at a real `segdoom
//! segmenter serve` as fast as loopback zenoh takes them, beside an actor's
//! worth of legitimate requests. The service's resident memory stays within
//! its queue bound plus what one request in flight costs, every flood
//! request is answered with an error, the legitimate ones keep being
//! answered with masks, and the service is up afterwards.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use prost::Message;
use segdoom_proto::v1::{SegmentReply, SegmentRequest};
use zenoh::Wait;

mod common;
use common::{bin, free_endpoint, wait_for_role};

/// `VmRSS`/`VmHWM` (kB) of a process.
fn status_kb(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix(field)?.trim().strip_suffix("kB")?.trim().parse().ok()).unwrap_or(0)
}

fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect()
}

fn open(ep: &str) -> zenoh::Session {
    let config = segdoom_common::bus::BusArgs::loopback(vec![], vec![ep.to_string()]).zenoh_config().unwrap();
    zenoh::open(config).wait().unwrap()
}

/// One legitimate request (a 256x144 frame, as an actor sends): its reply.
fn legit(session: &zenoh::Session, key: &str, id: u64, payload: &SegmentRequest) -> Option<SegmentReply> {
    let req = SegmentRequest { request_id: id, ..payload.clone() };
    let replies = session.get(key).payload(req.encode_to_vec()).timeout(Duration::from_secs(20)).wait().unwrap();
    let reply = replies.recv().ok()?;
    SegmentReply::decode(&*reply.result().ok()?.payload().to_bytes()).ok()
}

/// Legitimate requests back to back for `seconds`: (answered with masks per
/// second, error replies, no replies).
fn legit_rate(session: &zenoh::Session, key: &str, frame: &SegmentRequest, seconds: f64) -> (f64, u64, u64) {
    let started = Instant::now();
    let (mut ok, mut errors, mut silent) = (0u64, 0u64, 0u64);
    let mut id = 0;
    while started.elapsed().as_secs_f64() < seconds {
        id += 1;
        match legit(session, key, id, frame) {
            Some(r) if r.error.is_empty() && r.masks.len() == 1 => ok += 1,
            Some(_) => errors += 1,
            None => silent += 1,
        }
    }
    (ok as f64 / started.elapsed().as_secs_f64(), errors, silent)
}

fn stop(mut child: Child) {
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn save_small_model(path: &Path) {
    use segdoom_segmenter::model::{Backbone, ModelSpec, Segmenter};
    Segmenter::new(ModelSpec::new(Backbone::Small), tch::Device::Cpu).save(path).unwrap();
}

#[test]
fn a_flood_of_large_requests_stays_within_the_segmenters_cap() {
    const QUEUE_MIB: u64 = 128;
    const FLOOD: u64 = 20;
    const SIZE: usize = 50_000_000;
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("small.safetensors");
    save_small_model(&model);
    let ep = free_endpoint();
    let run = "flood";
    let log = std::fs::File::create(dir.path().join("serve.log")).unwrap();
    let service = bin()
        .args(["segmenter", "serve", "--model", model.to_str().unwrap(), "--run", run, "--device", "cpu"])
        .args(["--threads", "1", "--max-batch", "8", "--max-wait-ms", "2", "--stats-interval-s", "1"])
        .args(["--queue-mib", &QUEUE_MIB.to_string(), "--listen", &ep, "--no-multicast-scouting"])
        .stdout(Stdio::from(log.try_clone().unwrap()))
        .stderr(Stdio::from(log))
        .spawn()
        .unwrap();
    let pid = service.id();
    wait_for_role(&ep, run, "segmenter");
    let key = format!("segdoom/{run}/segment");
    let actor = open(&ep);
    let frame =
        segdoom_codec::encode_image(segdoom_codec::ImageCodec::Lz4, &noise(144 * 256 * 3, 1), 144, 256, 3).unwrap();
    let request = SegmentRequest { actor_id: "actor".into(), request_id: 0, rgb: vec![frame.clone()] };
    // Warm up, then the legitimate rate and the memory before the flood.
    legit_rate(&actor, &key, &request, 1.0);
    let (before, ..) = legit_rate(&actor, &key, &request, 3.0);
    let baseline_kb = status_kb(pid, "VmRSS:");

    let peak_kb = Arc::new(AtomicU64::new(baseline_kb));
    let flooding = Arc::new(AtomicBool::new(true));
    let sampler = {
        let (peak, flooding) = (peak_kb.clone(), flooding.clone());
        std::thread::spawn(move || {
            while flooding.load(Ordering::SeqCst) {
                peak.fetch_max(status_kb(pid, "VmRSS:"), Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    };
    let flooder = {
        let (ep, key) = (ep.clone(), key.clone());
        std::thread::spawn(move || {
            let session = open(&ep);
            // Half of them lie about their frame's size (50 MB of data for a
            // 256x144 frame), half are plausible in size too (four 2048x2048
            // frames of 12.5 MB of noise each): those pass the layout check
            // and are decoded, and fail there.
            let liar = EncodedFrameLike::frame(144, 256, noise(SIZE, 2));
            let big = EncodedFrameLike::frame(2048, 2048, noise(SIZE / 4, 3));
            let started = Instant::now();
            let waiting: Vec<_> = (0..FLOOD)
                .map(|i| {
                    let rgb = if i % 2 == 0 { vec![liar.clone()] } else { vec![big.clone(); 4] };
                    let req = SegmentRequest { actor_id: "flood".into(), request_id: 1000 + i, rgb };
                    session.get(&key).payload(req.encode_to_vec()).timeout(Duration::from_secs(60)).wait().unwrap()
                })
                .collect();
            let sent = started.elapsed();
            let mut errors: Vec<String> = Vec::new();
            for w in waiting {
                let r = w.recv().expect("every flood request is answered");
                let r = SegmentReply::decode(&*r.result().unwrap().payload().to_bytes()).unwrap();
                assert!(!r.error.is_empty() && r.masks.is_empty(), "garbage got masks");
                errors.push(r.error);
            }
            let _ = session.close().wait();
            (sent, started.elapsed(), errors)
        })
    };
    let (during, during_errors, during_silent) = legit_rate(&actor, &key, &request, 4.0);
    let (sent, answered, errors) = flooder.join().unwrap();
    // What the service holds once the flood is answered.
    std::thread::sleep(Duration::from_millis(500));
    flooding.store(false, Ordering::SeqCst);
    sampler.join().unwrap();
    let (after, after_errors, after_silent) = legit_rate(&actor, &key, &request, 2.0);
    let (peak, hwm) = (peak_kb.load(Ordering::SeqCst), status_kb(pid, "VmHWM:"));
    let full = errors.iter().filter(|e| e.contains("queue full")).count();
    let mb = |kb: u64| kb as f64 / 1024.0;
    eprintln!(
        "flood: {FLOOD} x {} MB sent in {:.1} s, all answered in {:.1} s ({full} queue full, {} malformed: {:?})",
        SIZE / 1_000_000,
        sent.as_secs_f64(),
        answered.as_secs_f64(),
        errors.len() - full,
        errors.first()
    );
    eprintln!(
        "RSS: baseline {:.0} MiB, peak {:.0} MiB (+{:.0} MiB; VmHWM {:.0} MiB), queue cap {QUEUE_MIB} MiB",
        mb(baseline_kb),
        mb(peak),
        mb(peak.saturating_sub(baseline_kb)),
        mb(hwm)
    );
    eprintln!(
        "legitimate requests/s: {before:.1} before, {during:.1} during ({during_errors} errors, {during_silent} \
         unanswered), {after:.1} after ({after_errors} errors, {after_silent} unanswered)"
    );
    assert_eq!(errors.len() as u64, FLOOD);
    // The queue's bound, plus one request being decoded (its payload and its
    // frame's copy) and one being reassembled by zenoh, plus 20 %.
    let allowed_mib = 1.2 * (QUEUE_MIB as f64 + 3.0 * SIZE as f64 / (1 << 20) as f64);
    assert!(
        mb(peak.saturating_sub(baseline_kb)) <= allowed_mib,
        "peak RSS {:.0} MiB over a baseline of {:.0} MiB",
        mb(peak),
        mb(baseline_kb)
    );
    assert_eq!((after_errors, after_silent), (0, 0), "the service answers after the flood");
    assert!(after > 0.5 * before, "{after:.1} requests/s after the flood, {before:.1} before");
    assert!(during > 0.0 && during_silent == 0, "legitimate requests starved during the flood");
    let _ = actor.close().wait();
    stop(service);
}

/// A frame that claims `height x width` RGB but carries `data` (noise).
struct EncodedFrameLike;

impl EncodedFrameLike {
    fn frame(height: u32, width: u32, data: Vec<u8>) -> segdoom_proto::v1::EncodedFrame {
        let mut f =
            segdoom_codec::encode_image(segdoom_codec::ImageCodec::Lz4, &[0u8; 16 * 16 * 3], 16, 16, 3).unwrap();
        (f.height, f.width) = (height, width);
        f.data = data.into();
        f
    }
}
