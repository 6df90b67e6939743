//! A queue bounded in bytes, between a zenoh callback (which must never
//! block: it runs on zenoh's threads, and a blocked one stalls every
//! subscriber of the session) and the thread that works through it. What
//! does not fit is refused and counted, so a flood costs at most the bound,
//! and a slow consumer never stalls the bus.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::time::Duration;

#[derive(Debug, Default)]
struct Shared {
    bytes: AtomicUsize,
    refused: AtomicU64,
}

/// The sending half (clone it into callbacks).
#[derive(Debug, Clone)]
pub struct ByteSender<T> {
    tx: Sender<(T, usize)>,
    shared: Arc<Shared>,
    cap: usize,
}

/// The receiving half.
#[derive(Debug)]
pub struct ByteReceiver<T> {
    rx: Receiver<(T, usize)>,
    shared: Arc<Shared>,
}

/// A queue holding at most `cap` bytes of items (as their senders count
/// them); a single item larger than `cap` never fits.
pub fn byte_queue<T>(cap: usize) -> (ByteSender<T>, ByteReceiver<T>) {
    let (tx, rx) = channel();
    let shared = Arc::new(Shared::default());
    (ByteSender { tx, shared: shared.clone(), cap }, ByteReceiver { rx, shared })
}

impl<T> ByteSender<T> {
    /// Queues `item` of `bytes`; false (and counted) when it does not fit or
    /// the receiver is gone.
    pub fn send(&self, item: T, bytes: usize) -> bool {
        let s = &self.shared;
        let fits = s
            .bytes
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |held| held.checked_add(bytes).filter(|&n| n <= self.cap))
            .is_ok();
        if fits && self.tx.send((item, bytes)).is_ok() {
            return true;
        }
        if fits {
            s.bytes.fetch_sub(bytes, Ordering::SeqCst);
        }
        s.refused.fetch_add(1, Ordering::SeqCst);
        false
    }
}

impl<T> ByteReceiver<T> {
    /// The next item, waiting up to `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<T, RecvTimeoutError> {
        let (item, bytes) = self.rx.recv_timeout(timeout)?;
        self.shared.bytes.fetch_sub(bytes, Ordering::SeqCst);
        Ok(item)
    }

    /// Items refused so far for want of room.
    pub fn refused(&self) -> u64 {
        self.shared.refused.load(Ordering::SeqCst)
    }

    /// Bytes queued now.
    pub fn bytes(&self) -> usize {
        self.shared.bytes.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_does_not_fit_is_refused_and_counted() {
        let (tx, rx) = byte_queue::<u32>(100);
        assert!(tx.send(1, 60));
        assert!(!tx.send(2, 50), "60 + 50 > 100");
        assert!(tx.send(3, 40));
        assert!(!tx.send(4, 101), "larger than the whole queue");
        assert_eq!((rx.refused(), rx.bytes()), (2, 100));
        assert_eq!(rx.recv_timeout(Duration::ZERO), Ok(1));
        assert_eq!(rx.bytes(), 40);
        assert!(tx.send(5, 60), "room again once the consumer took one");
        assert_eq!(rx.recv_timeout(Duration::ZERO), Ok(3));
        assert_eq!(rx.recv_timeout(Duration::ZERO), Ok(5));
        assert_eq!(rx.recv_timeout(Duration::ZERO), Err(RecvTimeoutError::Timeout));
        drop(rx);
        assert!(!tx.send(6, 1), "nobody to receive");
    }
}
