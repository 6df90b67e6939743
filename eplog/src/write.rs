//! The MCAP writer of episode logs.
//!
//! - one channel per key expression, topic = key, `protobuf` message encoding,
//!   schema = the `segdoom.v1` `FileDescriptorSet` under the message's full name;
//! - beside each capture channel, `<key>/rgb` (`foxglove.RawImage`, rgb8) and
//!   `<key>/ss` (`foxglove.CompressedImage`, a palette PNG of the mask);
//! - zstd chunks, each closed and flushed to the file once it holds
//!   `chunk_bytes` (or when [`LogWriter::flush`] is called), so a `kill -9`
//!   loses at most the open chunk;
//! - a write that fails (a full disk) ends the file where its last complete
//!   chunk ends: it is cut back to that length, so it reads to there (see
//!   [`crate::read`]) with nothing half-written after it
//!   ([`LogWriter::abandon`]);
//! - files rotate after `rotate_bytes` or `rotate_episodes` finished episodes;
//! - metadata `segdoom` (run, config, map, git revision, policy versions seen,
//!   message counts) is written when a file is finished.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use prost::Message;
use segdoom_proto::foxglove::{CompressedImage, RawImage};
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
    /// The images cost most of the recorder's time; the protobuf channels
    /// always hold every step.
    pub image_every: u32,
    /// zstd level of chunks (1 keeps up with many actors; higher is smaller).
    pub zstd_level: u32,
    /// Metadata written into every file (run, config, map...).
    pub metadata: BTreeMap<String, String>,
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
            options,
            open: None,
            next_index: 0,
            policy_versions: BTreeSet::new(),
            stats: WriteStats::default(),
            ended: None,
        })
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
    pub fn write(&mut self, key: &str, log_time_ns: u64, payload: &[u8]) -> Result<()> {
        let kind = message_type(key).ok_or_else(|| Error::UnknownKey(key.to_string()))?;
        let images = self.options.images;
        let mut ended_episode = false;
        let mut image_msgs: Vec<(String, &'static str, Vec<u8>)> = Vec::new();
        match kind {
            "segdoom.v1.CaptureFrame" => {
                if let Ok(frame) = CaptureFrame::decode(payload) {
                    ended_episode = frame.episode_end;
                    self.policy_versions.insert(frame.policy_version);
                    if images != Images::None && frame.step.is_multiple_of(self.options.image_every.max(1)) {
                        image_msgs = viewer_images(key, &frame, log_time_ns, images);
                    }
                }
            }
            "segdoom.v1.PolicyWeights" => {
                if let Ok(w) = PolicyWeights::decode(payload) {
                    self.policy_versions.insert(w.version);
                }
            }
            _ => {}
        }
        let (chunk_bytes, rotate_bytes, rotate_episodes) =
            (self.options.chunk_bytes, self.options.rotate_bytes, self.options.rotate_episodes);
        let file = self.open_file()?;
        let channel = channel_for(file, key, kind)?;
        write_message(file, channel, log_time_ns, payload)?;
        *file.counts.entry(kind.to_string()).or_default() += 1;
        for (topic, schema, data) in &image_msgs {
            let channel = channel_for(file, topic, schema)?;
            write_message(file, channel, log_time_ns, data)?;
        }
        if ended_episode {
            file.episodes += 1;
        }
        let flush = file.unflushed >= chunk_bytes;
        let rotate =
            rotate_bytes.is_some_and(|b| file.bytes >= b) || rotate_episodes.is_some_and(|n| file.episodes >= n);
        self.stats.messages += 1;
        self.stats.payload_bytes += payload.len() as u64;
        self.stats.image_messages += image_msgs.len() as u64;
        if rotate {
            self.finish_file()?;
        } else if flush {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the open chunk and flushes it to the file.
    pub fn flush(&mut self) -> Result<()> {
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
    pub fn abandon(&mut self) -> Option<PathBuf> {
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

    /// Finishes the open file (summary, metadata, footer), if one is open;
    /// the next message opens a new one. A failure ends the file at its last
    /// complete chunk ([`LogWriter::abandon`]).
    pub fn close(&mut self) -> Result<()> {
        self.finish_file()
    }

    /// Finishes the open file (summary, metadata, footer) and returns the stats.
    pub fn finish(mut self) -> Result<WriteStats> {
        self.finish_file()?;
        Ok(std::mem::take(&mut self.stats))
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

fn viewer_images(
    key: &str,
    frame: &CaptureFrame,
    log_time: u64,
    images: Images,
) -> Vec<(String, &'static str, Vec<u8>)> {
    let (rgb_topic, ss_topic) = image_topics(key);
    let mut out = Vec::new();
    let frame_id = format!("env{}", frame.env_index);
    if images == Images::All
        && let Some(rgb) = &frame.rgb
        && let Ok(bytes) = decode_frame(rgb)
    {
        let msg = RawImage {
            timestamp: Some(timestamp(log_time)),
            frame_id: frame_id.clone(),
            width: rgb.width,
            height: rgb.height,
            encoding: "rgb8".into(),
            step: rgb.width * 3,
            data: bytes.into(),
        };
        out.push((rgb_topic, "foxglove.RawImage", msg.encode_to_vec()));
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
    use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};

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

    #[test]
    fn image_channels_follow_image_every_and_rotation_cuts_files() {
        let dir = tempfile::tempdir().unwrap();
        let options = WriterOptions { image_every: 4, rotate_episodes: Some(1), ..WriterOptions::default() };
        let mut w = LogWriter::create(dir.path(), "t", options).unwrap();
        for step in 0..8 {
            w.write("segdoom/r/capture/a", u64::from(step), &frame(step)).unwrap();
        }
        // The episode ended at step 7: that file is finished, the next one opens on demand.
        assert!(w.current_path().is_none());
        w.write("segdoom/r/capture/a", 9, &frame(0)).unwrap();
        assert!(matches!(w.write("segdoom/r/nothing", 10, b""), Err(Error::UnknownKey(_))));
        let stats = w.finish().unwrap();
        assert_eq!(stats.files.len(), 2);
        let first = LogFile::open(&stats.files[0]).unwrap();
        assert_eq!(first.of_type("segdoom.v1.CaptureFrame").count(), 8);
        assert_eq!(first.of_type("foxglove.RawImage").count(), 2, "steps 0 and 4");
        assert_eq!(first.of_type("foxglove.CompressedImage").count(), 2);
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
