//! `segdoom codec bench`: every codec on real frames beside the anchors a
//! user would otherwise pick (the thesis' numpy RLE, sb3-extra-buffers),
//! measured in the same run.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use pyo3::prelude::*;
use segdoom_codec::{ImageCodec, MaskCodec, MaskShape};
use serde::Serialize;

/// `segdoom codec bench` arguments.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// `.npz` with `ss` (N x H x W uint8 class ids) and `rgb` (N x H x W x 3
    /// uint8), e.g. from `segdoom codec record`.
    #[arg(long)]
    frames: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Class count of the masks.
    #[arg(long, default_value_t = segdoom_codec::THESIS_NUM_CLASSES)]
    num_classes: u32,
    /// Timed passes per codec; the fastest counts.
    #[arg(long, default_value_t = 3)]
    repeat: u32,
    /// Skip the Python anchors (thesis numpy RLE, sb3-extra-buffers).
    #[arg(long)]
    no_anchors: bool,
}

/// One row of the benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// `mask` or `rgb`.
    pub kind: &'static str,
    /// Codec name.
    pub codec: String,
    /// `segdoom` or the anchor's origin.
    pub source: &'static str,
    /// Mean encoded bytes per frame.
    pub bytes_per_frame: f64,
    /// Encoded size against the raw RGB frame, in percent.
    pub percent_of_rgb: f64,
    /// Frames encoded per second on one core.
    pub encode_fps: f64,
    /// Frames decoded per second on one core.
    pub decode_fps: f64,
}

/// Frames loaded from an `.npz`.
pub struct Frames {
    /// Frame count.
    pub n: usize,
    /// Mask shape.
    pub shape: MaskShape,
    /// `n * h * w` class ids.
    pub ss: Vec<u8>,
    /// `n * h * w * 3` RGB bytes.
    pub rgb: Vec<u8>,
}

const LOAD: &str = r#"
import numpy as np
def load(path):
    with np.load(path) as d:
        missing = [k for k in ("ss", "rgb") if k not in d.files]
        if missing:
            raise ValueError(f"{path}: missing array(s) {missing}; found {d.files}")
        ss, rgb = d["ss"], d["rgb"]
    if ss.dtype != np.uint8 or ss.ndim != 3:
        raise ValueError(f"{path}: 'ss' must be N x H x W uint8, got {ss.dtype} {ss.shape}")
    if rgb.dtype != np.uint8 or rgb.shape != ss.shape + (3,):
        raise ValueError(f"{path}: 'rgb' must be {ss.shape + (3,)} uint8, got {rgb.dtype} {rgb.shape}")
    if ss.shape[0] == 0:
        raise ValueError(f"{path}: no frames")
    return ss.shape, np.ascontiguousarray(ss).tobytes(), np.ascontiguousarray(rgb).tobytes()
"#;

/// Loads and checks an `.npz` of frames.
pub fn load_frames(path: &Path, num_classes: u32) -> anyhow::Result<Frames> {
    if !path.is_file() {
        bail!("{} does not exist (record one with `segdoom codec record --out {}`)", path.display(), path.display());
    }
    let (shape, ss, rgb) = segdoom_pyhost::with_python(|py| {
        let m = PyModule::from_code(py, &std::ffi::CString::new(LOAD)?, c"segdoom_load.py", c"segdoom_load")?;
        let (shape, ss, rgb): ((usize, usize, usize), Vec<u8>, Vec<u8>) =
            m.getattr("load")?.call1((path.to_string_lossy().as_ref(),))?.extract()?;
        Ok((shape, ss, rgb))
    })
    .with_context(|| format!("cannot read frames from {}", path.display()))?;
    if let Some(&bad) = ss.iter().find(|&&v| u32::from(v) >= num_classes) {
        bail!("{}: class id {bad} in 'ss' but --num-classes is {num_classes}", path.display());
    }
    Ok(Frames { n: shape.0, shape: MaskShape::new(shape.1 as u32, shape.2 as u32), ss, rgb })
}

/// Frames in the decode target buffer, like a minibatch.
const BATCH: usize = 64;

fn time_best(repeat: u32, mut f: impl FnMut()) -> f64 {
    (0..repeat.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Total encoded bytes and the best encode and decode seconds of one codec
/// over `pixels` (frames of `frame_len` bytes each), which must decode to
/// `expected` (the pixels, or their channel planes).
fn measure(
    pixels: &[u8],
    expected: &[u8],
    frame_len: usize,
    repeat: u32,
    encode: impl Fn(&[u8], &mut Vec<u8>) -> segdoom_codec::Result<()>,
    decode: impl Fn(&[u8], &mut [u8]) -> segdoom_codec::Result<()>,
) -> anyhow::Result<(usize, f64, f64)> {
    let n = pixels.len() / frame_len;
    let mut encoded: Vec<Vec<u8>> = vec![Vec::new(); n];
    let mut failure = None;
    let enc_s = time_best(repeat, || {
        for (f, out) in pixels.chunks_exact(frame_len).zip(encoded.iter_mut()) {
            out.clear();
            if let Err(e) = encode(f, out) {
                failure = Some(e);
            }
        }
    });
    if let Some(e) = failure {
        bail!("cannot encode these frames: {e}");
    }
    // Decode the way the learner does, into a batch buffer (64 frames, so it
    // is not all in L1), and check the frames after the timed passes.
    let mut batch = vec![0u8; frame_len * BATCH];
    let mut failed = None;
    let dec_s = time_best(repeat, || {
        for (i, e) in encoded.iter().enumerate() {
            let slot = (i % BATCH) * frame_len;
            if decode(e, &mut batch[slot..slot + frame_len]).is_err() {
                failed = Some(i);
            }
        }
    });
    let mut out = vec![0u8; frame_len];
    for (i, (e, f)) in encoded.iter().zip(expected.chunks_exact(frame_len)).enumerate() {
        if failed.is_some() || decode(e, &mut out).is_err() || out != f {
            bail!("frame {} did not round-trip", failed.unwrap_or(i));
        }
    }
    Ok((encoded.iter().map(Vec::len).sum(), enc_s, dec_s))
}

fn mask_row(frames: &Frames, codec: MaskCodec, num_classes: u32, repeat: u32) -> anyhow::Result<Row> {
    let shape = frames.shape;
    let (bytes, enc_s, dec_s) = measure(
        &frames.ss,
        &frames.ss,
        shape.pixels()?,
        repeat,
        |f, out| codec.encode(f, shape, num_classes, out),
        |e, out| codec.decode(e, shape, num_classes, out),
    )
    .with_context(|| format!("mask codec {}", codec.name()))?;
    Ok(row("mask", codec.name().into(), "segdoom", bytes, enc_s, dec_s, frames))
}

/// An RGB codec's row; with `planes`, decoding to channel planes (what the
/// learner reads) instead of interleaved pixels.
fn image_row(frames: &Frames, codec: ImageCodec, repeat: u32, planes: bool) -> anyhow::Result<Row> {
    let (h, w) = (frames.shape.height, frames.shape.width);
    let scratch = std::cell::RefCell::new(Vec::new());
    let frame_len = frames.shape.pixels()? * 3;
    let expected: Vec<u8> = if planes {
        // The raw codec's planes are the frames' planes (tested in the codec crate).
        let mut out = vec![0; frames.rgb.len()];
        for (f, o) in frames.rgb.chunks_exact(frame_len).zip(out.chunks_exact_mut(frame_len)) {
            ImageCodec::Raw.decode_planes(f, h, w, 3, o, &mut scratch.borrow_mut())?;
        }
        out
    } else {
        frames.rgb.clone()
    };
    let (bytes, enc_s, dec_s) = measure(
        &frames.rgb,
        &expected,
        frame_len,
        repeat,
        |f, out| codec.encode(f, h, w, 3, out),
        |e, out| {
            if planes {
                codec.decode_planes(e, h, w, 3, out, &mut scratch.borrow_mut())
            } else {
                codec.decode(e, h, w, 3, out)
            }
        },
    )
    .with_context(|| format!("image codec {}", codec.name()))?;
    let name = if planes { format!("{} (planes)", codec.name()) } else { codec.name().into() };
    Ok(row("rgb", name, "segdoom", bytes, enc_s, dec_s, frames))
}

fn row(
    kind: &'static str,
    codec: String,
    source: &'static str,
    bytes: usize,
    enc_s: f64,
    dec_s: f64,
    frames: &Frames,
) -> Row {
    let rgb_bytes = (frames.shape.height * frames.shape.width * 3) as f64;
    let per = bytes as f64 / frames.n as f64;
    Row {
        kind,
        codec,
        source,
        bytes_per_frame: per,
        percent_of_rgb: 100.0 * per / rgb_bytes,
        encode_fps: frames.n as f64 / enc_s,
        decode_fps: frames.n as f64 / dec_s,
    }
}

/// (kind, codec, source, (total bytes, encode s, decode s)) of one anchor.
type AnchorResult = (&'static str, String, &'static str, (usize, f64, f64));

const ANCHORS: &str = include_str!("../../python/checks/codec_anchors.py");

fn anchor_rows(frames: &Frames) -> anyhow::Result<Vec<Row>> {
    let (h, w) = (frames.shape.height as usize, frames.shape.width as usize);
    let results = segdoom_pyhost::with_python(|py| {
        let m = PyModule::from_code(py, &std::ffi::CString::new(ANCHORS)?, c"codec_anchors.py", c"codec_anchors")?;
        let np = py.import("numpy")?;
        let u8t = np.getattr("uint8")?;
        let as_array = |bytes: &[u8], shape: Vec<usize>| -> PyResult<Bound<'_, PyAny>> {
            np.call_method1("frombuffer", (pyo3::types::PyBytes::new(py, bytes), &u8t))?
                .call_method1("reshape", (shape,))
        };
        let ss = as_array(&frames.ss, vec![frames.n, h, w])?;
        let rgb = as_array(&frames.rgb, vec![frames.n, h, w, 3])?;
        let mut out: Vec<AnchorResult> = Vec::new();
        out.push(("mask", "numpy rle".into(), "thesis", m.getattr("bench_thesis_rle")?.call1((&ss,))?.extract()?));
        out.push((
            "mask",
            "numpy rle-ex".into(),
            "thesis",
            m.getattr("bench_thesis_rle")?.call1((&ss, true))?.extract()?,
        ));
        // The thesis also ran its RLE on RGB frames, flattened as stored
        // (tab:mem-cmp's "RGB (RLE)": 140-157 % of raw, runs being short).
        out.push(("rgb", "numpy rle".into(), "thesis", m.getattr("bench_thesis_rle")?.call1((&rgb,))?.extract()?));
        let methods: Vec<String> = m.getattr("available_sb3_methods")?.call0()?.extract()?;
        for method in methods {
            let r = m.getattr("bench_sb3")?.call1((&ss, &method))?.extract()?;
            out.push(("mask", method.clone(), "sb3-extra-buffers", r));
            if method != "rle" {
                let r = m.getattr("bench_sb3")?.call1((&rgb, &method))?.extract()?;
                out.push(("rgb", method, "sb3-extra-buffers", r));
            }
        }
        Ok(out)
    })
    .context("the Python anchors failed (is the virtualenv complete? run scripts/setup)")?;
    Ok(results.into_iter().map(|(kind, codec, source, (b, e, d))| row(kind, codec, source, b, e, d, frames)).collect())
}

/// Runs the benchmark and prints it.
pub fn bench(args: BenchArgs) -> anyhow::Result<()> {
    let frames = load_frames(&args.frames, args.num_classes)?;
    let mut rows = Vec::new();
    let pb = crate::bar(
        (MaskCodec::ALL.len() + 2 * ImageCodec::ALL.len() + usize::from(!args.no_anchors)) as u64,
        "benchmark",
    );
    for codec in MaskCodec::ALL {
        pb.set_message(codec.name());
        rows.push(mask_row(&frames, codec, args.num_classes, args.repeat)?);
        pb.inc(1);
    }
    for planes in [false, true] {
        for codec in ImageCodec::ALL {
            pb.set_message(format!("rgb {}", codec.name()));
            rows.push(image_row(&frames, codec, args.repeat, planes)?);
            pb.inc(1);
        }
    }
    if !args.no_anchors {
        pb.set_message("anchors");
        rows.extend(anchor_rows(&frames)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    if args.json {
        let doc = serde_json::json!({
            "frames": frames.n,
            "height": frames.shape.height,
            "width": frames.shape.width,
            "file": args.frames,
            "rows": rows,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print_table(&frames, &args.frames, &rows);
    }
    Ok(())
}

fn print_table(frames: &Frames, path: &Path, rows: &[Row]) {
    println!(
        "codec benchmark: {} frames of {}x{} from {} (one core, best of the timed passes)",
        frames.n,
        frames.shape.height,
        frames.shape.width,
        path.display()
    );
    println!();
    println!(
        "{:<5} {:<19} {:<18} {:>12} {:>9} {:>14} {:>14}",
        "kind", "codec", "source", "bytes/frame", "% of RGB", "encode fps", "decode fps"
    );
    for r in rows {
        println!(
            "{:<5} {:<19} {:<18} {:>12.1} {:>8.3}% {:>14.0} {:>14.0}",
            r.kind, r.codec, r.source, r.bytes_per_frame, r.percent_of_rgb, r.encode_fps, r.decode_fps
        );
    }
    if let Some(d) = rows.iter().find(|r| r.codec == MaskCodec::DEFAULT.name()) {
        println!();
        let mark = |ok: bool| if ok { "met" } else { "MISSED" };
        println!(
            "default mask codec {}: {:.3}% of RGB (target <= 0.30%: {}), encode {:.0} fps (>= 100000: {}), decode {:.0} fps (>= 200000: {})",
            d.codec,
            d.percent_of_rgb,
            mark(d.percent_of_rgb <= 0.30),
            d.encode_fps,
            mark(d.encode_fps >= 100_000.0),
            d.decode_fps,
            mark(d.decode_fps >= 200_000.0)
        );
        if let Some(t) = rows.iter().find(|r| r.codec == "numpy rle") {
            println!(
                "against the thesis numpy RLE: {:.1}x smaller, {:.1}x faster to encode, {:.1}x faster to decode",
                t.bytes_per_frame / d.bytes_per_frame,
                d.encode_fps / t.encode_fps,
                d.decode_fps / t.decode_fps
            );
        }
    }
}
