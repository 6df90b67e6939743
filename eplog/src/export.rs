//! Segmentation datasets in formats other tools read without segdoom: the
//! Pascal VOC layout (palette PNG masks whose pixel values are the class
//! ids; the RGB frames lossless, as PNG, under `JPEGImages/`, so a reader
//! that assumes `.jpg` names, such as torchvision's `VOCSegmentation`, needs
//! that extension changed) and numpy `.npz` files, one per episode. The MCAP
//! dataset ([`crate::write::dataset`]) keeps the frames in their wire
//! encoding; these decode them.
//!
//! Both pick frames as the MCAP dataset does (every `every`-th capture frame
//! holding RGB and a mask, in file order), write into a temporary directory
//! beside the output and move it into place whole, and add a `classes.json`
//! naming the 13 classes (DESIGN.md section 5) with their mask colours
//! ([`crate::palette`]).

use std::collections::{BTreeMap, HashSet};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use segdoom_common::classes::CLASS_NAMES;
use segdoom_proto::v1::{CaptureFrame, EncodedFrame};

use crate::palette::CLASS_COLOURS;
use crate::read::LogFile;
use crate::write::decode_frame;
use crate::{Error, Result};

/// Consecutive frames that go to the same side of the VOC train/val split,
/// the block `segdoom segmenter train` splits by (frames a step apart are
/// near copies, so single-frame splits would leak the training set into
/// validation).
pub const SPLIT_BLOCK: usize = 50;

/// What an export wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Exported {
    /// Frames written.
    pub frames: u64,
    /// Capture frames with RGB and a mask in the recording.
    pub seen: u64,
    /// Episodes the frames come from.
    pub episodes: usize,
    /// Frames in the training list (VOC; every frame for npz).
    pub train: usize,
    /// Frames in the validation list (VOC; 0 for npz).
    pub val: usize,
}

/// (actor, env, episode): one episode of one environment.
type EpisodeKey = (String, u32, u64);

/// A kept frame: its capture message and where its episode is.
struct Kept {
    frame: CaptureFrame,
    rgb: EncodedFrame,
    ss: EncodedFrame,
}

impl Kept {
    fn episode(&self) -> EpisodeKey {
        (self.frame.actor_id.clone(), self.frame.env_index, self.frame.episode)
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// Every `every`-th capture frame with RGB and a mask, in file order, grouped
/// by episode (episodes in order of their first kept frame, frames in file
/// order within each); and how many such frames there were.
fn select(logs: &[LogFile], every: u64, out: &Path) -> Result<(Vec<Vec<Kept>>, u64)> {
    let every = every.max(1);
    let mut order: Vec<EpisodeKey> = Vec::new();
    let mut episodes: BTreeMap<EpisodeKey, Vec<Kept>> = BTreeMap::new();
    let mut seen = 0u64;
    for l in logs {
        for m in l.of_type("segdoom.v1.CaptureFrame") {
            let mut f = m.decode::<CaptureFrame>()?;
            let (Some(rgb), Some(ss)) = (f.rgb.take(), f.ss.take()) else { continue };
            seen += 1;
            if !(seen - 1).is_multiple_of(every) {
                continue;
            }
            let shape = |e: &EncodedFrame| (e.height, e.width, e.channels);
            if rgb.channels != 3 || ss.channels != 1 || (rgb.height, rgb.width) != (ss.height, ss.width) {
                return Err(Error::Format {
                    path: l.path.clone(),
                    message: format!(
                        "capture frame of actor {} env {} episode {} step {}: RGB {:?} and mask {:?} (height, width, \
                         channels) do not pair (need H x W x 3 and H x W x 1)",
                        f.actor_id,
                        f.env_index,
                        f.episode,
                        f.step,
                        shape(&rgb),
                        shape(&ss)
                    ),
                });
            }
            let kept = Kept { frame: f, rgb, ss };
            let key = kept.episode();
            let list = episodes.entry(key.clone()).or_default();
            if list.is_empty() {
                order.push(key);
            }
            list.push(kept);
        }
    }
    if episodes.is_empty() {
        return Err(Error::Io {
            path: out.to_path_buf(),
            message: "no capture frames with RGB and masks in the recording".into(),
        });
    }
    let grouped = order.iter().filter_map(|k| episodes.remove(k)).collect();
    Ok((grouped, seen))
}

/// `name` with everything but ASCII letters, digits, `-` and `.` replaced by
/// `_`, so an actor id always makes a plain file name.
fn file_part(name: &str) -> String {
    let s: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' }).collect();
    if s.is_empty() || s.starts_with('.') { format!("_{s}") } else { s }
}

/// A CSV field, quoted when it needs to be.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

/// Writes into a fresh directory beside `out`, then moves it to `out` whole
/// (an existing empty directory is replaced; anything else there is an error,
/// so an export never mixes with older files).
fn into_place(out: &Path, fill: impl FnOnce(&Path) -> Result<Exported>) -> Result<Exported> {
    if out.exists() {
        let empty = out.is_dir() && std::fs::read_dir(out).map_err(io_err(out))?.next().is_none();
        if !empty {
            return Err(Error::Io {
                path: out.to_path_buf(),
                message: "already exists and is not an empty directory: choose a new --out or remove it".into(),
            });
        }
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = tempfile::Builder::new().prefix(".segdoom-dataset-").tempdir_in(parent).map_err(io_err(parent))?;
    let done = fill(tmp.path())?;
    if out.exists() {
        std::fs::remove_dir(out).map_err(io_err(out))?;
    }
    std::fs::rename(tmp.path(), out).map_err(io_err(out))?;
    Ok(done)
}

/// `classes.json`: the class ids, names and mask colours, and what the
/// directory holds.
fn write_classes(dir: &Path, format: &str, sources: &[PathBuf], done: &Exported) -> Result<()> {
    let classes: Vec<_> = CLASS_NAMES
        .iter()
        .zip(CLASS_COLOURS)
        .enumerate()
        .map(|(id, (name, colour))| serde_json::json!({ "id": id, "name": name, "colour": colour }))
        .collect();
    let body = serde_json::json!({
        "format": format,
        "num_classes": CLASS_NAMES.len(),
        "classes": classes,
        "frames": done.frames,
        "episodes": done.episodes,
        "train": done.train,
        "val": done.val,
        "sources": sources.iter().map(|s| s.display().to_string()).collect::<Vec<_>>(),
    });
    let path = dir.join("classes.json");
    let text = serde_json::to_string_pretty(&body)
        .map_err(|e| Error::Io { path: path.clone(), message: format!("cannot serialise: {e}") })?;
    std::fs::write(&path, text + "\n").map_err(io_err(&path))
}

/// Whether block `b` of a split into `blocks` blocks is held out, for
/// `val_fraction` of them: evenly spaced (deterministic, no seed), at least
/// one when there are two blocks or more, never all.
fn held_out(b: usize, blocks: usize, val_fraction: f64) -> bool {
    if val_fraction <= 0.0 || blocks < 2 {
        return false;
    }
    let cut = |i: usize| (i as f64 * val_fraction).floor() as usize;
    if cut(blocks) == 0 {
        // Too few blocks for the fraction to reach one: hold out the last.
        return b == blocks - 1;
    }
    cut(b + 1) > cut(b) && cut(b + 1) < blocks
}

/// Writes the Pascal VOC layout into the directory `out` (created; it must
/// not exist or be empty): `JPEGImages/<name>.png` (RGB),
/// `SegmentationClass/<name>.png` (8-bit palette PNGs whose pixel values are
/// the class ids and whose palette is [`CLASS_COLOURS`]),
/// `ImageSets/Segmentation/{train,val,trainval}.txt`, `frames.csv` (each
/// name's split, actor, env, episode, step, action and reward) and
/// `classes.json`. The split holds out `val_fraction` of the blocks of
/// [`SPLIT_BLOCK`] consecutive frames of an episode (the thesis held out 10 %).
pub fn voc(logs: &[LogFile], sources: &[PathBuf], every: u64, val_fraction: f64, out: &Path) -> Result<Exported> {
    if !(0.0..0.9).contains(&val_fraction) {
        return Err(Error::Io {
            path: out.to_path_buf(),
            message: format!("val fraction {val_fraction}: hold out at least 0 and less than 0.9 (thesis: 0.1)"),
        });
    }
    let (episodes, seen) = select(logs, every, out)?;
    into_place(out, |dir| {
        let images = dir.join("JPEGImages");
        let masks = dir.join("SegmentationClass");
        let sets = dir.join("ImageSets").join("Segmentation");
        for d in [&images, &masks, &sets] {
            std::fs::create_dir_all(d).map_err(io_err(d))?;
        }
        // Frames of one episode stay together so split blocks are
        // consecutive steps.
        let frames: Vec<&Kept> = episodes.iter().flatten().collect();
        let blocks = frames.len().div_ceil(SPLIT_BLOCK);
        let mut names = HashSet::new();
        let (mut train, mut val) = (String::new(), String::new());
        let mut csv = String::from("name,split,actor,env,episode,step,action,reward\n");
        let mut done = Exported { seen, episodes: episodes.len(), ..Exported::default() };
        for (i, k) in frames.iter().enumerate() {
            let f = &k.frame;
            let base = format!("{}_env{}_ep{:04}_step{:05}", file_part(&f.actor_id), f.env_index, f.episode, f.step);
            // Two recordings of the same actor id can repeat a frame's
            // coordinates: keep both, under distinct names.
            let mut name = base.clone();
            let mut n = 1;
            while !names.insert(name.clone()) {
                n += 1;
                name = format!("{base}_{n}");
            }
            let (w, h) = (k.rgb.width, k.rgb.height);
            let png_err = |what: &str, e: png::EncodingError| Error::Io {
                path: dir.join(format!("{what}/{name}.png")),
                message: format!("cannot encode the PNG: {e}"),
            };
            let rgb = crate::palette::rgb_png(&decode_frame(&k.rgb)?, w, h).map_err(|e| png_err("JPEGImages", e))?;
            let mask =
                crate::palette::mask_png(&decode_frame(&k.ss)?, w, h).map_err(|e| png_err("SegmentationClass", e))?;
            let rgb_path = images.join(format!("{name}.png"));
            std::fs::write(&rgb_path, rgb).map_err(io_err(&rgb_path))?;
            let mask_path = masks.join(format!("{name}.png"));
            std::fs::write(&mask_path, mask).map_err(io_err(&mask_path))?;
            let is_val = held_out(i / SPLIT_BLOCK, blocks, val_fraction);
            let list = if is_val { &mut val } else { &mut train };
            list.push_str(&name);
            list.push('\n');
            if is_val {
                done.val += 1;
            } else {
                done.train += 1;
            }
            csv.push_str(&format!(
                "{name},{},{},{},{},{},{},{}\n",
                if is_val { "val" } else { "train" },
                csv_field(&f.actor_id),
                f.env_index,
                f.episode,
                f.step,
                f.action,
                f.reward
            ));
            done.frames += 1;
        }
        let trainval = format!("{train}{val}");
        for (file, text) in [("train.txt", &train), ("val.txt", &val), ("trainval.txt", &trainval)] {
            let p = sets.join(file);
            std::fs::write(&p, text).map_err(io_err(&p))?;
        }
        let p = dir.join("frames.csv");
        std::fs::write(&p, csv).map_err(io_err(&p))?;
        write_classes(dir, "voc", sources, &done)?;
        Ok(done)
    })
}

/// Writes one `.npz` per episode into the directory `out` (created; it must
/// not exist or be empty), `<actor>_env<E>_ep<NNNN>.npz` holding `rgb`
/// (N x H x W x 3 uint8), `ss` (N x H x W uint8 class ids), `step`, `action`
/// (uint32) and `reward` (float32) of its kept frames in order, plus
/// `episodes.csv` (file, actor, env, episode, frames) and `classes.json`.
/// Entries are stored uncompressed, as `numpy.savez` writes them.
pub fn npz(logs: &[LogFile], sources: &[PathBuf], every: u64, out: &Path) -> Result<Exported> {
    let (episodes, seen) = select(logs, every, out)?;
    into_place(out, |dir| {
        let mut done = Exported { seen, episodes: episodes.len(), ..Exported::default() };
        let mut csv = String::from("file,actor,env,episode,frames\n");
        let mut files = HashSet::new();
        for frames in &episodes {
            let Some(first) = frames.first() else { continue };
            let f = &first.frame;
            let base = format!("{}_env{}_ep{:04}", file_part(&f.actor_id), f.env_index, f.episode);
            let mut name = format!("{base}.npz");
            let mut n = 1;
            while !files.insert(name.clone()) {
                n += 1;
                name = format!("{base}_{n}.npz");
            }
            let path = dir.join(&name);
            write_episode_npz(&path, frames)?;
            csv.push_str(&format!(
                "{name},{},{},{},{}\n",
                csv_field(&f.actor_id),
                f.env_index,
                f.episode,
                frames.len()
            ));
            done.frames += frames.len() as u64;
        }
        done.train = done.frames as usize;
        let p = dir.join("episodes.csv");
        std::fs::write(&p, csv).map_err(io_err(&p))?;
        write_classes(dir, "npz", sources, &done)?;
        Ok(done)
    })
}

fn write_episode_npz(path: &Path, frames: &[Kept]) -> Result<()> {
    let Some(first) = frames.first() else { return Ok(()) };
    let (h, w) = (first.rgb.height as usize, first.rgb.width as usize);
    if let Some(odd) = frames.iter().find(|k| (k.rgb.height as usize, k.rgb.width as usize) != (h, w)) {
        return Err(Error::Io {
            path: path.to_path_buf(),
            message: format!(
                "episode frames change size ({}x{} at step {}, {w}x{h} at its start): one array cannot hold them",
                odd.rgb.width, odd.rgb.height, odd.frame.step
            ),
        });
    }
    let n = frames.len();
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut zip = NpzWriter::new(BufWriter::new(file), path);
    zip.array("rgb", "|u1", &[n, h, w, 3], |out| {
        frames.iter().try_for_each(|k| out.write_all(&decode_frame(&k.rgb)?).map_err(io_err(path)))
    })?;
    zip.array("ss", "|u1", &[n, h, w], |out| {
        frames.iter().try_for_each(|k| out.write_all(&decode_frame(&k.ss)?).map_err(io_err(path)))
    })?;
    let u32s = |get: fn(&CaptureFrame) -> u32| -> Vec<u8> {
        frames.iter().flat_map(|k| get(&k.frame).to_le_bytes()).collect()
    };
    let steps = u32s(|f| f.step);
    let actions = u32s(|f| f.action);
    let rewards: Vec<u8> = frames.iter().flat_map(|k| k.frame.reward.to_le_bytes()).collect();
    zip.array("step", "<u4", &[n], |out| out.write_all(&steps).map_err(io_err(path)))?;
    zip.array("action", "<u4", &[n], |out| out.write_all(&actions).map_err(io_err(path)))?;
    zip.array("reward", "<f4", &[n], |out| out.write_all(&rewards).map_err(io_err(path)))?;
    zip.finish()
}

/// The header of a version 1.0 `.npy` file (numpy's format: magic, version,
/// a little-endian u16 header length, a Python dict literal padded with
/// spaces to a multiple of 64 bytes and ended by a newline).
pub fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(ToString::to_string).collect();
    let shape = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}").into_bytes();
    let unpadded = 10 + dict.len() + 1;
    dict.resize(dict.len() + (64 - unpadded % 64) % 64, b' ');
    dict.push(b'\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(&dict);
    out
}

/// CRC-32 (IEEE 802.3, the checksum of ZIP and zlib's `crc32`), by table.
#[derive(Debug, Clone, Copy)]
pub struct Crc32(u32);

static CRC_TABLE: [u32; 256] = {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
};

impl Default for Crc32 {
    fn default() -> Self {
        Self(0xFFFF_FFFF)
    }
}

impl Crc32 {
    /// Adds `data`.
    pub fn update(&mut self, data: &[u8]) {
        let mut c = self.0;
        for &b in data {
            c = CRC_TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8);
        }
        self.0 = c;
    }

    /// The checksum of everything added.
    pub fn finish(self) -> u32 {
        !self.0
    }
}

/// The CRC-32 of `data` (equal to Python's `zlib.crc32(data)`).
pub fn crc32(data: &[u8]) -> u32 {
    let mut c = Crc32::default();
    c.update(data);
    c.finish()
}

/// A ZIP file of stored (uncompressed) entries, what `numpy.savez` writes
/// and `numpy.load` reads: each entry's local header is written first and
/// patched with its checksum and size once its data has streamed through,
/// so no array is ever whole in memory. Without ZIP64: an entry or a file
/// past 4 GiB is an error.
struct NpzWriter<'p, W: Write + Seek> {
    out: W,
    path: &'p Path,
    /// (name, crc, size, local header offset) of each entry written.
    entries: Vec<(String, u32, u32, u32)>,
}

/// MS-DOS time and date of 1980-01-01 00:00, the earliest ZIP can say: the
/// files carry no meaningful time, and a fixed one keeps exports identical.
const DOS_TIME: u16 = 0;
const DOS_DATE: u16 = (1 << 5) | 1;

/// A writer that checksums and counts what passes through.
struct Counting<'a, W: Write> {
    out: &'a mut W,
    crc: Crc32,
    len: u64,
}

impl<W: Write> Write for Counting<'_, W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        self.crc.update(&buf[..n]);
        self.len += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

impl<'p, W: Write + Seek> NpzWriter<'p, W> {
    fn new(out: W, path: &'p Path) -> Self {
        Self { out, path, entries: Vec::new() }
    }

    fn too_big(&self, what: &str) -> Error {
        Error::Io {
            path: self.path.to_path_buf(),
            message: format!(
                "{what} passes 4 GiB, which a ZIP without ZIP64 cannot hold: export fewer frames per file (--every)"
            ),
        }
    }

    fn position(&mut self) -> Result<u32> {
        let at = self.out.stream_position().map_err(io_err(self.path))?;
        u32::try_from(at).map_err(|_| self.too_big("the file"))
    }

    /// Adds `<name>.npy`: its header for `descr` and `shape`, then whatever
    /// `fill` writes (exactly the array's bytes, row-major).
    fn array(
        &mut self,
        name: &str,
        descr: &str,
        shape: &[usize],
        fill: impl FnOnce(&mut Counting<'_, W>) -> Result<()>,
    ) -> Result<()> {
        let name = format!("{name}.npy");
        let offset = self.position()?;
        let io = io_err(self.path);
        let mut local = Vec::with_capacity(30 + name.len());
        local.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        local.extend_from_slice(&20u16.to_le_bytes()); // version needed: 2.0
        local.extend_from_slice(&0u16.to_le_bytes()); // flags
        local.extend_from_slice(&0u16.to_le_bytes()); // method: stored
        local.extend_from_slice(&DOS_TIME.to_le_bytes());
        local.extend_from_slice(&DOS_DATE.to_le_bytes());
        local.extend_from_slice(&[0; 12]); // crc, sizes: patched below
        local.extend_from_slice(&(name.len() as u16).to_le_bytes());
        local.extend_from_slice(&0u16.to_le_bytes()); // extra field length
        local.extend_from_slice(name.as_bytes());
        self.out.write_all(&local).map_err(&io)?;
        let header = npy_header(descr, shape);
        let expected = header.len() as u64 + shape.iter().product::<usize>() as u64 * descr_size(descr);
        let mut counting = Counting { out: &mut self.out, crc: Crc32::default(), len: 0 };
        counting.write_all(&header).map_err(&io)?;
        fill(&mut counting)?;
        let (crc, len) = (counting.crc.finish(), counting.len);
        if len != expected {
            return Err(Error::Io {
                path: self.path.to_path_buf(),
                message: format!("{name}: wrote {len} bytes for an array of {expected}"),
            });
        }
        let size = u32::try_from(len).map_err(|_| self.too_big(&name))?;
        let end = self.position()?;
        self.out.seek(SeekFrom::Start(u64::from(offset) + 14)).map_err(&io)?;
        let mut patch = Vec::with_capacity(12);
        patch.extend_from_slice(&crc.to_le_bytes());
        patch.extend_from_slice(&size.to_le_bytes());
        patch.extend_from_slice(&size.to_le_bytes());
        self.out.write_all(&patch).map_err(&io)?;
        self.out.seek(SeekFrom::Start(u64::from(end))).map_err(&io)?;
        self.entries.push((name, crc, size, offset));
        Ok(())
    }

    /// Writes the central directory and its end record.
    fn finish(mut self) -> Result<()> {
        let io = io_err(self.path);
        let start = self.position()?;
        let mut dir = Vec::new();
        for (name, crc, size, offset) in &self.entries {
            dir.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
            dir.extend_from_slice(&20u16.to_le_bytes()); // made by: 2.0, MS-DOS attributes
            dir.extend_from_slice(&20u16.to_le_bytes()); // needed
            dir.extend_from_slice(&0u16.to_le_bytes()); // flags
            dir.extend_from_slice(&0u16.to_le_bytes()); // stored
            dir.extend_from_slice(&DOS_TIME.to_le_bytes());
            dir.extend_from_slice(&DOS_DATE.to_le_bytes());
            dir.extend_from_slice(&crc.to_le_bytes());
            dir.extend_from_slice(&size.to_le_bytes());
            dir.extend_from_slice(&size.to_le_bytes());
            dir.extend_from_slice(&(name.len() as u16).to_le_bytes());
            dir.extend_from_slice(&[0; 12]); // extra, comment, disk, internal and external attributes
            dir.extend_from_slice(&offset.to_le_bytes());
            dir.extend_from_slice(name.as_bytes());
        }
        let dir_len = u32::try_from(dir.len()).map_err(|_| self.too_big("the central directory"))?;
        let count = self.entries.len() as u16;
        dir.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
        dir.extend_from_slice(&[0; 4]); // this disk, the directory's disk
        dir.extend_from_slice(&count.to_le_bytes());
        dir.extend_from_slice(&count.to_le_bytes());
        dir.extend_from_slice(&dir_len.to_le_bytes());
        dir.extend_from_slice(&start.to_le_bytes());
        dir.extend_from_slice(&0u16.to_le_bytes()); // comment length
        self.out.write_all(&dir).map_err(&io)?;
        u32::try_from(u64::from(start) + dir.len() as u64).map_err(|_| self.too_big("the file"))?;
        self.out.flush().map_err(&io)
    }
}

/// Bytes per element of the numpy type strings used here.
fn descr_size(descr: &str) -> u64 {
    match descr {
        "|u1" => 1,
        _ => 4,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_zlib_check_value() {
        // The standard check value of CRC-32/ISO-HDLC.
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn npy_headers_are_aligned_and_say_the_shape() {
        for shape in [&[3usize][..], &[2, 144, 256, 3], &[0, 1]] {
            let h = npy_header("|u1", shape);
            assert_eq!(h.len() % 64, 0);
            assert_eq!(*h.last().unwrap(), b'\n');
            let text = String::from_utf8_lossy(&h[10..]);
            assert!(text.contains("'fortran_order': False"), "{text}");
        }
        assert!(String::from_utf8_lossy(&npy_header("<u4", &[7])).contains("'shape': (7,)"));
        assert!(String::from_utf8_lossy(&npy_header("|u1", &[2, 3])).contains("'shape': (2, 3)"));
    }

    #[test]
    fn splits_hold_out_evenly_spaced_blocks() {
        let held = |blocks: usize, f: f64| (0..blocks).filter(|&b| held_out(b, blocks, f)).collect::<Vec<_>>();
        assert_eq!(held(20, 0.1), vec![9, 19]);
        assert_eq!(held(10, 0.1), vec![9]);
        assert_eq!(held(2, 0.1), vec![1], "at least one block with two or more");
        assert!(held(1, 0.1).is_empty(), "never every block");
        assert!(held(20, 0.0).is_empty());
        assert_eq!(held(10, 0.5).len(), 5);
    }

    #[test]
    fn file_parts_are_plain_names() {
        assert_eq!(file_part("cap"), "cap");
        assert_eq!(file_part("a/b c"), "a_b_c");
        assert_eq!(file_part("../x"), "_.._x");
        assert_eq!(file_part(""), "_");
    }
}
