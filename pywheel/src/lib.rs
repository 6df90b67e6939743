//! `segdoom._native`: the Rust half of the `segdoom` Python package.
//!
//! Thin bindings over the workspace crates: every codec call goes to
//! `segdoom-codec` (no second implementation), every message to
//! `segdoom-proto`. The Python modules (`segdoom.codec`, `segdoom.logs`,
//! `segdoom.sb3`) give these functions their numpy-shaped API.
//!
//! Safety rules kept throughout:
//! - Nothing panics on external input: every malformed buffer, shape or file
//!   is a `ValueError` (or `OSError` for I/O) with the codec's own message.
//! - Arrays cross as the buffer protocol (PEP 3118, in the limited API from
//!   3.11 on) rather than through the `numpy` crate, so the wheel stays abi3.
//!   Outputs are `numpy.empty` arrays made through numpy's Python API and
//!   filled in place.
//! - Batch calls release the GIL while they decode; the buffers they read
//!   and write stay exported (and so alive and unresizable) meanwhile. An
//!   output that overlaps an input is refused, since Rust would otherwise see
//!   the same bytes as both shared and mutable.

// Library code may not panic on input; tests may.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::PathBuf;

use prost::Message as _;
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyTuple};
use segdoom_codec::{CodecError, FrameKind, ImageCodec, MaskCodec, MaskShape, checked_frame_bytes};
use segdoom_proto::v1;

/// The codec's errors, as Python sees them: always `ValueError`, with the
/// codec's message (which names the codec and what is wrong).
fn codec_err(e: CodecError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn mask_codec(name: &str) -> PyResult<MaskCodec> {
    MaskCodec::from_name(name).ok_or_else(|| {
        let known: Vec<&str> = MaskCodec::ALL.iter().map(|c| c.name()).collect();
        PyValueError::new_err(format!("unknown mask codec {name:?}: use one of {}", known.join(", ")))
    })
}

/// A frame kind from a codec name and the frame's channel count: mask codecs
/// for one channel with classes, image codecs otherwise (`raw` is both, as
/// on the wire, where channels and num_classes tell them apart).
fn frame_kind(name: &str, channels: u32, num_classes: u32) -> PyResult<FrameKind> {
    let mask = channels == 1 && num_classes > 0;
    let kind = if mask {
        MaskCodec::from_name(name).map(FrameKind::Mask)
    } else {
        ImageCodec::from_name(name).map(FrameKind::Image)
    };
    kind.ok_or_else(|| {
        let known: Vec<&str> = if mask {
            MaskCodec::ALL.iter().map(|c| c.name()).collect()
        } else {
            ImageCodec::ALL.iter().map(|c| c.name()).collect()
        };
        PyValueError::new_err(format!(
            "codec {name:?} does not fit a {} frame: use one of {}",
            if mask { "mask (channels = 1, num_classes > 0)" } else { "image (num_classes = 0)" },
            known.join(", ")
        ))
    })
}

fn kind_name(kind: FrameKind) -> &'static str {
    match kind {
        FrameKind::Mask(c) => c.name(),
        FrameKind::Image(c) => c.name(),
    }
}

/// A C-contiguous buffer of bytes, read-only.
struct Input {
    buf: PyBuffer<u8>,
}

impl Input {
    fn get(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Self> {
        let buf = PyBuffer::<u8>::get(obj).map_err(|e| {
            PyValueError::new_err(format!(
                "{what}: expected bytes or a uint8 array ({e}); convert with numpy.asarray(x, dtype=numpy.uint8)"
            ))
        })?;
        if !buf.is_c_contiguous() {
            return Err(PyValueError::new_err(format!(
                "{what}: the array is not C-contiguous; pass numpy.ascontiguousarray(x)"
            )));
        }
        Ok(Self { buf })
    }

    fn shape(&self) -> &[usize] {
        self.buf.shape()
    }

    fn len(&self) -> usize {
        self.buf.len_bytes()
    }

    fn range(&self) -> (usize, usize) {
        let start = self.buf.buf_ptr() as usize;
        (start, start + self.len())
    }

    /// The bytes.
    ///
    /// Safety (why this is sound): the buffer is C-contiguous (checked in
    /// `get`), stays exported while `self` lives, and holds `len_bytes`
    /// initialised bytes. Another Python thread could write to the same
    /// array while the GIL is released, as with every buffer consumer
    /// (numpy's own C loops included); the decoders then see some mix of
    /// bytes, which they validate like any other input.
    fn bytes(&self) -> &[u8] {
        if self.len() == 0 {
            return &[];
        }
        // SAFETY: see above.
        unsafe { std::slice::from_raw_parts(self.buf.buf_ptr() as *const u8, self.len()) }
    }
}

/// A C-contiguous writable buffer of bytes.
struct Output {
    buf: PyBuffer<u8>,
}

impl Output {
    fn get(obj: &Bound<'_, PyAny>, want: usize) -> PyResult<Self> {
        let buf = PyBuffer::<u8>::get(obj)
            .map_err(|e| PyValueError::new_err(format!("out: expected a writable uint8 array ({e})")))?;
        if buf.readonly() {
            return Err(PyValueError::new_err("out: the array is read-only"));
        }
        if !buf.is_c_contiguous() {
            return Err(PyValueError::new_err("out: the array is not C-contiguous"));
        }
        if buf.len_bytes() != want {
            return Err(PyValueError::new_err(format!("out: holds {} bytes, the frames need {want}", buf.len_bytes())));
        }
        Ok(Self { buf })
    }

    fn check_disjoint(&self, inputs: &[&Input]) -> PyResult<()> {
        let start = self.buf.buf_ptr() as usize;
        let end = start + self.buf.len_bytes();
        for i in inputs {
            let (s, e) = i.range();
            if s < end && start < e && e > s {
                return Err(PyValueError::new_err("out overlaps an input: decode into a separate array"));
            }
        }
        Ok(())
    }

    /// The bytes, writable. Sound for the reasons of [`Input::bytes`], and
    /// because [`Output::check_disjoint`] ran against every input alive.
    #[allow(clippy::mut_from_ref)]
    fn bytes_mut(&self) -> &mut [u8] {
        let n = self.buf.len_bytes();
        if n == 0 {
            return &mut [];
        }
        // SAFETY: writable, C-contiguous and exported while self lives; no
        // input aliases it (check_disjoint).
        unsafe { std::slice::from_raw_parts_mut(self.buf.buf_ptr() as *mut u8, n) }
    }
}

/// `numpy.empty(shape, dtype=numpy.uint8)`, or `out` after checking it.
fn out_array<'py>(py: Python<'py>, shape: &[usize], out: Option<Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyAny>> {
    match out {
        Some(o) => Ok(o),
        None => {
            let np = py.import("numpy")?;
            let shape = PyTuple::new(py, shape)?;
            np.call_method1("empty", (shape, np.getattr("uint8")?))
        }
    }
}

fn mask_shape(height: u32, width: u32) -> PyResult<(MaskShape, usize)> {
    let shape = MaskShape::new(height, width);
    let n = shape.pixels().map_err(codec_err)?;
    Ok((shape, n))
}

/// Encodes one mask (a C-contiguous uint8 buffer of `height * width` class
/// ids) with a mask codec; the ids must be below `num_classes`.
#[pyfunction]
#[pyo3(signature = (mask, height, width, codec = "segv1", num_classes = segdoom_codec::THESIS_NUM_CLASSES))]
fn encode<'py>(
    py: Python<'py>,
    mask: &Bound<'py, PyAny>,
    height: u32,
    width: u32,
    codec: &str,
    num_classes: u32,
) -> PyResult<Bound<'py, PyBytes>> {
    let codec = mask_codec(codec)?;
    let (shape, _) = mask_shape(height, width)?;
    let input = Input::get(mask, "mask")?;
    let mut out = Vec::new();
    codec.encode(input.bytes(), shape, num_classes, &mut out).map_err(codec_err)?;
    Ok(PyBytes::new(py, &out))
}

/// Encodes `count` masks stored back to back in `masks`; returns one
/// `bytes` per mask. The GIL is released while encoding.
#[pyfunction]
#[pyo3(signature = (masks, count, height, width, codec = "segv1", num_classes = segdoom_codec::THESIS_NUM_CLASSES))]
fn encode_batch<'py>(
    py: Python<'py>,
    masks: &Bound<'py, PyAny>,
    count: usize,
    height: u32,
    width: u32,
    codec: &str,
    num_classes: u32,
) -> PyResult<Vec<Bound<'py, PyBytes>>> {
    let (blob, lengths) = encode_concat(py, masks, count, height, width, codec, num_classes)?;
    let blob = blob.as_bytes();
    let mut at = 0;
    let mut out = Vec::with_capacity(count);
    for len in lengths {
        out.push(PyBytes::new(py, &blob[at..at + len]));
        at += len;
    }
    Ok(out)
}

/// Encodes `count` masks stored back to back in `masks` into one `bytes`
/// and the length of each encoding (what a buffer that stores many frames
/// keeps: one object instead of one per frame). The GIL is released while
/// encoding.
#[pyfunction]
#[pyo3(signature = (masks, count, height, width, codec = "segv1", num_classes = segdoom_codec::THESIS_NUM_CLASSES))]
fn encode_concat<'py>(
    py: Python<'py>,
    masks: &Bound<'py, PyAny>,
    count: usize,
    height: u32,
    width: u32,
    codec: &str,
    num_classes: u32,
) -> PyResult<(Bound<'py, PyBytes>, Vec<usize>)> {
    let codec = mask_codec(codec)?;
    let (shape, n) = mask_shape(height, width)?;
    let input = Input::get(masks, "masks")?;
    let want = n.checked_mul(count).ok_or_else(|| PyValueError::new_err("count x height x width overflows"))?;
    if input.len() != want {
        return Err(PyValueError::new_err(format!(
            "masks: holds {} bytes, {count} masks of {height}x{width} need {want}",
            input.len()
        )));
    }
    let data = input.bytes();
    let (blob, lengths) = py
        .detach(|| -> Result<(Vec<u8>, Vec<usize>), CodecError> {
            let mut blob = Vec::new();
            let mut lengths = Vec::with_capacity(count);
            for i in 0..count {
                let before = blob.len();
                codec.encode(&data[i * n..(i + 1) * n], shape, num_classes, &mut blob)?;
                lengths.push(blob.len() - before);
            }
            Ok((blob, lengths))
        })
        .map_err(codec_err)?;
    Ok((PyBytes::new(py, &blob), lengths))
}

/// Decodes one mask into a new `(height, width)` uint8 array (or into
/// `out`, a writable C-contiguous buffer of `height * width` bytes).
#[pyfunction]
#[pyo3(signature = (data, height, width, codec = "segv1", num_classes = segdoom_codec::THESIS_NUM_CLASSES, out = None))]
fn decode<'py>(
    py: Python<'py>,
    data: &Bound<'py, PyAny>,
    height: u32,
    width: u32,
    codec: &str,
    num_classes: u32,
    out: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let codec = mask_codec(codec)?;
    let (shape, n) = mask_shape(height, width)?;
    let input = Input::get(data, "data")?;
    let arr = out_array(py, &[height as usize, width as usize], out)?;
    let output = Output::get(&arr, n)?;
    output.check_disjoint(&[&input])?;
    codec.decode(input.bytes(), shape, num_classes, output.bytes_mut()).map_err(codec_err)?;
    Ok(arr)
}

/// Decodes a sequence of encoded masks (bytes-like objects) into a new
/// `(len(datas), height, width)` array (or `out`). The GIL is released
/// while decoding; the first bad frame raises `ValueError` naming its index.
#[pyfunction]
#[pyo3(signature = (datas, height, width, codec = "segv1", num_classes = segdoom_codec::THESIS_NUM_CLASSES, out = None))]
fn decode_batch<'py>(
    py: Python<'py>,
    datas: Vec<Bound<'py, PyAny>>,
    height: u32,
    width: u32,
    codec: &str,
    num_classes: u32,
    out: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let codec = mask_codec(codec)?;
    let (shape, n) = mask_shape(height, width)?;
    let inputs =
        datas.iter().enumerate().map(|(i, d)| Input::get(d, &format!("datas[{i}]"))).collect::<PyResult<Vec<_>>>()?;
    let want = n.checked_mul(inputs.len()).ok_or_else(|| PyValueError::new_err("batch size overflows"))?;
    let arr = out_array(py, &[inputs.len(), height as usize, width as usize], out)?;
    let output = Output::get(&arr, want)?;
    output.check_disjoint(&inputs.iter().collect::<Vec<_>>())?;
    let slices: Vec<&[u8]> = inputs.iter().map(Input::bytes).collect();
    let dst = output.bytes_mut();
    py.detach(|| {
        for (i, (src, frame)) in slices.iter().zip(dst.chunks_exact_mut(n.max(1))).enumerate() {
            codec.decode(src, shape, num_classes, frame).map_err(|e| (i, e))?;
        }
        Ok(())
    })
    .map_err(|(i, e): (usize, CodecError)| PyValueError::new_err(format!("frame {i}: {e}")))?;
    Ok(arr)
}

/// Decodes the masks `slots` picks out of `blob`, where mask `k` is
/// `blob[offsets[k]:offsets[k + 1]]`, into a new `(len(slots), height,
/// width)` array (or `out`). `offsets` and `slots` are int64 buffers. What a
/// rollout buffer calls to build a minibatch: one call, GIL released.
#[pyfunction]
#[pyo3(signature = (blob, offsets, slots, height, width, codec = "segv1", num_classes = segdoom_codec::THESIS_NUM_CLASSES, out = None))]
#[allow(clippy::too_many_arguments)]
fn decode_gather<'py>(
    py: Python<'py>,
    blob: &Bound<'py, PyAny>,
    offsets: &Bound<'py, PyAny>,
    slots: &Bound<'py, PyAny>,
    height: u32,
    width: u32,
    codec: &str,
    num_classes: u32,
    out: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let codec = mask_codec(codec)?;
    let (shape, n) = mask_shape(height, width)?;
    let blob = Input::get(blob, "blob")?;
    let offsets = int64s(offsets, "offsets")?;
    let slots = int64s(slots, "slots")?;
    let want = n.checked_mul(slots.len()).ok_or_else(|| PyValueError::new_err("batch size overflows"))?;
    let arr = out_array(py, &[slots.len(), height as usize, width as usize], out)?;
    let output = Output::get(&arr, want)?;
    output.check_disjoint(&[&blob])?;
    let src = blob.bytes();
    let dst = output.bytes_mut();
    let frames = offsets.len().saturating_sub(1);
    py.detach(|| {
        for (i, (&slot, frame)) in slots.iter().zip(dst.chunks_exact_mut(n.max(1))).enumerate() {
            let k = usize::try_from(slot)
                .ok()
                .filter(|&k| k < frames)
                .ok_or_else(|| format!("slots[{i}] = {slot} is outside the {frames} stored frames"))?;
            let (a, b) = (offsets[k], offsets[k + 1]);
            let bytes = usize::try_from(a)
                .ok()
                .zip(usize::try_from(b).ok())
                .filter(|&(a, b)| a <= b && b <= src.len())
                .map(|(a, b)| &src[a..b])
                .ok_or_else(|| format!("frame {k}: offsets {a}..{b} are outside the {}-byte blob", src.len()))?;
            codec.decode(bytes, shape, num_classes, frame).map_err(|e| format!("frame {k}: {e}"))?;
        }
        Ok(())
    })
    .map_err(|e: String| PyValueError::new_err(e))?;
    Ok(arr)
}

/// An int64 buffer copied out (offsets and slots are small next to frames).
fn int64s(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<i64>> {
    let buf = PyBuffer::<i64>::get(obj)
        .map_err(|e| PyValueError::new_err(format!("{what}: expected an int64 array ({e})")))?;
    buf.to_vec(obj.py()).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

/// One observation frame of the wire contract (`segdoom.v1.EncodedFrame`):
/// a class-id mask (`channels == 1`, `num_classes > 0`) or an image,
/// compressed with `codec`.
#[pyclass(frozen, module = "segdoom._native", name = "EncodedFrame")]
#[derive(Clone)]
struct PyEncodedFrame {
    inner: v1::EncodedFrame,
}

impl PyEncodedFrame {
    fn kind(&self) -> PyResult<FrameKind> {
        FrameKind::of(&self.inner).map_err(codec_err)
    }

    /// Decoded shape: (H, W) for masks, (H, W, C) for images.
    fn array_shape(&self) -> PyResult<Vec<usize>> {
        let f = &self.inner;
        checked_frame_bytes(f.height, f.width, f.channels).map_err(codec_err)?;
        Ok(match self.kind()? {
            FrameKind::Mask(_) => vec![f.height as usize, f.width as usize],
            FrameKind::Image(_) => vec![f.height as usize, f.width as usize, f.channels as usize],
        })
    }

    fn checked(inner: v1::EncodedFrame) -> PyResult<Self> {
        FrameKind::of(&inner).map_err(codec_err)?;
        checked_frame_bytes(inner.height, inner.width, inner.channels).map_err(codec_err)?;
        Ok(Self { inner })
    }
}

#[pymethods]
impl PyEncodedFrame {
    /// Builds a frame from its fields (not checked against `data` until it
    /// is decoded, as on the wire; the header itself is checked here).
    #[new]
    #[pyo3(signature = (codec, height, width, channels, num_classes, data))]
    fn new(
        codec: &str,
        height: u32,
        width: u32,
        channels: u32,
        num_classes: u32,
        data: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let kind = frame_kind(codec, channels, num_classes)?;
        let data = Input::get(data, "data")?.bytes().to_vec();
        Self::checked(v1::EncodedFrame {
            codec: kind.wire() as i32,
            height,
            width,
            channels,
            num_classes,
            data: data.into(),
        })
    }

    /// Encodes an array: 2-D uint8 `(H, W)` as a mask with a mask codec, or
    /// 3-D `(H, W, C)` as an image with an image codec.
    #[staticmethod]
    #[pyo3(signature = (array, codec = None, num_classes = segdoom_codec::THESIS_NUM_CLASSES))]
    fn encode(array: &Bound<'_, PyAny>, codec: Option<&str>, num_classes: u32) -> PyResult<Self> {
        let input = Input::get(array, "array")?;
        let dims =
            |v: usize| u32::try_from(v).map_err(|_| PyValueError::new_err(format!("dimension {v} is too large")));
        let inner = match *input.shape() {
            [h, w] => {
                let codec = mask_codec(codec.unwrap_or("segv1"))?;
                segdoom_codec::encode_mask(codec, input.bytes(), MaskShape::new(dims(h)?, dims(w)?), num_classes)
            }
            [h, w, c] => {
                let name = codec.unwrap_or("lz4");
                let codec = ImageCodec::from_name(name).ok_or_else(|| {
                    let known: Vec<&str> = ImageCodec::ALL.iter().map(|c| c.name()).collect();
                    PyValueError::new_err(format!("unknown image codec {name:?}: use one of {}", known.join(", ")))
                })?;
                segdoom_codec::encode_image(codec, input.bytes(), dims(h)?, dims(w)?, dims(c)?)
            }
            ref s => {
                return Err(PyValueError::new_err(format!(
                    "array has shape {s:?}: masks are (H, W), images (H, W, C)"
                )));
            }
        }
        .map_err(codec_err)?;
        Ok(Self { inner })
    }

    /// Parses a serialised `segdoom.v1.EncodedFrame` and checks its header.
    #[staticmethod]
    fn from_bytes(data: &Bound<'_, PyAny>) -> PyResult<Self> {
        let input = Input::get(data, "data")?;
        let inner = segdoom_proto::decode::<v1::EncodedFrame>(input.bytes())
            .map_err(|e| PyValueError::new_err(format!("not an EncodedFrame: {e}")))?;
        Self::checked(inner)
    }

    /// The serialised `segdoom.v1.EncodedFrame`, as the bus and MCAP files carry it.
    fn to_bytes<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.inner.encode_to_vec())
    }

    /// Decodes into a new uint8 array ((H, W) for masks, (H, W, C) for
    /// images; images come back interleaved whatever their codec), or `out`.
    #[pyo3(signature = (out = None))]
    fn decode<'py>(&self, py: Python<'py>, out: Option<Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyAny>> {
        let shape = self.array_shape()?;
        let arr = out_array(py, &shape, out)?;
        let output = Output::get(&arr, shape.iter().product())?;
        segdoom_codec::decode_frame(&self.inner, output.bytes_mut()).map_err(codec_err)?;
        Ok(arr)
    }

    /// Codec name (`segv1`, `lz4`, ...).
    #[getter]
    fn codec(&self) -> PyResult<&'static str> {
        Ok(kind_name(self.kind()?))
    }
    #[getter]
    fn height(&self) -> u32 {
        self.inner.height
    }
    #[getter]
    fn width(&self) -> u32 {
        self.inner.width
    }
    #[getter]
    fn channels(&self) -> u32 {
        self.inner.channels
    }
    #[getter]
    fn num_classes(&self) -> u32 {
        self.inner.num_classes
    }
    /// The encoded bytes.
    #[getter]
    fn data<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.inner.data)
    }
    /// True for class-id masks.
    #[getter]
    fn is_mask(&self) -> PyResult<bool> {
        Ok(matches!(self.kind()?, FrameKind::Mask(_)))
    }
    /// Shape of the decoded array.
    #[getter]
    fn shape<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        PyTuple::new(py, self.array_shape()?)
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PyEncodedFrame>().is_ok_and(|o| o.get().inner == self.inner)
    }

    fn __repr__(&self) -> String {
        let f = &self.inner;
        let codec = self.kind().map(kind_name).unwrap_or("?");
        format!(
            "EncodedFrame(codec={codec:?}, height={}, width={}, channels={}, num_classes={}, data=<{} bytes>)",
            f.height,
            f.width,
            f.channels,
            f.num_classes,
            f.data.len()
        )
    }
}

/// Decodes frames of one shape and kind into a new `(N, *frame.shape)`
/// array (or `out`), GIL released. What an episode's RGB or masks become.
#[pyfunction]
#[pyo3(signature = (frames, out = None))]
fn decode_frames<'py>(
    py: Python<'py>,
    frames: Vec<Bound<'py, PyEncodedFrame>>,
    out: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let Some(first) = frames.first() else {
        return Err(PyValueError::new_err("no frames to decode: an empty episode has no shape"));
    };
    let shape = first.get().array_shape()?;
    let n: usize = shape.iter().product();
    let key = |f: &v1::EncodedFrame| (f.height, f.width, f.channels, f.num_classes > 0);
    let want_key = key(&first.get().inner);
    let owned: Vec<v1::EncodedFrame> = frames.iter().map(|f| f.get().inner.clone()).collect();
    for (i, f) in owned.iter().enumerate() {
        if key(f) != want_key {
            return Err(PyValueError::new_err(format!(
                "frame {i} is {}x{}x{}, frame 0 is {}x{}x{}: decode frames of one shape together",
                f.height, f.width, f.channels, want_key.0, want_key.1, want_key.2
            )));
        }
    }
    let mut full = vec![frames.len()];
    full.extend(&shape);
    let arr = out_array(py, &full, out)?;
    let output = Output::get(&arr, n * frames.len())?;
    let dst = output.bytes_mut();
    py.detach(|| {
        for (i, (f, frame)) in owned.iter().zip(dst.chunks_exact_mut(n.max(1))).enumerate() {
            segdoom_codec::decode_frame(f, frame).map_err(|e| (i, e))?;
        }
        Ok(())
    })
    .map_err(|(i, e): (usize, CodecError)| PyValueError::new_err(format!("frame {i}: {e}")))?;
    Ok(arr)
}

/// The game variables of a step (`segdoom.v1.GameVariables`).
#[pyclass(frozen, get_all, module = "segdoom._native")]
struct GameVariables {
    frags: f32,
    deaths: f32,
    health: f32,
    armor: f32,
    damage_count: f32,
    selected_weapon: f32,
    selected_weapon_ammo: f32,
    position_x: f32,
    position_y: f32,
    angle: f32,
    ammo: Vec<f32>,
    dead: bool,
}

/// The scalar fields, in the order `GameVariables.NAMES` lists them.
const GAME_VARIABLE_NAMES: [&str; 11] = [
    "frags",
    "deaths",
    "health",
    "armor",
    "damage_count",
    "selected_weapon",
    "selected_weapon_ammo",
    "position_x",
    "position_y",
    "angle",
    "dead",
];

impl From<v1::GameVariables> for GameVariables {
    fn from(g: v1::GameVariables) -> Self {
        Self {
            frags: g.frags,
            deaths: g.deaths,
            health: g.health,
            armor: g.armor,
            damage_count: g.damage_count,
            selected_weapon: g.selected_weapon,
            selected_weapon_ammo: g.selected_weapon_ammo,
            position_x: g.position_x,
            position_y: g.position_y,
            angle: g.angle,
            ammo: g.ammo,
            dead: g.dead,
        }
    }
}

#[pymethods]
impl GameVariables {
    /// The scalar variables as floats, in `NAMES` order (dead as 0/1).
    fn values(&self) -> Vec<f32> {
        vec![
            self.frags,
            self.deaths,
            self.health,
            self.armor,
            self.damage_count,
            self.selected_weapon,
            self.selected_weapon_ammo,
            self.position_x,
            self.position_y,
            self.angle,
            f32::from(u8::from(self.dead)),
        ]
    }

    #[classattr]
    #[allow(non_snake_case)]
    fn NAMES() -> Vec<&'static str> {
        GAME_VARIABLE_NAMES.to_vec()
    }

    fn __repr__(&self) -> String {
        format!(
            "GameVariables(frags={}, deaths={}, health={}, armor={}, position=({}, {}), angle={}, dead={})",
            self.frags, self.deaths, self.health, self.armor, self.position_x, self.position_y, self.angle, self.dead
        )
    }
}

/// One environment step as a capturing actor saw it (`segdoom.v1.CaptureFrame`).
#[pyclass(frozen, get_all, module = "segdoom._native")]
struct CaptureFrame {
    actor_id: String,
    run_id: String,
    env_index: u32,
    episode: u64,
    step: u32,
    rgb: Option<Py<PyEncodedFrame>>,
    ss: Option<Py<PyEncodedFrame>>,
    action: u32,
    reward: f32,
    game_variables: Option<Py<GameVariables>>,
    observation_variables: Option<Py<GameVariables>>,
    episode_start: bool,
    episode_end: bool,
    timestamp_ns: u64,
    policy_version: u64,
}

#[pymethods]
impl CaptureFrame {
    /// Parses a serialised `segdoom.v1.CaptureFrame` (frames are checked
    /// when decoded).
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &Bound<'_, PyAny>) -> PyResult<Self> {
        let input = Input::get(data, "data")?;
        let m = segdoom_proto::decode::<v1::CaptureFrame>(input.bytes())
            .map_err(|e| PyValueError::new_err(format!("not a CaptureFrame: {e}")))?;
        let frame = |f: Option<v1::EncodedFrame>| f.map(|inner| Py::new(py, PyEncodedFrame { inner })).transpose();
        let vars = |g: Option<v1::GameVariables>| g.map(|g| Py::new(py, GameVariables::from(g))).transpose();
        Ok(Self {
            actor_id: m.actor_id,
            run_id: m.run_id,
            env_index: m.env_index,
            episode: m.episode,
            step: m.step,
            rgb: frame(m.rgb)?,
            ss: frame(m.ss)?,
            action: m.action,
            reward: m.reward,
            game_variables: vars(m.game_variables)?,
            observation_variables: vars(m.observation_variables)?,
            episode_start: m.episode_start,
            episode_end: m.episode_end,
            timestamp_ns: m.timestamp_ns,
            policy_version: m.policy_version,
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "CaptureFrame(actor_id={:?}, env_index={}, episode={}, step={}, action={}, reward={})",
            self.actor_id, self.env_index, self.episode, self.step, self.action, self.reward
        )
    }
}

/// The MCAP magic every file starts (and a complete one ends) with.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The message types a segdoom log may hold (eplog's `read::KNOWN_TYPES`:
/// the wheel does not link eplog, which pulls in zenoh for its recorder).
const KNOWN_TYPES: [&str; 7] = [
    "segdoom.v1.RolloutChunk",
    "segdoom.v1.PolicyWeights",
    "segdoom.v1.EpisodeSummary",
    "segdoom.v1.CaptureFrame",
    "segdoom.v1.ComponentStats",
    "foxglove.RawImage",
    "foxglove.CompressedImage",
];

/// One message as `LogReader` yields it: topic, message type, log time, data.
type LogItem<'py> = (String, String, u64, Bound<'py, PyBytes>);

/// Streams the messages of a segdoom MCAP log in file order, reading the
/// file chunk by chunk (memory follows the largest chunk, not the file).
///
/// Same rules as eplog's reader: a file cut off by a crash (no footer, a
/// half-written chunk) yields every message of its complete chunks and then
/// sets `truncated` to why it ended early; a file that is not a segdoom log
/// (not MCAP, a channel without a schema, a non-protobuf schema, an unknown
/// message type) raises `ValueError` naming the file.
#[pyclass(module = "segdoom._native")]
struct LogReader {
    path: PathBuf,
    // A Mutex because pyclasses must be Sync and mcap's decompressors are
    // only Send; `next` holds it for one message.
    reader: std::sync::Mutex<Option<mcap::io::MessageReader<BufReader<File>>>>,
    ends_with_magic: bool,
    truncated: Option<String>,
    count: u64,
}

impl LogReader {
    fn format_err(&self, message: String) -> PyErr {
        PyValueError::new_err(format!("{}: {message}", self.path.display()))
    }
}

#[pymethods]
impl LogReader {
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        let io = |e: std::io::Error| PyOSError::new_err(format!("{}: {e}", path.display()));
        let mut file = File::open(&path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut head = Vec::with_capacity(MAGIC.len());
        (&mut file).take(MAGIC.len() as u64).read_to_end(&mut head).map_err(io)?;
        if head != MAGIC {
            let hex: String = head.iter().map(|b| format!("{b:02x}")).collect();
            return Err(PyValueError::new_err(format!(
                "{}: not an MCAP file (it starts with {hex:?}, MCAP files start with 894d434150300d0a)",
                path.display()
            )));
        }
        // A finished file ends with its footer and the magic; eplog counts
        // one that ends anywhere else as cut off even when it stops at a
        // record boundary.
        let mut tail = Vec::with_capacity(MAGIC.len());
        if len >= 2 * MAGIC.len() as u64 {
            file.seek(SeekFrom::End(-(MAGIC.len() as i64))).map_err(io)?;
            (&mut file).take(MAGIC.len() as u64).read_to_end(&mut tail).map_err(io)?;
        }
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        // eplog reads with IgnoreEndMagic: the stream ends at the data end
        // record, so the summary is not re-checked.
        let options = mcap::sans_io::LinearReaderOptions::default().with_skip_end_magic(true);
        let reader = mcap::io::MessageReader::new_with_options(BufReader::with_capacity(1 << 20, file), options);
        Ok(Self {
            path,
            reader: std::sync::Mutex::new(Some(reader)),
            ends_with_magic: tail == MAGIC,
            truncated: None,
            count: 0,
        })
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    /// The next message as `(topic, message_type, log_time_ns, data)`.
    fn __next__<'py>(&mut self, py: Python<'py>) -> PyResult<Option<LogItem<'py>>> {
        let mut guard = self.reader.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let Some(reader) = guard.as_mut() else { return Ok(None) };
        let m = match reader.next() {
            Some(Ok(m)) => m,
            Some(Err(e)) => {
                self.truncated = Some(e.to_string());
                *guard = None;
                return Ok(None);
            }
            None => {
                if !self.ends_with_magic {
                    self.truncated = Some("no summary or footer after its last complete chunk".into());
                }
                *guard = None;
                return Ok(None);
            }
        };
        let Some(schema) = m.channel.schema.as_ref() else {
            *guard = None;
            return Err(self.format_err(format!("channel {:?} has no schema: not written by segdoom", m.channel.topic)));
        };
        if schema.encoding != "protobuf" || m.channel.message_encoding != "protobuf" {
            let msg = format!(
                "channel {:?} is {:?} with a {:?} schema; segdoom logs are protobuf",
                m.channel.topic, m.channel.message_encoding, schema.encoding
            );
            *guard = None;
            return Err(self.format_err(msg));
        }
        if !KNOWN_TYPES.contains(&schema.name.as_str()) {
            let msg =
                format!("channel {:?} carries {:?}, which is no segdoom message type", m.channel.topic, schema.name);
            *guard = None;
            return Err(self.format_err(msg));
        }
        self.count += 1;
        Ok(Some((m.channel.topic.clone(), schema.name.clone(), m.log_time, PyBytes::new(py, &m.data))))
    }

    /// Why the file ended early (set once iteration has stopped), or None.
    #[getter]
    fn truncated(&self) -> Option<String> {
        self.truncated.clone()
    }

    /// Messages read so far.
    #[getter]
    fn count(&self) -> u64 {
        self.count
    }

    /// The file.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }
}

/// The Rust half of the `segdoom` package; import `segdoom.codec`,
/// `segdoom.logs` or `segdoom.sb3` instead.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(encode, m)?)?;
    m.add_function(wrap_pyfunction!(encode_batch, m)?)?;
    m.add_function(wrap_pyfunction!(encode_concat, m)?)?;
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(decode_batch, m)?)?;
    m.add_function(wrap_pyfunction!(decode_gather, m)?)?;
    m.add_function(wrap_pyfunction!(decode_frames, m)?)?;
    m.add_class::<PyEncodedFrame>()?;
    m.add_class::<GameVariables>()?;
    m.add_class::<CaptureFrame>()?;
    m.add_class::<LogReader>()?;
    m.add("THESIS_NUM_CLASSES", segdoom_codec::THESIS_NUM_CLASSES)?;
    m.add("MAX_FRAME_BYTES", segdoom_codec::MAX_FRAME_BYTES)?;
    m.add("MASK_CODECS", MaskCodec::ALL.iter().map(|c| c.name()).collect::<Vec<_>>())?;
    m.add("IMAGE_CODECS", ImageCodec::ALL.iter().map(|c| c.name()).collect::<Vec<_>>())?;
    Ok(())
}
