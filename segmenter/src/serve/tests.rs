use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use super::*;
use crate::model::{Backbone, ModelSpec};
use segdoom_codec::{ImageCodec, encode_image};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::key_expr::KeyExpr;
use zenoh::query::Reply;

#[test]
fn requests_are_checked() {
    assert!(decode_request(b"\xff\xff\xff").unwrap_err().1.contains("not a SegmentRequest"));
    let empty = SegmentRequest { request_id: 4, ..Default::default() }.encode_to_vec();
    assert_eq!(decode_request(&empty).unwrap_err(), (4, "the request holds no frames".into()));
    let mask = encode_image(ImageCodec::Lz4, &[0; 8], 2, 4, 1).unwrap();
    let one_channel = SegmentRequest { request_id: 5, rgb: vec![mask], ..Default::default() }.encode_to_vec();
    assert!(decode_request(&one_channel).unwrap_err().1.contains("3 channels"));
    let small = encode_image(ImageCodec::Lz4, &[7; 24], 2, 4, 3).unwrap();
    let tiny = SegmentRequest { request_id: 8, rgb: vec![small], ..Default::default() };
    assert!(decode_request(&tiny.encode_to_vec()).unwrap_err().1.contains("16 to 2048"), "too small to segment");
    let rgb = vec![7u8; 16 * 20 * 3];
    let mut lying = encode_image(ImageCodec::Lz4, &rgb, 16, 20, 3).unwrap();
    lying.height = 200;
    let bad = SegmentRequest { request_id: 6, rgb: vec![lying], ..Default::default() }.encode_to_vec();
    assert_eq!(decode_request(&bad).unwrap_err().0, 6);
    let good = encode_image(ImageCodec::Lz4, &rgb, 16, 20, 3).unwrap();
    let ok = SegmentRequest { request_id: 7, rgb: vec![good.clone()], ..Default::default() }.encode_to_vec();
    let (req, frames) = decode_request(&ok).unwrap();
    assert_eq!((req.request_id, frames.len(), frames[0].0, frames[0].1), (7, 1, 16, 20));
    assert_eq!(frames[0].2, rgb);
    let flood = SegmentRequest { request_id: 9, rgb: vec![good; MAX_FRAMES + 1], ..Default::default() };
    assert!(decode_request(&flood.encode_to_vec()).unwrap_err().1.contains("at most"));
}

#[test]
fn requests_too_large_to_decode_are_refused_before_allocating() {
    let rgb = vec![1u8; 16 * 16 * 3];
    let mut big = encode_image(ImageCodec::Lz4, &rgb, 16, 16, 3).unwrap();
    (big.height, big.width) = (MAX_SIDE, MAX_SIDE);
    let req = SegmentRequest { request_id: 3, rgb: vec![big; 6], ..Default::default() };
    let (id, error) = decode_request(&req.encode_to_vec()).unwrap_err();
    assert_eq!(id, 3);
    assert!(error.contains("at most 64 MiB"), "{error}");
    // Nor is a frame that claims a size its data cannot decode to, or
    // more than 64 MiB claimed in all, copied before it is refused.
    assert_eq!(scan_request(&req.encode_to_vec().into()).unwrap_err().0, 3);
    let mut lying = encode_image(ImageCodec::Lz4, &rgb, 16, 16, 3).unwrap();
    lying.data = vec![0u8; 10_000].into();
    let liar = SegmentRequest { request_id: 4, rgb: vec![lying], ..Default::default() };
    let (id, error) = scan_request(&liar.encode_to_vec().into()).unwrap_err();
    assert_eq!(id, 4);
    assert!(error.contains("carries 10000 bytes"), "{error}");
    let fine = SegmentRequest {
        actor_id: "x".into(),
        request_id: 5,
        rgb: vec![encode_image(ImageCodec::Lz4, &rgb, 16, 16, 3).unwrap(); 3],
    };
    assert_eq!(scan_request(&fine.encode_to_vec().into()), Ok(()));
    let cut = fine.encode_to_vec();
    assert!(scan_request(&cut[..cut.len() - 3].to_vec().into()).unwrap_err().1.contains("not a SegmentRequest"));
    assert!(scan_request(&b"\xff\xff\xff".to_vec().into()).is_err());
    // The id is read without decoding the frames.
    assert_eq!(peek_request_id(&req.encode_to_vec()), 3);
    let named = SegmentRequest { actor_id: "a".repeat(64), request_id: 77, rgb: vec![] }.encode_to_vec();
    assert_eq!(peek_request_id(&named), 77);
    assert_eq!(peek_request_id(&named[..named.len() - 1]), 0, "cut inside the id");
    assert_eq!(peek_request_id(b"\xff\xff\xff"), 0);
}

/// A served test: the service on a session of its own, `client` run
/// against it on another (loopback, no scouting); the report and the
/// last stats it published.
fn served(
    limits: &Limits,
    max_wait: Duration,
    client: impl FnOnce(&zenoh::Session, &KeyExpr<'static>) + Send,
) -> (ServeReport, BTreeMap<String, f64>) {
    use segdoom_common::bus::{BusArgs, free_loopback_endpoint};
    let ep = free_loopback_endpoint().unwrap();
    let server = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
    let session = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
    let run = RunId::new("segq").unwrap();
    let config = ServeConfig {
        run: run.clone(),
        id: ComponentId::new("segmenter").unwrap(),
        max_batch: 32,
        max_wait,
        stats_interval_s: 0.2,
        max_requests: None,
    };
    let stats: Arc<Mutex<BTreeMap<String, f64>>> = Arc::default();
    let seen = stats.clone();
    let _sub = session
        .declare_subscriber(keys::stats(&run, &config.id).unwrap())
        .callback(move |s| {
            let m = segdoom_proto::decode::<ComponentStats>(&s.payload().to_bytes()).unwrap();
            *seen.lock().unwrap() = m.values.into_iter().collect();
        })
        .wait()
        .unwrap();
    let model = Segmenter::new(ModelSpec::new(Backbone::Small), tch::Device::Cpu);
    let key = keys::segment(&run).unwrap();
    let (stop, shutdown) = Shutdown::new();
    // The model is not Sync: the service runs here, the client in a thread.
    let report = std::thread::scope(|s| {
        let c = s.spawn(|| {
            client(&session, &key);
            // One more stats tick after the last reply.
            std::thread::sleep(Duration::from_millis(500));
            stop.trigger();
        });
        let r = serve_with(&server, &model, &config, limits, &shutdown).unwrap();
        c.join().unwrap();
        r
    });
    drop(_sub);
    let _ = session.close().wait();
    let _ = server.close().wait();
    let stats = stats.lock().unwrap().clone();
    (report, stats)
}

fn request(id: u64, frames: Vec<EncodedFrame>) -> Vec<u8> {
    SegmentRequest { actor_id: "t".into(), request_id: id, rgb: frames }.encode_to_vec()
}

/// Random (incompressible) RGB of `h x w`.
fn noise(h: u32, w: u32, seed: u64) -> EncodedFrame {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let rgb: Vec<u8> = (0..h * w * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap()
}

fn ask(session: &zenoh::Session, key: &KeyExpr<'static>, payload: Vec<u8>) -> FifoChannelHandler<Reply> {
    session.get(key).payload(payload).timeout(Duration::from_secs(30)).wait().unwrap()
}

fn decoded(reply: &Reply) -> SegmentReply {
    SegmentReply::decode(&*reply.result().unwrap().payload().to_bytes()).unwrap()
}

/// Asks until the service answers (its queryable is declared after the
/// test's sessions connect).
fn first_answer(session: &zenoh::Session, key: &KeyExpr<'static>, payload: &[u8]) -> SegmentReply {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(r) = ask(session, key, payload.to_vec()).recv() {
            return decoded(&r);
        }
        assert!(Instant::now() < deadline, "the service never answered");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The queue holds what fits; the rest is answered at once (while the
/// worker is still busy) with QUEUE_FULL, and counted, in the report
/// and in the published stats.
#[test]
fn requests_beyond_the_queue_are_refused_at_once_and_counted() {
    let small = request(1, vec![noise(64, 64, 1)]);
    let burst: Vec<Vec<u8>> = (0..12).map(|i| request(100 + i, vec![noise(64, 64, i)])).collect();
    let one = burst[0].len() + QUERY_OVERHEAD;
    // Uniform frames compress to almost nothing: a long job that fits.
    let flat = encode_image(ImageCodec::Lz4, &vec![90u8; 144 * 256 * 3], 144, 256, 3).unwrap();
    let busy = request(2, vec![flat; 96]);
    let limits =
        Limits { queue_bytes: (3 * one).max(busy.len() + QUERY_OVERHEAD), request_timeout: Duration::from_secs(60) };
    let fit = (limits.queue_bytes / one).min(12) as u64;
    let mut refused = 0u64;
    let (report, stats) = served(&limits, Duration::from_millis(1), |session, key| {
        let ready = first_answer(session, key, &small);
        assert_eq!((ready.request_id, ready.error.as_str(), ready.masks.len()), (1, "", 1));
        // Larger than the whole queue: refused however empty it is.
        let huge = request(7, vec![noise(64, 64, 7); 2 * limits.queue_bytes / (64 * 64 * 3) + 1]);
        let r = decoded(&ask(session, key, huge).recv().unwrap());
        assert_eq!((r.request_id, r.error.as_str()), (7, QUEUE_FULL));
        refused += 1;
        // The worker busy with 96 frames; then the burst.
        let long = ask(session, key, busy);
        std::thread::sleep(Duration::from_millis(200));
        let waiting: Vec<_> = burst.iter().map(|b| ask(session, key, b.clone())).collect();
        let mut answered = vec![None; waiting.len()];
        let mut long_done = None;
        let started = Instant::now();
        while answered.iter().any(Option::is_none) {
            assert!(started.elapsed() < Duration::from_secs(60), "not every request was answered");
            for (i, w) in waiting.iter().enumerate() {
                if answered[i].is_none()
                    && let Some(r) = w.try_recv().unwrap()
                {
                    answered[i] = Some((decoded(&r), Instant::now(), long_done.is_some()));
                }
            }
            if long_done.is_none()
                && let Some(r) = long.try_recv().unwrap()
            {
                let r = decoded(&r);
                assert_eq!((r.error.as_str(), r.masks.len()), ("", 96));
                long_done = Some(Instant::now());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        for (i, a) in answered.into_iter().enumerate() {
            let (r, _, after_long) = a.unwrap();
            assert_eq!(r.request_id, 100 + i as u64);
            if r.error.is_empty() {
                assert_eq!(r.masks.len(), 1);
            } else {
                assert_eq!(r.error, QUEUE_FULL);
                assert!(!after_long, "a refusal waited for the worker");
                refused += 1;
            }
        }
        assert!(refused > 1, "12 requests into a queue of {fit}: none refused");
        assert!(refused - 1 <= 12 - fit, "{} refused, {fit} fit", refused - 1);
    });
    assert_eq!(report.rejected_queue_full, refused);
    assert_eq!(report.errors, refused);
    assert_eq!(report.requests, 2 + 12 - (refused - 1));
    assert_eq!(stats.get("rejected_queue_full"), Some(&(refused as f64)), "{stats:?}");
}

/// A request that waited past its deadline when its batch formed is
/// answered with DEADLINE_PASSED, not computed, and counted.
#[test]
fn a_request_past_its_deadline_is_answered_with_an_error() {
    // The batch waits 400 ms for company; the request may wait 100 ms.
    let limits = Limits { request_timeout: Duration::from_millis(100), ..Limits::default() };
    let (report, stats) = served(&limits, Duration::from_millis(400), |session, key| {
        let r = first_answer(session, key, &request(5, vec![noise(16, 16, 5)]));
        assert_eq!((r.request_id, r.error.as_str(), r.masks.len()), (5, DEADLINE_PASSED, 0));
    });
    assert_eq!((report.expired, report.errors, report.requests, report.batches), (1, 1, 0, 0), "{report:?}");
    assert_eq!(stats.get("rejected_expired"), Some(&1.0), "{stats:?}");
}

#[test]
fn a_payload_in_pieces_reads_as_a_whole() {
    let rgb: Vec<u8> = (0..16 * 20 * 3).map(|i| (i % 251) as u8).collect();
    let frame = encode_image(ImageCodec::Lz4, &rgb, 16, 20, 3).unwrap();
    let req = SegmentRequest { actor_id: "a".into(), request_id: 11, rgb: vec![frame; 3] }.encode_to_vec();
    let mut w = zenoh::bytes::ZBytes::writer();
    for part in [&req[..5], &req[5..6], &req[6..400], &req[400..]] {
        w.append(part.to_vec().into());
    }
    let payload = w.finish();
    assert!(payload.slices().count() > 1);
    assert_eq!(scan_request(&payload), Ok(()));
    let (r, frames) = decode_request_from(Pieces::of(&payload)).unwrap();
    assert_eq!((r.request_id, frames.len()), (11, 3));
    assert!(frames.iter().all(|f| f.2 == rgb));
}

#[test]
fn percentiles_by_nearest_rank() {
    let v: Vec<f64> = (1..=100).map(f64::from).collect();
    let l = LatencyMs::of(&v);
    assert_eq!((l.p50, l.p90, l.p99, l.max), (50.0, 90.0, 99.0, 100.0));
    assert_eq!(LatencyMs::of(&[]).max, 0.0);
}
