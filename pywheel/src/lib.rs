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

mod logs;

use prost::Message as _;
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyTuple};
use segdoom_codec::{CodecError, FrameKind, ImageCodec, MaskCodec, MaskShape, checked_frame_bytes};
use segdoom_proto::v1;

use self::logs::{CaptureFrame, GameVariables, LogReader};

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
