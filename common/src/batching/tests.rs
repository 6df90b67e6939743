//! The batching queryable with an echo worker: every request answered
//! (a result, malformed, past its deadline, queue full, stopping), the
//! three rules that close a batch, and the counts.

use std::sync::Mutex;

use super::*;
use crate::bus::{BusArgs, free_loopback_endpoint};

/// A request: `[id, items, bytes]`; anything shorter, or a first byte of
/// 0xff, is malformed.
fn request(id: u8, items: u8, bytes: u8) -> Vec<u8> {
    vec![id, items, bytes]
}

fn peek(payload: &ZBytes) -> u64 {
    payload.to_bytes().first().map_or(0, |&b| u64::from(b))
}

fn error_reply(id: u64, error: &str) -> Vec<u8> {
    format!("error {id}: {error}").into_bytes()
}

const PROTOCOL: Protocol = Protocol { peek_id: peek, error_reply };

fn refusals(queue_full: Option<&str>) -> Refusals {
    Refusals {
        queue_full: queue_full.map(str::to_string),
        deadline_passed: "deadline passed".into(),
        stopping: "stopping".into(),
    }
}

fn limits(max_items: usize, max_bytes: usize, max_wait_ms: u64) -> Limits {
    Limits {
        max_items,
        max_bytes,
        max_wait: Duration::from_millis(max_wait_ms),
        queue_bytes: 1 << 20,
        overhead: 16,
        request_timeout: Duration::from_secs(10),
    }
}

/// Answers `ok <id> in <batch>`; sleeps `busy` in its first batch (so that
/// later requests queue up behind it); fails at batch `fail_at`; done
/// after `done_after` batches.
#[derive(Default)]
struct Echo {
    batches: Arc<Mutex<Vec<Vec<u64>>>>,
    busy: Duration,
    fail_at: Option<usize>,
    done_after: Option<usize>,
    idle_calls: u64,
}

impl Worker for Echo {
    type Request = (u64, usize, usize);
    type Error = String;

    fn admit(&mut self, payload: ZBytes) -> std::result::Result<Self::Request, (u64, String)> {
        match payload.to_bytes().as_ref() {
            [id, items, bytes] if *id != 0xff => Ok((u64::from(*id), usize::from(*items), usize::from(*bytes))),
            other => Err((other.first().map_or(0, |&b| u64::from(b)), "malformed".into())),
        }
    }

    fn size(&self, r: &Self::Request) -> (usize, usize) {
        (r.1, r.2)
    }

    fn request_id(&self, r: &Self::Request) -> u64 {
        r.0
    }

    fn answer(&mut self, batch: Vec<Pending<Self::Request>>) -> std::result::Result<(), String> {
        let n = {
            let mut b = self.batches.lock().unwrap();
            b.push(batch.iter().map(|p| p.request.0).collect());
            b.len()
        };
        if n == 1 {
            std::thread::sleep(self.busy);
        }
        if self.fail_at == Some(n) {
            for p in &batch {
                reply(&p.query, error_reply(p.request.0, "the worker failed"));
            }
            return Err("the worker failed".into());
        }
        for p in &batch {
            reply(&p.query, format!("ok {} in {n}", p.request.0).into_bytes());
        }
        Ok(())
    }

    fn idle(&mut self, _counts: &Counts) {
        self.idle_calls += 1;
    }

    fn done(&self) -> bool {
        self.done_after.is_some_and(|d| self.batches.lock().unwrap().len() >= d)
    }
}

type Answers = Vec<Option<String>>;

/// Serves `worker` on one session while `client` runs on another; the
/// answers `client` collected (None: no reply), the counts (or the
/// worker's error), and the batches.
fn served(
    limits: Limits,
    refusals: Refusals,
    mut worker: Echo,
    client: impl FnOnce(&dyn Fn(Vec<u8>) -> Receiver) -> Answers + Send,
) -> (Answers, std::result::Result<Counts, String>, Vec<Vec<u64>>) {
    let ep = free_loopback_endpoint().unwrap();
    let server = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
    let session = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
    let key: KeyExpr<'static> = KeyExpr::new("segdoom/batching-test/ask").unwrap();
    let batches = worker.batches.clone();
    let (stop, shutdown) = Shutdown::new();
    let service = Server::declare(&server, key.clone(), "test", limits, refusals, PROTOCOL).unwrap();
    let (answers, counts) = std::thread::scope(|s| {
        let served = s.spawn(|| service.run(&mut worker, &shutdown));
        // The client's session sees the queryable before it asks: a
        // malformed probe until one is answered.
        let deadline = Instant::now() + Duration::from_secs(10);
        while session.get(&key).payload(vec![0xff]).timeout(Duration::from_secs(2)).wait().unwrap().recv().is_err() {
            assert!(Instant::now() < deadline, "the queryable never answered");
            std::thread::sleep(Duration::from_millis(20));
        }
        let ask = |payload: Vec<u8>| {
            Receiver(session.get(&key).payload(payload).timeout(Duration::from_secs(20)).wait().unwrap())
        };
        let answers = client(&ask);
        stop.trigger();
        (answers, served.join().unwrap())
    });
    let _ = session.close().wait();
    let _ = server.close().wait();
    let batches = batches.lock().unwrap().clone();
    (answers, counts, batches)
}

struct Receiver(zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>);

impl Receiver {
    /// The answer's text, or None when the get ended with none.
    fn text(&self) -> Option<String> {
        let reply = self.0.recv().ok()?;
        Some(String::from_utf8(reply.result().ok()?.payload().to_bytes().into_owned()).unwrap())
    }
}

/// `requests` sent at once while the worker is busy with a first request,
/// so they wait in the queue together.
fn behind_a_busy_worker(ask: &dyn Fn(Vec<u8>) -> Receiver, requests: Vec<Vec<u8>>) -> Answers {
    let first = ask(request(1, 1, 1));
    std::thread::sleep(Duration::from_millis(100));
    let waiting: Vec<Receiver> = requests.into_iter().map(ask).collect();
    let mut answers = vec![first.text()];
    answers.extend(waiting.iter().map(Receiver::text));
    answers
}

fn texts(v: &[&str]) -> Answers {
    v.iter().map(|s| Some((*s).to_string())).collect()
}

#[test]
fn a_batch_closes_at_its_item_count() {
    let worker = Echo { busy: Duration::from_millis(400), ..Echo::default() };
    let (answers, counts, batches) = served(limits(3, usize::MAX, 1), refusals(None), worker, |ask| {
        behind_a_busy_worker(ask, (2..=8).map(|id| request(id, 1, 0)).collect())
    });
    assert_eq!(batches, [vec![1], vec![2, 3, 4], vec![5, 6, 7], vec![8]]);
    let want = ["ok 1 in 1", "ok 2 in 2", "ok 3 in 2", "ok 4 in 2", "ok 5 in 3", "ok 6 in 3", "ok 7 in 3", "ok 8 in 4"];
    assert_eq!(answers, texts(&want));
    // One malformed request: `served`'s readiness probe.
    assert_eq!(counts.unwrap(), Counts { malformed: 1, ..Counts::default() });
}

#[test]
fn a_batch_closes_at_its_byte_bound_and_counts_items_of_each_request() {
    let worker = Echo { busy: Duration::from_millis(400), ..Echo::default() };
    // 40 bytes each: the third takes a batch past 100, the next waits.
    let (_, _, batches) = served(limits(100, 100, 1), refusals(None), worker, |ask| {
        behind_a_busy_worker(ask, (2..=6).map(|id| request(id, 1, 40)).collect())
    });
    assert_eq!(batches, [vec![1], vec![2, 3, 4], vec![5, 6]]);
    // Items add up per request: 2 + 2 reach 4.
    let worker = Echo { busy: Duration::from_millis(400), ..Echo::default() };
    let (_, _, batches) = served(limits(4, usize::MAX, 1), refusals(None), worker, |ask| {
        behind_a_busy_worker(ask, (2..=5).map(|id| request(id, 2, 0)).collect())
    });
    assert_eq!(batches, [vec![1], vec![2, 3], vec![4, 5]]);
}

#[test]
fn a_batch_waits_for_company_until_max_wait() {
    let (answers, _, batches) = served(limits(10, usize::MAX, 300), refusals(None), Echo::default(), |ask| {
        let started = Instant::now();
        let a = ask(request(1, 1, 0));
        std::thread::sleep(Duration::from_millis(50));
        let b = ask(request(2, 1, 0));
        let answers = vec![a.text(), b.text()];
        assert!(started.elapsed() >= Duration::from_millis(300), "the batch did not wait: {:?}", started.elapsed());
        // Long after the first batch closed: a batch of its own.
        std::thread::sleep(Duration::from_millis(400));
        let mut all = answers;
        all.push(ask(request(3, 1, 0)).text());
        all
    });
    assert_eq!(batches, [vec![1, 2], vec![3]]);
    assert_eq!(answers, texts(&["ok 1 in 1", "ok 2 in 1", "ok 3 in 2"]));
}

#[test]
fn every_request_is_answered_and_counted() {
    let mut l = limits(10, usize::MAX, 1);
    // Room for two requests behind the busy worker's first.
    l.queue_bytes = 2 * (3 + l.overhead);
    l.request_timeout = Duration::from_millis(300);
    let worker = Echo { busy: Duration::from_millis(500), ..Echo::default() };
    let (answers, counts, batches) = served(l, refusals(Some("queue full")), worker, |ask| {
        let first = ask(request(1, 1, 0));
        std::thread::sleep(Duration::from_millis(100));
        // Queued behind the busy worker, taken past their deadline.
        let late = ask(request(2, 1, 0));
        let malformed = ask(vec![0xff, 9]);
        // The queue holds two: refused at once, while the worker is busy.
        let refused_at = Instant::now();
        let full = ask(request(4, 1, 0)).text();
        assert!(refused_at.elapsed() < Duration::from_millis(300), "a refusal waited for the worker");
        let mut answers = vec![first.text(), late.text(), malformed.text(), full];
        // Malformed, taken in time.
        answers.push(ask(vec![7]).text());
        answers.push(ask(request(5, 1, 0)).text());
        answers
    });
    let want = ["ok 1 in 1", "error 2: deadline passed", "error 255: deadline passed", "error 4: queue full"];
    assert_eq!(answers[..4], texts(&want)[..]);
    assert_eq!(answers[4..], texts(&["error 7: malformed", "ok 5 in 2"])[..]);
    assert_eq!(batches, [vec![1], vec![5]]);
    let counts = counts.unwrap();
    // The probe (0xff) that waited for the queryable was malformed too.
    assert_eq!((counts.malformed, counts.expired, counts.refused, counts.queued), (2, 2, 1, 0), "{counts:?}");
}

#[test]
fn a_request_late_once_its_batch_formed_is_not_computed() {
    let mut l = limits(10, usize::MAX, 400);
    l.request_timeout = Duration::from_millis(150);
    let (answers, counts, batches) =
        served(l, refusals(None), Echo::default(), |ask| vec![ask(request(6, 1, 0)).text()]);
    assert_eq!(answers, texts(&["error 6: deadline passed"]), "answered under its decoded id");
    assert!(batches.is_empty());
    assert_eq!(counts.unwrap().expired, 1);
}

#[test]
fn a_full_queue_may_drop_unanswered() {
    let mut l = limits(10, usize::MAX, 1);
    l.queue_bytes = 2 * (3 + l.overhead);
    let worker = Echo { busy: Duration::from_millis(400), ..Echo::default() };
    let (answers, counts, _) = served(l, refusals(None), worker, |ask| {
        behind_a_busy_worker(ask, vec![request(2, 1, 0), request(3, 1, 0), request(4, 1, 0)])
    });
    assert_eq!(answers.iter().filter(|a| a.is_none()).count(), 1, "{answers:?}");
    assert_eq!(counts.unwrap().refused, 1);
}

#[test]
fn what_waits_when_the_service_stops_hears_why() {
    // Done after one batch: the requests behind it are answered "stopping".
    let worker = Echo { busy: Duration::from_millis(400), done_after: Some(1), ..Echo::default() };
    let (answers, counts, batches) = served(limits(10, usize::MAX, 1), refusals(None), worker, |ask| {
        behind_a_busy_worker(ask, vec![request(2, 1, 0), request(3, 1, 0)])
    });
    assert_eq!(answers, texts(&["ok 1 in 1", "error 2: stopping", "error 3: stopping"]));
    assert_eq!((batches.len(), counts.unwrap().queued), (1, 0));
    // A worker's error stops the service the same way, and is returned.
    let worker = Echo { busy: Duration::from_millis(400), fail_at: Some(1), ..Echo::default() };
    let (answers, counts, _) = served(limits(10, usize::MAX, 1), refusals(None), worker, |ask| {
        behind_a_busy_worker(ask, vec![request(2, 1, 0)])
    });
    assert_eq!(answers, texts(&["error 1: the worker failed", "error 2: stopping"]));
    assert_eq!(counts, Err("the worker failed".into()));
}

#[test]
fn the_worker_is_told_when_idle() {
    let mut worker = Echo::default();
    let ep = free_loopback_endpoint().unwrap();
    let server = zenoh::open(BusArgs::loopback(vec![ep], vec![]).zenoh_config().unwrap()).wait().unwrap();
    let key: KeyExpr<'static> = KeyExpr::new("segdoom/batching-test/idle").unwrap();
    let service = Server::declare(&server, key, "test", limits(1, 1, 1), refusals(None), PROTOCOL).unwrap();
    let (stop, shutdown) = Shutdown::new();
    std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(POLL * 5);
            stop.trigger();
        });
        service.run(&mut worker, &shutdown).unwrap();
    });
    assert!(worker.idle_calls >= 3, "{} idle calls in 5 polls", worker.idle_calls);
    let _ = server.close().wait();
}
