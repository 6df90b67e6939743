//! The MCAP writer of episode logs.
//!
//! - one channel per key expression, topic = key, `protobuf` message encoding,
//!   schema = the `segdoom.v1` `FileDescriptorSet` under the message's full name;
//! - beside each capture channel, `<key>/rgb` and `<key>/ss`, both
//!   `foxglove.CompressedImage` PNGs: the frame (the capture's own PNG
//!   bytes, which actors make; other codecs are decoded and made PNG here)
//!   and the mask as a palette PNG;
//! - zstd chunks, each closed and flushed to the file once it holds
//!   `chunk_bytes` (or when [`LogWriter::flush`] is called), so a `kill -9`
//!   loses at most the open chunk;
//! - a write that fails (a full disk) ends the file where its last complete
//!   chunk ends: it is cut back to that length, so it reads to there (see
//!   [`crate::read`]) with nothing half-written after it
//!   ([`LogWriter::abandon`]);
//! - files rotate after `rotate_bytes` or `rotate_episodes` finished episodes;
//! - metadata `segdoom` (run, config, map, git revision, policy versions seen,
//!   message counts) is written when a file is finished;
//! - the viewer images (decoding the frames, the mask's PNG) are made on a
//!   few worker threads ([`WriterOptions::image_workers`]) while this thread
//!   writes: the messages still go into the file in the order they were
//!   given, each capture frame followed by its images, exactly as when they
//!   are made inline, so files, chunks and rotation are the same either way.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use std::sync::{Arc, Mutex, PoisonError};

use prost::Message;
use segdoom_codec::{FrameKind, ImageCodec};
use segdoom_proto::foxglove::CompressedImage;
use segdoom_proto::google::protobuf::Timestamp;
use segdoom_proto::v1::{CaptureFrame, EncodedFrame, PolicyWeights};

use crate::topics::{image_topics, message_type};
use crate::{Error, Result, palette};

/// Which viewer image channels to add beside capture channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Images {
    /// RGB frames and coloured masks.
    All,
    /// Coloured masks only (the masks are small; RGB doubles a file).
    Ss,
    /// None: the protobuf channels alone.
    None,
}

impl std::str::FromStr for Images {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "all" => Ok(Self::All),
            "ss" => Ok(Self::Ss),
            "none" => Ok(Self::None),
            _ => Err(format!("{s:?}: use all, ss or none")),
        }
    }
}

/// How files are cut.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Uncompressed bytes per chunk before it is closed and flushed.
    pub chunk_bytes: u64,
    /// Start a new file after this many bytes (uncompressed, of messages).
    pub rotate_bytes: Option<u64>,
    /// Start a new file after this many finished episodes.
    pub rotate_episodes: Option<u64>,
    /// Viewer image channels.
    pub images: Images,
    /// Viewer images for every n-th step of an episode only (1: every step).
    /// The protobuf channels always hold every step. (With png captures the
    /// RGB image costs the recorder little; with other codecs, decoding and
    /// making it PNG is most of its time.)
    pub image_every: u32,
    /// zstd level of chunks (1 keeps up with many actors; higher is smaller).
    pub zstd_level: u32,
    /// Threads that make the viewer images while the writer writes (0: the
    /// writer makes them itself, inline). The files are the same either way;
    /// up to 16 messages per worker wait for their images.
    pub image_workers: usize,
    /// Metadata written into every file (run, config, map...).
    pub metadata: BTreeMap<String, String>,
}

/// The most image workers [`default_image_workers`] picks: the writer's
/// thread and mcap's zstd threads need the rest of the cores.
pub const MAX_DEFAULT_IMAGE_WORKERS: usize = 2;

/// Image workers by default: one per core, at most [`MAX_DEFAULT_IMAGE_WORKERS`].
pub fn default_image_workers() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get).min(MAX_DEFAULT_IMAGE_WORKERS)
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_bytes: 4 << 20,
            rotate_bytes: Some(2 << 30),
            rotate_episodes: None,
            images: Images::All,
            image_every: 1,
            zstd_level: 1,
            image_workers: default_image_workers(),
            metadata: BTreeMap::new(),
        }
    }
}

/// Counts of what a writer wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WriteStats {
    /// Messages written (bus messages, not image messages).
    pub messages: u64,
    /// Their payload bytes.
    pub payload_bytes: u64,
    /// Image messages added.
    pub image_messages: u64,
    /// Files finished.
    pub files: Vec<PathBuf>,
}

struct OpenFile {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    /// The file's length after its last complete chunk (0: nothing readable yet).
    good: u64,
    bytes: u64,
    unflushed: u64,
    episodes: u64,
    counts: BTreeMap<String, u64>,
}

/// Writes bus messages into rotating MCAP files `<dir>/<prefix>-NNNN.mcap`.
pub struct LogWriter {
    dir: PathBuf,
    prefix: String,
    options: WriterOptions,
    open: Option<OpenFile>,
    next_index: u32,
    policy_versions: BTreeSet<u64>,
    stats: WriteStats,
    ended: Option<PathBuf>,
    /// With image workers: messages taken but not yet written, oldest first.
    pending: VecDeque<Pending>,
    pool: Option<ImagePool>,
}

/// A viewer image message: topic, message type, encoded message.
type ImageMessage = (String, &'static str, Vec<u8>);

/// What writing a message needs beside its payload, worked out before it is
/// written (inline or on an image worker).
#[derive(Debug, Default)]
struct Prepared {
    ended_episode: bool,
    policy_version: Option<u64>,
    images: Vec<ImageMessage>,
}

/// A message taken by [`LogWriter::write`] and not yet written.
struct Pending {
    key: String,
    kind: &'static str,
    log_time_ns: u64,
    payload: Arc<Vec<u8>>,
    state: PendingState,
}

enum PendingState {
    Ready(Prepared),
    /// An image worker is on it.
    Working(Receiver<Prepared>),
}

struct ImageJob {
    key: String,
    log_time_ns: u64,
    payload: Arc<Vec<u8>>,
    images: Images,
    image_every: u32,
    done: SyncSender<Prepared>,
}

/// The image workers, behind one bounded job queue.
struct ImagePool {
    jobs: Option<SyncSender<ImageJob>>,
    workers: Vec<std::thread::JoinHandle<()>>,
    /// The most messages in flight (bounds the memory they hold).
    depth: usize,
}

impl ImagePool {
    fn start(n: usize) -> Self {
        // A few messages per worker in flight keep them busy while the writer
        // waits on a chunk's compression; more would only hold memory.
        let depth = n * 16;
        let (tx, rx) = std::sync::mpsc::sync_channel::<ImageJob>(depth);
        let rx = Arc::new(Mutex::new(rx));
        let mut workers = Vec::with_capacity(n);
        for i in 0..n {
            let rx = rx.clone();
            let spawned = std::thread::Builder::new().name(format!("eplog-images-{i}")).spawn(move || {
                loop {
                    // The lock is held only to take a job, never while working.
                    let job = rx.lock().unwrap_or_else(PoisonError::into_inner).recv();
                    let Ok(job) = job else { break };
                    // A frame that panics the codec (a bug) costs its images,
                    // not the worker: the writer sees the job dropped.
                    let prepared = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        prepare(&job.key, CAPTURE, job.log_time_ns, &job.payload, job.images, job.image_every)
                    }));
                    // The writer may have given up on it (abandon): nothing to do.
                    if let Ok(p) = prepared {
                        let _ = job.done.send(p);
                    }
                }
            });
            match spawned {
                Ok(h) => workers.push(h),
                Err(e) => tracing::warn!("cannot start an image worker ({e}): fewer of them"),
            }
        }
        Self { jobs: (!workers.is_empty()).then_some(tx), workers, depth }
    }

    /// Hands `job` to a worker; gives it back when none is left to take it.
    fn submit(&self, job: ImageJob) -> std::result::Result<(), ImageJob> {
        match &self.jobs {
            Some(tx) => tx.send(job).map_err(|e| e.0),
            None => Err(job),
        }
    }
}

impl Drop for ImagePool {
    fn drop(&mut self) {
        // Closing the queue ends each worker once it is done with its job.
        self.jobs = None;
        for h in self.workers.drain(..) {
            let _ = h.join();
        }
    }
}

const CAPTURE: &str = "segdoom.v1.CaptureFrame";

/// Decodes what the writer needs of a message (episode end, policy version)
/// and makes a capture frame's viewer images. A message that does not
/// decode is written as it is, without images.
fn prepare(key: &str, kind: &str, log_time_ns: u64, payload: &[u8], images: Images, image_every: u32) -> Prepared {
    let mut out = Prepared::default();
    match kind {
        CAPTURE => {
            if let Ok(frame) = CaptureFrame::decode(payload) {
                out.ended_episode = frame.episode_end;
                out.policy_version = Some(frame.policy_version);
                if images != Images::None && frame.step.is_multiple_of(image_every.max(1)) {
                    out.images = viewer_images(key, &frame, log_time_ns, images);
                }
            }
        }
        "segdoom.v1.PolicyWeights" => {
            if let Ok(w) = PolicyWeights::decode(payload) {
                out.policy_version = Some(w.version);
            }
        }
        _ => {}
    }
    out
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Io { path: path.to_path_buf(), message: e.to_string() }
}

fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> Error + '_ {
    move |e| Error::Io { path: path.to_path_buf(), message: describe(&e) }
}

/// An error with its sources ("I/O error ...: No space left on device").
fn describe(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !out.ends_with(&text) {
            out = format!("{out}: {text}");
        }
        source = s.source();
    }
    out
}

/// The git revision segdoom was built from.
pub const GIT_REVISION: &str = env!("SEGDOOM_GIT_REVISION");

impl LogWriter {
    /// A writer into `dir` (created if missing); no file opens until the first message.
    pub fn create(dir: &Path, prefix: &str, options: WriterOptions) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
            open: None,
            next_index: 0,
            policy_versions: BTreeSet::new(),
            stats: WriteStats::default(),
            ended: None,
            pending: VecDeque::new(),
            pool: (options.images != Images::None && options.image_workers > 0)
                .then(|| ImagePool::start(options.image_workers)),
            options,
        })
    }

    /// Messages taken by [`LogWriter::write`] whose images are still being
    /// made: written by the next calls, [`LogWriter::drain`] or
    /// [`LogWriter::flush`] (not yet in [`LogWriter::stats`]).
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// What has been written so far.
    pub fn stats(&self) -> &WriteStats {
        &self.stats
    }

    /// The file being written, if one is open.
    pub fn current_path(&self) -> Option<&Path> {
        self.open.as_ref().map(|f| f.path.as_path())
    }

    fn open_file(&mut self) -> Result<&mut OpenFile> {
        if self.open.is_none() {
            let path = loop {
                let p = self.dir.join(format!("{}-{:04}.mcap", self.prefix, self.next_index));
                self.next_index += 1;
                if !p.exists() {
                    break p;
                }
            };
            let file = File::create(&path).map_err(io_err(&path))?;
            let opened = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .compression_level(self.options.zstd_level)
                .chunk_size(None)
                .profile("")
                .library(format!("segdoom {} ({GIT_REVISION})", env!("CARGO_PKG_VERSION")))
                .create(BufWriter::with_capacity(1 << 20, file))
                .and_then(|mut w| w.flush().map(|()| w));
            let writer = match opened {
                Ok(w) => w,
                Err(e) => {
                    // Not even the header fits: no file is better than an empty one.
                    let _ = std::fs::remove_file(&path);
                    return Err(mcap_err(&path)(e));
                }
            };
            // The magic and header are on disk: a reader takes it from here.
            let good = std::fs::metadata(&path).map_or(0, |m| m.len());
            tracing::info!(file = %path.display(), "recording");
            self.open = Some(OpenFile {
                path,
                writer,
                schemas: HashMap::new(),
                channels: HashMap::new(),
                sequence: 0,
                good,
                bytes: 0,
                unflushed: 0,
                episodes: 0,
                counts: BTreeMap::new(),
            });
        }
        self.open.as_mut().ok_or_else(|| Error::Bus("no open file".into()))
    }

    /// Writes one bus message published on `key` at `log_time_ns`.
    /// Keys that carry no segdoom message are an error (the caller counts
    /// and skips them); a capture frame that does not decode is still
    /// written, without its image messages.
    ///
    /// With image workers the message may be written by a later call (see
    /// [`LogWriter::pending`]), so an error (a full disk) may be of an
    /// earlier message; the messages after it stay pending.
    pub fn write(&mut self, key: &str, log_time_ns: u64, payload: &[u8]) -> Result<()> {
        let kind = message_type(key).ok_or_else(|| Error::UnknownKey(key.to_string()))?;
        if self.pool.is_none() {
            let prepared = prepare(key, kind, log_time_ns, payload, self.options.images, self.options.image_every);
            return self.commit(key, kind, log_time_ns, payload, prepared);
        }
        self.take(key, kind, log_time_ns, Arc::new(payload.to_vec()))
    }

    /// [`LogWriter::write`] of a payload the caller owns (no copy for the
    /// image workers).
    pub fn write_vec(&mut self, key: &str, log_time_ns: u64, payload: Vec<u8>) -> Result<()> {
        let kind = message_type(key).ok_or_else(|| Error::UnknownKey(key.to_string()))?;
        if self.pool.is_none() {
            let prepared = prepare(key, kind, log_time_ns, &payload, self.options.images, self.options.image_every);
            return self.commit(key, kind, log_time_ns, &payload, prepared);
        }
        self.take(key, kind, log_time_ns, Arc::new(payload))
    }

    /// Queues a message behind those pending, a capture frame's images on a
    /// worker, and writes whatever is ready at the front of the queue.
    fn take(&mut self, key: &str, kind: &'static str, log_time_ns: u64, payload: Arc<Vec<u8>>) -> Result<()> {
        let (images, image_every) = (self.options.images, self.options.image_every);
        let Some(pool) = &self.pool else {
            let prepared = prepare(key, kind, log_time_ns, &payload, images, image_every);
            return self.commit(key, kind, log_time_ns, &payload, prepared);
        };
        let state = if kind == CAPTURE {
            // A capacity of 1: the worker never waits to hand it over.
            let (done, result) = std::sync::mpsc::sync_channel(1);
            let job =
                ImageJob { key: key.to_string(), log_time_ns, payload: payload.clone(), images, image_every, done };
            match pool.submit(job) {
                Ok(()) => PendingState::Working(result),
                // No worker left (they could not start): made here instead.
                Err(job) => PendingState::Ready(prepare(key, kind, log_time_ns, &job.payload, images, image_every)),
            }
        } else {
            PendingState::Ready(prepare(key, kind, log_time_ns, &payload, images, image_every))
        };
        let depth = pool.depth;
        self.pending.push_back(Pending { key: key.to_string(), kind, log_time_ns, payload, state });
        self.write_ready(depth)
    }

    /// Writes the pending messages in order, waiting for their images until
    /// at most `keep` are left, and then those already ready.
    fn write_ready(&mut self, keep: usize) -> Result<()> {
        loop {
            let wait = self.pending.len() > keep;
            let Some(head) = self.pending.front_mut() else { break };
            let prepared = match &mut head.state {
                PendingState::Ready(p) => std::mem::take(p),
                PendingState::Working(rx) => {
                    let got = if wait { rx.recv().map_err(|_| TryRecvError::Disconnected) } else { rx.try_recv() };
                    match got {
                        Ok(p) => p,
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => {
                            // The worker failed on it (a bug): the message
                            // still goes in, without its images.
                            tracing::warn!(key = head.key, "cannot make the viewer images of a message");
                            prepare(&head.key, head.kind, head.log_time_ns, &head.payload, Images::None, 1)
                        }
                    }
                }
            };
            let Some(Pending { key, kind, log_time_ns, payload, .. }) = self.pending.pop_front() else { break };
            self.commit(&key, kind, log_time_ns, &payload, prepared)?;
        }
        Ok(())
    }

    /// Writes every pending message (waiting for their images).
    pub fn drain(&mut self) -> Result<()> {
        self.write_ready(0)
    }

    /// Writes one message and its images, then rotates or flushes as due.
    fn commit(&mut self, key: &str, kind: &'static str, log_time_ns: u64, payload: &[u8], p: Prepared) -> Result<()> {
        if let Some(v) = p.policy_version {
            self.policy_versions.insert(v);
        }
        let (chunk_bytes, rotate_bytes, rotate_episodes) =
            (self.options.chunk_bytes, self.options.rotate_bytes, self.options.rotate_episodes);
        let file = self.open_file()?;
        let channel = channel_for(file, key, kind)?;
        write_message(file, channel, log_time_ns, payload)?;
        *file.counts.entry(kind.to_string()).or_default() += 1;
        for (topic, schema, data) in &p.images {
            let channel = channel_for(file, topic, schema)?;
            write_message(file, channel, log_time_ns, data)?;
        }
        if p.ended_episode {
            file.episodes += 1;
        }
        let flush = file.unflushed >= chunk_bytes;
        let rotate =
            rotate_bytes.is_some_and(|b| file.bytes >= b) || rotate_episodes.is_some_and(|n| file.episodes >= n);
        self.stats.messages += 1;
        self.stats.payload_bytes += payload.len() as u64;
        self.stats.image_messages += p.images.len() as u64;
        if rotate {
            self.finish_file()?;
        } else if flush {
            self.flush_open()?;
        }
        Ok(())
    }

    /// Writes the pending messages, closes the open chunk and flushes it to
    /// the file.
    pub fn flush(&mut self) -> Result<()> {
        self.drain()?;
        self.flush_open()
    }

    fn flush_open(&mut self) -> Result<()> {
        if let Some(f) = self.open.as_mut() {
            flush_chunk(f)?;
        }
        Ok(())
    }

    /// Ends the open file where its last complete chunk ends, after a write
    /// failed (a full disk): whatever went after it is cut off, so the file
    /// reads to there and no further (without a summary: readers say it
    /// ends early). Returns the file (counted in [`WriteStats::files`]), or
    /// `None` when none was open; a file with nothing readable is removed.
    /// Pending messages are dropped with it: they came after the failure
    /// (count them with [`LogWriter::pending`] first).
    pub fn abandon(&mut self) -> Option<PathBuf> {
        self.pending.clear();
        let f = self.open.take()?;
        Some(self.cut(f))
    }

    fn cut(&mut self, f: OpenFile) -> PathBuf {
        let OpenFile { path, writer, good, .. } = f;
        // Dropping the writer tries to finish the file; whatever that wrote
        // goes with the rest.
        drop(writer);
        self.cut_at(path, good)
    }

    /// The last file a failure ended at its last complete chunk.
    pub fn ended_file(&self) -> Option<&Path> {
        self.ended.as_deref()
    }

    fn cut_at(&mut self, path: PathBuf, good: u64) -> PathBuf {
        let cut = std::fs::OpenOptions::new().write(true).open(&path).and_then(|file| file.set_len(good));
        if let Err(e) = cut {
            tracing::warn!(file = %path.display(), "cannot cut the file back to its last complete chunk: {e}");
        }
        if good == 0 {
            let _ = std::fs::remove_file(&path);
        } else {
            self.stats.files.push(path.clone());
        }
        tracing::warn!(file = %path.display(), bytes = good, "file ended at its last complete chunk");
        self.ended = Some(path.clone());
        path
    }

    fn finish_file(&mut self) -> Result<()> {
        let Some(mut f) = self.open.take() else { return Ok(()) };
        if let Err(e) = self.write_summary(&mut f) {
            self.cut(f);
            return Err(e);
        }
        let OpenFile { path, writer, good, episodes, .. } = f;
        // The summary may still sit in the buffer: flushed here, where an
        // error (a full disk) is seen, not on drop, where it would be lost.
        if let Err(e) = writer.into_inner().flush() {
            let e = io_err(&path)(e);
            self.cut_at(path, good);
            return Err(e);
        }
        tracing::info!(file = %path.display(), episodes, "finished");
        self.stats.files.push(path);
        Ok(())
    }

    /// The last chunk, the `segdoom` metadata, the summary and the footer.
    fn write_summary(&self, f: &mut OpenFile) -> Result<()> {
        flush_chunk(f)?;
        let mut metadata = self.options.metadata.clone();
        metadata.insert("git_revision".into(), GIT_REVISION.into());
        metadata.insert(
            "policy_versions".into(),
            self.policy_versions.iter().map(u64::to_string).collect::<Vec<_>>().join(","),
        );
        metadata.insert("episodes_finished".into(), f.episodes.to_string());
        for (kind, n) in &f.counts {
            metadata.insert(format!("messages.{kind}"), n.to_string());
        }
        f.writer
            .write_metadata(&mcap::records::Metadata { name: "segdoom".into(), metadata })
            .map_err(mcap_err(&f.path))?;
        f.writer.finish().map_err(mcap_err(&f.path))?;
        Ok(())
    }

    /// Writes the pending messages and finishes the open file (summary,
    /// metadata, footer), if one is open; the next message opens a new one.
    /// A failure to finish ends the file at its last complete chunk
    /// ([`LogWriter::abandon`]); one to write a pending message is returned
    /// with the file still open (abandon it).
    pub fn close(&mut self) -> Result<()> {
        self.drain()?;
        self.finish_file()
    }

    /// Writes the pending messages, finishes the open file (summary,
    /// metadata, footer) and returns the stats. A failure ends the file at
    /// its last complete chunk.
    pub fn finish(mut self) -> Result<WriteStats> {
        if let Err(e) = self.drain() {
            self.abandon();
            return Err(e);
        }
        self.finish_file()?;
        Ok(std::mem::take(&mut self.stats))
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        // Dropped without finish: what was taken still goes in, as it would
        // have when written inline (the open file's writer then finishes it
        // as it is dropped).
        if let Err(e) = self.drain() {
            tracing::warn!("messages lost as the writer was dropped: {e}");
        }
    }
}

/// Closes the open chunk, flushes it, and notes where the file's complete
/// chunks end.
fn flush_chunk(f: &mut OpenFile) -> Result<()> {
    f.writer.flush().map_err(mcap_err(&f.path))?;
    f.unflushed = 0;
    f.good = std::fs::metadata(&f.path).map_err(io_err(&f.path))?.len();
    Ok(())
}

fn channel_for(file: &mut OpenFile, topic: &str, kind: &'static str) -> Result<u16> {
    if let Some(&id) = file.channels.get(topic) {
        return Ok(id);
    }
    let schema = match file.schemas.get(kind) {
        Some(&id) => id,
        None => {
            let data = match kind {
                "foxglove.RawImage" => segdoom_proto::FOXGLOVE_RAW_IMAGE_DESCRIPTOR_SET,
                "foxglove.CompressedImage" => segdoom_proto::FOXGLOVE_COMPRESSED_IMAGE_DESCRIPTOR_SET,
                _ => segdoom_proto::FILE_DESCRIPTOR_SET,
            };
            let id = file.writer.add_schema(kind, "protobuf", data).map_err(mcap_err(&file.path))?;
            file.schemas.insert(kind, id);
            id
        }
    };
    let id = file.writer.add_channel(schema, topic, "protobuf", &BTreeMap::new()).map_err(mcap_err(&file.path))?;
    file.channels.insert(topic.to_string(), id);
    Ok(id)
}

fn write_message(file: &mut OpenFile, channel: u16, log_time: u64, data: &[u8]) -> Result<()> {
    let header =
        mcap::records::MessageHeader { channel_id: channel, sequence: file.sequence, log_time, publish_time: log_time };
    file.sequence = file.sequence.wrapping_add(1);
    file.writer.write_to_known_channel(&header, data).map_err(mcap_err(&file.path))?;
    file.bytes += data.len() as u64;
    file.unflushed += data.len() as u64;
    Ok(())
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp { seconds: (ns / 1_000_000_000) as i64, nanos: (ns % 1_000_000_000) as i32 }
}

/// Decodes one frame of a capture (RGB or mask) into its raw bytes.
pub fn decode_frame(frame: &EncodedFrame) -> Result<Vec<u8>> {
    let err = |e: segdoom_codec::CodecError| Error::Codec(e.to_string());
    let n = segdoom_codec::checked_frame_bytes(frame.height, frame.width, frame.channels).map_err(err)?;
    let mut out = vec![0; n];
    segdoom_codec::decode_frame(frame, &mut out).map_err(err)?;
    Ok(out)
}

fn viewer_images(key: &str, frame: &CaptureFrame, log_time: u64, images: Images) -> Vec<ImageMessage> {
    let (rgb_topic, ss_topic) = image_topics(key);
    let mut out = Vec::new();
    let frame_id = format!("env{}", frame.env_index);
    if images == Images::All
        && let Some(rgb) = &frame.rgb
        && let Some(png) = rgb_png(rgb)
    {
        let msg = CompressedImage {
            timestamp: Some(timestamp(log_time)),
            frame_id: frame_id.clone(),
            data: png,
            format: "png".into(),
        };
        out.push((rgb_topic, "foxglove.CompressedImage", msg.encode_to_vec()));
    }
    if let Some(ss) = &frame.ss
        && let Ok(mask) = decode_frame(ss)
        && let Ok(png) = palette::mask_png(&mask, ss.width, ss.height)
    {
        let msg =
            CompressedImage { timestamp: Some(timestamp(log_time)), frame_id, data: png.into(), format: "png".into() };
        out.push((ss_topic, "foxglove.CompressedImage", msg.encode_to_vec()));
    }
    out
}

/// A capture's RGB frame as PNG bytes for its viewer channel: a `png` frame
/// as it is, when it is a whole PNG of the frame's size by its structure and
/// checksums (not decoded: writing its bytes unchanged is what lets the
/// recorder keep up with many actors, see `segdoom bench recorder`); any
/// other codec decoded and made PNG. A frame that fails gets no image.
fn rgb_png(rgb: &EncodedFrame) -> Option<segdoom_proto::Bytes> {
    // A shape past the codecs' limit gets no image, whatever the codec (a
    // viewer would inflate it).
    if rgb.channels != 3 || segdoom_codec::checked_frame_bytes(rgb.height, rgb.width, 3).is_err() {
        return None;
    }
    if FrameKind::of(rgb).ok()? == FrameKind::Image(ImageCodec::Png) {
        return segdoom_codec::image::png_is_whole(&rgb.data, rgb.width, rgb.height).then(|| rgb.data.clone());
    }
    let pixels = decode_frame(rgb).ok()?;
    let mut png = Vec::new();
    ImageCodec::Png.encode(&pixels, rgb.height, rgb.width, 3, &mut png).ok()?;
    Some(png.into())
}

/// Writes every `every`-th capture frame of `logs` that has RGB and a mask
/// into one MCAP file at `out` (a segmentation dataset, `sources` named in
/// its metadata); returns (frames kept, frames with both).
pub fn dataset(logs: &[crate::read::LogFile], sources: &[PathBuf], every: u64, out: &Path) -> Result<(u64, u64)> {
    let every = every.max(1);
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut metadata = BTreeMap::new();
    metadata.insert("dataset".into(), "segmentation: CaptureFrame rgb + ss (ground truth)".into());
    metadata.insert("sources".into(), sources.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(","));
    let options = WriterOptions { images: Images::None, rotate_bytes: None, metadata, ..WriterOptions::default() };
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| Error::Io { path, message: e.to_string() }
    };
    // Written beside `out`, renamed into place whole.
    let tmp = tempfile::tempdir_in(dir).map_err(io(dir))?;
    let mut writer = LogWriter::create(tmp.path(), "dataset", options)?;
    let (mut kept, mut seen) = (0u64, 0u64);
    for l in logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            let f = m.decode::<CaptureFrame>()?;
            if f.rgb.is_none() || f.ss.is_none() {
                continue;
            }
            seen += 1;
            if (seen - 1) % every == 0 {
                writer.write(&m.topic, m.log_time, &m.data)?;
                kept += 1;
            }
        }
    }
    if kept == 0 {
        return Err(Error::Io {
            path: out.to_path_buf(),
            message: "no capture frames with RGB and masks in the recording".into(),
        });
    }
    let stats = writer.finish()?;
    let Some(written) = stats.files.first() else {
        return Err(Error::Io { path: out.to_path_buf(), message: "no file written".into() });
    };
    std::fs::rename(written, out).map_err(io(out))?;
    Ok((kept, seen))
}

#[cfg(test)]
mod tests {
    use segdoom_codec::{MaskCodec, MaskShape, encode_image, encode_mask};

    use super::*;
    use crate::read::LogFile;

    fn frame(step: u32) -> Vec<u8> {
        let mask = [0u8, 1, 11, 12, 1, 0];
        CaptureFrame {
            step,
            episode_end: step == 7,
            rgb: Some(encode_image(ImageCodec::Lz4, &[7u8; 18], 2, 3, 3).unwrap()),
            ss: Some(encode_mask(MaskCodec::DEFAULT, &mask, MaskShape::new(2, 3), 13).unwrap()),
            ..CaptureFrame::default()
        }
        .encode_to_vec()
    }

    /// The viewer image of a `png` capture is its bytes unchanged; other
    /// codecs are made PNG of the same pixels; a `png` frame whose header is
    /// not a PNG of its size gets no viewer image (its capture is kept).
    #[test]
    fn png_captures_are_their_own_viewer_image() {
        let pixels: Vec<u8> = (0..4 * 6 * 3).map(|i| (i % 5 * 40) as u8).collect();
        let png = encode_image(ImageCodec::Png, &pixels, 4, 6, 3).unwrap();
        assert_eq!(rgb_png(&png).as_deref(), Some(&png.data[..]));
        let lz4 = encode_image(ImageCodec::Lz4Planar, &pixels, 4, 6, 3).unwrap();
        let made = rgb_png(&lz4).unwrap();
        let mut back = vec![0; pixels.len()];
        ImageCodec::Png.decode(&made, 4, 6, 3, &mut back).unwrap();
        assert_eq!(back, pixels);
        let wrong_size = EncodedFrame { height: 5, ..png.clone() };
        assert!(rgb_png(&wrong_size).is_none());
        let not_png = EncodedFrame { data: vec![0; 64].into(), ..png.clone() };
        assert!(rgb_png(&not_png).is_none());
        for len in [20, 40, png.data.len() - 1] {
            let cut = EncodedFrame { data: png.data.slice(..len), ..png.clone() };
            assert!(rgb_png(&cut).is_none(), "cut at {len}");
        }
        let huge = EncodedFrame { height: u32::MAX, ..png.clone() };
        assert!(rgb_png(&huge).is_none(), "a shape past the codecs' limit");
    }

    #[test]
    fn image_channels_follow_image_every_and_rotation_cuts_files() {
        let dir = tempfile::tempdir().unwrap();
        let options = WriterOptions { image_every: 4, rotate_episodes: Some(1), ..WriterOptions::default() };
        let mut w = LogWriter::create(dir.path(), "t", options).unwrap();
        for step in 0..8 {
            w.write("segdoom/r/capture/a", u64::from(step), &frame(step)).unwrap();
        }
        // The episode ended at step 7: that file is finished (once its images
        // are made), the next one opens on demand.
        w.drain().unwrap();
        assert!(w.current_path().is_none());
        w.write("segdoom/r/capture/a", 9, &frame(0)).unwrap();
        assert!(matches!(w.write("segdoom/r/nothing", 10, b""), Err(Error::UnknownKey(_))));
        let stats = w.finish().unwrap();
        assert_eq!(stats.files.len(), 2);
        let first = LogFile::open(&stats.files[0]).unwrap();
        assert_eq!(first.of_type("segdoom.v1.CaptureFrame").count(), 8);
        assert_eq!(first.of_type("foxglove.CompressedImage").count(), 4, "rgb and ss of steps 0 and 4");
        assert_eq!(first.metadata.get("episodes_finished").map(String::as_str), Some("1"));
    }

    #[test]
    fn an_abandoned_file_reads_to_its_last_complete_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = LogWriter::create(dir.path(), "t", WriterOptions::default()).unwrap();
        for step in 0..3 {
            w.write("segdoom/r/capture/a", u64::from(step), &frame(step)).unwrap();
        }
        w.flush().unwrap();
        // Half a chunk after the last flush, some of it on disk already.
        for step in 3..6 {
            w.write("segdoom/r/capture/a", u64::from(step), &frame(step)).unwrap();
        }
        let path = w.abandon().unwrap();
        assert_eq!(w.ended_file(), Some(path.as_path()));
        assert!(w.abandon().is_none(), "nothing open any more");
        let log = LogFile::open(&path).unwrap();
        assert!(log.truncated.is_some(), "cut off: no summary");
        let steps: Vec<u32> =
            log.of_type("segdoom.v1.CaptureFrame").map(|m| m.decode::<CaptureFrame>().unwrap().step).collect();
        assert_eq!(steps, [0, 1, 2]);
        // The next message opens a new file; finishing it works as ever.
        w.write("segdoom/r/capture/a", 9, &frame(9)).unwrap();
        let stats = w.finish().unwrap();
        assert_eq!(stats.files.len(), 2);
        assert!(LogFile::open(&stats.files[1]).unwrap().truncated.is_none(), "a finished file is whole");
    }
}
