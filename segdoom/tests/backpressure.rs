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
use segdoom_proto::v1::{ComponentStats, EncodedFrame, EnvSteps, RolloutChunk, SegmentReply, SegmentRequest, Step};
use zenoh::Wait;

mod common;
use common::{bin, free_endpoint, learner_stat, run_status, wait_for_role};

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

/// The two floods run one at a time: each measures a service's rate beside
/// its flood, and on CI's two cores the other test's service (the segmenter
/// answers ~50 requests/s with its network) would be in that measurement.
/// Run side by side, the learner's rate during its flood moved -30 to +4 %
/// (CI, stop 32: -29.6 %, over the 25 % bound).
static ONE_FLOOD_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_flood_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_FLOOD_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn save_small_model(path: &Path) {
    use segdoom_segmenter::model::{Backbone, ModelSpec, Segmenter};
    Segmenter::new(ModelSpec::new(Backbone::Small), tch::Device::Cpu).save(path).unwrap();
}

#[test]
fn a_flood_of_large_requests_stays_within_the_segmenters_cap() {
    let _alone = one_flood_at_a_time();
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
    let baseline_kb = status_kb(pid, "VmRSS:");
    // At the rate first, from a fresh service's memory; then a burst
    // as fast as loopback takes it, which fills the queue.
    paced_flood(&ep, &key, pid, &actor, &request);
    let (before, ..) = legit_rate(&actor, &key, &request, 3.0);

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

/// 50 MB requests at the rate (2 GB in 2 minutes; 20 s in CI) at
/// the service `pid` behind `key`, beside legitimate requests: their rate
/// against one measured just before, and the memory the flood costs.
fn paced_flood(ep: &str, key: &str, pid: u32, actor: &zenoh::Session, request: &SegmentRequest) {
    const SIZE: usize = 50_000_000;
    let mb = |kb: u64| kb as f64 / 1024.0;
    let full = std::env::var_os("SEGDOOM_FAULTS_FULL").is_some();
    let flood_for = Duration::from_secs(if full { 120 } else { 20 });
    let (before, ..) = legit_rate(actor, key, request, 5.0);
    let paced_base_kb = status_kb(pid, "VmRSS:");
    let peak = PeakRss::start(pid);
    let flooder = {
        let (ep, key) = (ep.to_string(), key.to_string());
        std::thread::spawn(move || {
            let session = open(&ep);
            let liar = EncodedFrameLike::frame(144, 256, noise(SIZE, 4));
            let req = SegmentRequest { actor_id: "flood".into(), request_id: 1 << 40, rgb: vec![liar] }.encode_to_vec();
            let started = Instant::now();
            let mut waiting = Vec::new();
            while started.elapsed() < flood_for {
                let timeout = Duration::from_secs(60);
                waiting.push(session.get(&key).payload(req.clone()).timeout(timeout).wait().unwrap());
                std::thread::sleep((FLOOD_EVERY * waiting.len() as u32).saturating_sub(started.elapsed()));
            }
            let answered = waiting.iter().filter(|w| w.recv().is_ok()).count();
            let _ = session.close().wait();
            (waiting.len(), answered)
        })
    };
    let (during, during_errors, during_silent) = legit_rate(actor, key, request, flood_for.as_secs_f64() - 1.0);
    let (sent, answered) = flooder.join().unwrap();
    let paced_peak_kb = peak.stop();
    eprintln!(
        "at 50 MB every {:.0} s for {:.0} s ({sent} sent, {answered} answered): legitimate requests/s {before:.1} before, \
         {during:.1} during ({:+.1} %; {during_errors} errors, {during_silent} unanswered); RSS +{:.0} MiB",
        FLOOD_EVERY.as_secs_f64(),
        flood_for.as_secs_f64(),
        100.0 * (during / before - 1.0),
        mb(paced_peak_kb.saturating_sub(paced_base_kb))
    );
    assert_eq!(answered, sent, "a flood request went unanswered");
    assert_eq!(during_silent, 0, "legitimate requests went unanswered");
    // The bound is < 10 %: the lean run on CI's noisy two cores
    // checks that the flood does not throttle the service; the full run's
    // figure is reported.
    assert!(during > 0.75 * before, "{during:.1} requests/s during the flood, {before:.1} before");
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

/// Samples the resident memory of `pid` every 5 ms until dropped: the peak
/// over its life, in kB.
struct PeakRss {
    peak: Arc<AtomicU64>,
    running: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl PeakRss {
    fn start(pid: u32) -> Self {
        let peak = Arc::new(AtomicU64::new(status_kb(pid, "VmRSS:")));
        let running = Arc::new(AtomicBool::new(true));
        let (p, r) = (peak.clone(), running.clone());
        let thread = std::thread::spawn(move || {
            while r.load(Ordering::SeqCst) {
                p.fetch_max(status_kb(pid, "VmRSS:"), Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        Self { peak, running, thread: Some(thread) }
    }

    fn stop(mut self) -> u64 {
        self.running.store(false, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        self.peak.load(Ordering::SeqCst)
    }
}

/// The flood rate, 2 GB of 50 MB messages in 2 minutes: one every 3 s.
const FLOOD_EVERY: Duration = Duration::from_secs(3);

/// The learner's `steps` as its stats messages carry them (one after every
/// update: ~9 a second here), with when each arrived.
struct StepsSeen {
    seen: Arc<std::sync::Mutex<Vec<(Instant, f64)>>>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl StepsSeen {
    fn follow(session: &zenoh::Session, run: &str) -> Self {
        let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
        let s = seen.clone();
        let subscriber = session
            .declare_subscriber(format!("segdoom/{run}/stats/learner"))
            .callback(move |sample| {
                let Ok(stats) = ComponentStats::decode(&*sample.payload().to_bytes()) else { return };
                if let Some(&steps) = stats.values.get("steps") {
                    s.lock().unwrap().push((Instant::now(), steps));
                }
            })
            .wait()
            .unwrap();
        Self { seen, _subscriber: subscriber }
    }

    /// Samples trained per second between `from` and `to` (the last
    /// message before each).
    fn rate(&self, from: Instant, to: Instant) -> f64 {
        let seen = self.seen.lock().unwrap();
        let at = |t: Instant| seen.iter().take_while(|(when, _)| *when <= t).last().map_or(0.0, |(_, s)| *s);
        (at(to) - at(from)) / (to - from).as_secs_f64()
    }
}

/// Chunks the learner refused, for any reason.
fn rejected(s: &std::collections::BTreeMap<(String, String), std::collections::BTreeMap<String, f64>>) -> f64 {
    s.iter()
        .filter(|((kind, _), _)| kind == "learner")
        .flat_map(|(_, v)| v.iter().filter(|(k, _)| k.starts_with("rejected_")).map(|(_, n)| n))
        .sum()
}

/// The learner under the flood (50 MB rollouts on a live actor's
/// key, one every 3 s: in 6-s windows between quiet ones, 18 s of flood
/// here, the 2 minutes under `SEGDOOM_FAULTS_FULL=1`) while a
/// 2-actor CartPole run trains: its
/// resident memory stays within what it is configured to hold (its queue
/// and one message, in zenoh's buffers and copied out of them) + 20 %,
/// every flood message is refused and counted, and training goes on at
/// nearly its speed.
#[test]
fn a_flood_of_large_rollouts_stays_within_the_learners_cap() {
    let _alone = one_flood_at_a_time();
    const QUEUE_MIB: u64 = 64;
    const MAX_MESSAGE_MIB: u64 = 64;
    const SIZE: usize = 50_000_000;
    let full = std::env::var_os("SEGDOOM_FAULTS_FULL").is_some();
    let flood_for = Duration::from_secs(if full { 120 } else { 20 });
    let run = "lflood";
    let dir = tempfile::tempdir().unwrap();
    let preset = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/cartpole.toml")).unwrap();
    let config = dir.path().join("run.toml");
    let limits = format!("[learner]\nqueue_mib = {QUEUE_MIB}\nmax_message_mib = {MAX_MESSAGE_MIB}\n");
    std::fs::write(&config, preset.replace("[learner]\n", &limits)).unwrap();
    let run_dir = dir.path().join("run");
    let ep = free_endpoint();
    let log = std::fs::File::create(dir.path().join("train.log")).unwrap();
    let train = bin()
        .args(["train", "--config", config.to_str().unwrap(), "--run", run, "--actors", "2"])
        .args(["--total-steps", "100000000", "--listen", &ep, "--run-dir", run_dir.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let train_log = || std::fs::read_to_string(dir.path().join("train.log")).unwrap_or_default();
    wait_for_role(&ep, run, "learner");
    wait_for_role(&ep, run, "actor");
    let pgrep = Command::new("pgrep").args(["-f", &format!("segdoom learner .*{}", run_dir.display())]).output();
    let pid: u32 = String::from_utf8_lossy(&pgrep.unwrap().stdout).trim().parse().expect("one learner process");
    // Both actors trained on before the baseline.
    let started = Instant::now();
    while learner_stat(&run_status(&ep, run), "updates") < 3.0 {
        assert!(started.elapsed() < Duration::from_secs(90), "no updates: {}", train_log());
        std::thread::sleep(Duration::from_millis(500));
    }
    // Quiet and flooded windows alternate, quiet first and last, so that
    // the rate's drift on a shared machine (quiet windows of one run have
    // differed by 12-18 %) falls on both alike; a flooded window carries
    // the rate, one message every 3 s.
    const WINDOW: Duration = Duration::from_secs(6);
    let flooded_windows = (flood_for.as_secs_f64() / WINDOW.as_secs_f64()).round() as u32;
    let watcher = open(&ep);
    let steps = StepsSeen::follow(&watcher, run);
    let (baseline_kb, refused_before) =
        (status_kb(pid, "VmRSS:"), learner_stat(&run_status(&ep, run), "rejected_malformed"));

    let peak = PeakRss::start(pid);
    let t0 = Instant::now() + Duration::from_secs(1);
    let window = |i: u32| (t0 + WINDOW * i, t0 + WINDOW * (i + 1));
    let flooder = {
        let (ep, key) = (ep.clone(), format!("segdoom/{run}/rollout/actor-0"));
        std::thread::spawn(move || {
            let session = open(&ep);
            // Half noise, half a well-formed chunk of one step carrying a 50 MB
            // frame (decoded, then refused: CartPole takes vectors).
            let noise = noise(SIZE, 5);
            let step = Step {
                frames: vec![EncodedFrame { data: noise.clone().into(), ..EncodedFrame::default() }],
                ..Step::default()
            };
            let chunk = RolloutChunk {
                actor_id: "actor-0".into(),
                run_id: "lflood".into(),
                sequence: 1 << 40,
                envs: vec![EnvSteps { steps: vec![step], ..EnvSteps::default() }],
                ..RolloutChunk::default()
            }
            .encode_to_vec();
            let mut sent = 0u32;
            // Windows 1, 3, 5, ...: at their start and FLOOD_EVERY later.
            for k in 0..flooded_windows {
                let start = t0 + WINDOW * (2 * k + 1);
                for at in [start, start + FLOOD_EVERY] {
                    std::thread::sleep(at.saturating_duration_since(Instant::now()));
                    let payload = if sent.is_multiple_of(2) { noise.clone() } else { chunk.clone() };
                    // Block: zenoh drops a put that does not fit its send queue
                    // by default, and a 50 MB message never does.
                    session
                        .put(key.as_str(), payload)
                        .congestion_control(zenoh::qos::CongestionControl::Block)
                        .wait()
                        .unwrap();
                    sent += 1;
                }
            }
            let _ = session.close().wait();
            sent
        })
    };
    let sent = flooder.join().unwrap();
    let end = window(2 * flooded_windows).1;
    std::thread::sleep(end.saturating_duration_since(Instant::now()) + Duration::from_millis(500));
    let peak_kb = peak.stop();
    let s = run_status(&ep, run);
    let refused = rejected(&s) - refused_before;
    let rates = |flooded: bool| -> Vec<f64> {
        (0..=2 * flooded_windows)
            .filter(|i| (i % 2 == 1) == flooded)
            .map(|i| {
                let (from, to) = window(i);
                steps.rate(from, to)
            })
            .collect()
    };
    let (quiet_rates, flood_rates) = (rates(false), rates(true));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (quiet, during) = (mean(&quiet_rates), mean(&flood_rates));
    let mb = |kb: u64| kb as f64 / 1024.0;
    eprintln!(
        "learner flood: {sent} x {} MB in {flooded_windows} windows of {:.0} s; refused {refused}; RSS baseline {:.0} \
         MiB, peak {:.0} MiB (+{:.0} MiB), queue cap {QUEUE_MIB} MiB, max message {MAX_MESSAGE_MIB} MiB",
        SIZE / 1_000_000,
        WINDOW.as_secs_f64(),
        mb(baseline_kb),
        mb(peak_kb),
        mb(peak_kb.saturating_sub(baseline_kb))
    );
    let show = |v: &[f64]| v.iter().map(|r| format!("{r:.0}")).collect::<Vec<_>>().join(" ");
    eprintln!(
        "samples trained/s over {:.0}-s windows: quiet {quiet:.0} ({}), flooded {during:.0} ({}): {:+.1} %",
        WINDOW.as_secs_f64(),
        show(&quiet_rates),
        show(&flood_rates),
        100.0 * (during / quiet - 1.0)
    );
    let _ = Command::new("kill").args(["-INT", &train.id().to_string()]).status();
    let mut train = train;
    let _ = train.wait();
    assert!(refused >= f64::from(sent), "{refused} refusals of {sent} flood messages: {s:?}");
    // The queue's bound plus one message in flight twice over: reassembled
    // in zenoh's buffers and copied out of them (the chunk's frames then
    // share that copy), plus 20 %. Measured peaks: +102 to +172 MiB.
    let allowed_mib = 1.2 * (QUEUE_MIB + 2 * MAX_MESSAGE_MIB) as f64;
    assert!(
        mb(peak_kb.saturating_sub(baseline_kb)) <= allowed_mib,
        "peak RSS {:.0} MiB over a baseline of {:.0} MiB",
        mb(peak_kb),
        mb(baseline_kb)
    );
    // The bound is < 10 %; CI's machine is noisy and the flood's
    // sender shares its two cores, so the lean run only checks that the
    // flood does not throttle training (the full run's figure is reported).
    assert!(quiet > 0.0, "the learner trained nothing in its quiet windows: {}", train_log());
    assert!(during > 0.75 * quiet, "{during:.0} samples/s in the flooded windows, {quiet:.0} in the quiet ones");
    drop(steps);
    let _ = watcher.close().wait();
}
