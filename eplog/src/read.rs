//! Reading episode logs back.
//!
//! A file is read linearly, so a file cut off by a crash or a full disk (no
//! summary, no footer, a half-written chunk, or nothing after its last
//! complete chunk) still yields every message of its complete chunks, with a
//! warning, and [`LogFile::truncated`] says why. Anything that is not a segdoom log gets an error
//! naming the file: not MCAP, a channel without a schema, a schema that is not
//! protobuf, or a message type segdoom does not know.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The MCAP magic every file starts with.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The message types a segdoom log may hold.
pub const KNOWN_TYPES: [&str; 7] = [
    "segdoom.v1.RolloutChunk",
    "segdoom.v1.PolicyWeights",
    "segdoom.v1.EpisodeSummary",
    "segdoom.v1.CaptureFrame",
    "segdoom.v1.ComponentStats",
    "foxglove.RawImage",
    "foxglove.CompressedImage",
];

/// One message of a log.
#[derive(Debug, Clone)]
pub struct LogMessage {
    /// The key it was published on (or an image topic).
    pub topic: String,
    /// Its full protobuf type name.
    pub message_type: String,
    /// When the recorder received it (ns since the Unix epoch).
    pub log_time: u64,
    /// The encoded message.
    pub data: Vec<u8>,
}

impl LogMessage {
    /// Decodes the message as `M`.
    pub fn decode<M: prost::Message + Default>(&self) -> Result<M> {
        Ok(segdoom_proto::decode::<M>(&self.data)?)
    }
}

/// A whole log file read into memory.
#[derive(Debug)]
pub struct LogFile {
    /// The file.
    pub path: PathBuf,
    /// Its messages in file order.
    pub messages: Vec<LogMessage>,
    /// The `segdoom` metadata record (absent in a truncated file).
    pub metadata: BTreeMap<String, String>,
    /// Set when the file ended early: what was wrong.
    pub truncated: Option<String>,
}

impl LogFile {
    /// Reads `path`, keeping every message up to the last complete chunk.
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.to_path_buf(), message: e.to_string() })?;
        Self::parse(path, &bytes)
    }

    /// Reads a log from `bytes` (`path` names it in errors).
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self> {
        let format = |message: String| Error::Format { path: path.to_path_buf(), message };
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            let head: String = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
            return Err(Error::NotMcap {
                path: path.to_path_buf(),
                message: format!("it starts with {head:?}, MCAP files start with 894d434150300d0a"),
            });
        }
        let mut messages = Vec::new();
        let mut truncated = None;
        let stream =
            mcap::MessageStream::new_with_options(bytes, enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic))
                .map_err(|e| format(e.to_string()))?;
        for m in stream {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    truncated = Some(e.to_string());
                    break;
                }
            };
            let Some(schema) = m.channel.schema.as_ref() else {
                return Err(format(format!("channel {:?} has no schema: not written by segdoom", m.channel.topic)));
            };
            if schema.encoding != "protobuf" || m.channel.message_encoding != "protobuf" {
                return Err(format(format!(
                    "channel {:?} is {:?} with a {:?} schema; segdoom logs are protobuf",
                    m.channel.topic, m.channel.message_encoding, schema.encoding
                )));
            }
            if !KNOWN_TYPES.contains(&schema.name.as_str()) {
                return Err(format(format!(
                    "channel {:?} carries {:?}, which is no segdoom message type",
                    m.channel.topic, schema.name
                )));
            }
            messages.push(LogMessage {
                topic: m.channel.topic.clone(),
                message_type: schema.name.clone(),
                log_time: m.log_time,
                data: match m.data {
                    Cow::Borrowed(b) => b.to_vec(),
                    Cow::Owned(v) => v,
                },
            });
        }
        // A finished file ends with its footer and the magic; one that
        // stops at a record boundary (a failed write cut back to its last
        // complete chunk, or a kill right after a flush) reads without an
        // error, but it is cut off all the same.
        if truncated.is_none() && !bytes[MAGIC.len()..].ends_with(MAGIC) {
            truncated = Some("no summary or footer after its last complete chunk".into());
        }
        if let Some(why) = &truncated {
            tracing::warn!(
                file = %path.display(),
                messages = messages.len(),
                "the file ends early ({why}): read up to its last complete chunk"
            );
        }
        let metadata = if truncated.is_none() { read_metadata(bytes) } else { BTreeMap::new() };
        Ok(Self { path: path.to_path_buf(), messages, metadata, truncated })
    }

    /// The messages of one type.
    pub fn of_type<'a>(&'a self, message_type: &'a str) -> impl Iterator<Item = &'a LogMessage> + 'a {
        self.messages.iter().filter(move |m| m.message_type == message_type)
    }
}

/// The `segdoom` metadata record of a complete file.
fn read_metadata(bytes: &[u8]) -> BTreeMap<String, String> {
    let Ok(Some(summary)) = mcap::Summary::read(bytes) else { return BTreeMap::new() };
    for index in &summary.metadata_indexes {
        if index.name == "segdoom"
            && let Ok(m) = mcap::read::metadata(bytes, index)
        {
            return m.metadata;
        }
    }
    BTreeMap::new()
}

/// Reads several files in order (a rotated recording).
pub fn open_all(paths: &[PathBuf]) -> Result<Vec<LogFile>> {
    paths.iter().map(|p| LogFile::open(p)).collect()
}
