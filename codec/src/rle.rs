//! The thesis RLE layouts.
//!
//! Both work on the mask flattened row-major, exactly like the thesis' numpy
//! `rle()` (thesis appendix, "Vectorised RLE Implementation in NumPy"): runs
//! may cross row boundaries; run `i` has `values[i]`, `starts[i]`, `lengths[i]`.
//!
//! `rle` bytes: the run count as a varint, then `values` (u8 each), `starts`
//! and `lengths`, each in the smallest unsigned little-endian width that holds
//! the pixel count (u8 up to 255 pixels, u16 up to 65,535 — the thesis'
//! 144x256 — else u32). The three arrays are the thesis layout byte for byte;
//! the count (2 bytes at thesis sizes) is ours: without it a truncated frame
//! can be the valid encoding of another frame, and truncation must be an error.
//!
//! `rle4` (the thesis' RLE-EX) packs the values two per byte, the even run in
//! the low nibble; an odd count leaves the last high nibble zero. Needs at most
//! 16 classes.

use crate::varint::{self, VarintError};
use crate::{CodecError, MaskShape, Result};

/// Runs of a flattened mask as the thesis' numpy code returns them:
/// `(lengths, starts, values)`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Runs {
    /// Run lengths (`z` in the numpy code).
    pub lengths: Vec<u32>,
    /// Start positions (`p`).
    pub starts: Vec<u32>,
    /// Run values (`ia[i]`).
    pub values: Vec<u8>,
}

/// Calls `f(end)` for the last index of every run of `data`, in order: the
/// `i` of the numpy code (`where(ia[1:] != ia[:-1])`, plus `n - 1`).
///
/// Compares eight bytes at a time so the long uniform stretches of a mask cost
/// one load and one compare per word.
#[inline]
pub fn for_each_run_end(data: &[u8], mut f: impl FnMut(usize)) {
    let n = data.len();
    if n == 0 {
        return;
    }
    let mut i = 0;
    // Invariant: every run end before `i` has been reported.
    while i + 9 <= n {
        let a = u64::from_le_bytes(data[i..i + 8].try_into().unwrap_or_default());
        let b = u64::from_le_bytes(data[i + 1..i + 9].try_into().unwrap_or_default());
        let mut x = a ^ b;
        if x == 0 {
            i += 8;
            continue;
        }
        while x != 0 {
            let byte = x.trailing_zeros() / 8;
            f(i + byte as usize);
            // Clear the whole lowest non-zero byte.
            x &= !(0xffu64 << (byte * 8));
        }
        i += 8;
    }
    while i + 1 < n {
        if data[i] != data[i + 1] {
            f(i);
        }
        i += 1;
    }
    f(n - 1);
}

/// The thesis' `rle(mask.ravel())`.
pub fn runs(mask: &[u8]) -> Runs {
    let mut r = Runs::default();
    let mut start = 0usize;
    for_each_run_end(mask, |end| {
        r.values.push(mask[end]);
        r.starts.push(start as u32);
        r.lengths.push((end + 1 - start) as u32);
        start = end + 1;
    });
    r
}

/// Bytes per start/length for a frame of `pixels` pixels.
pub fn index_width(pixels: usize) -> usize {
    if pixels <= u8::MAX as usize {
        1
    } else if pixels <= u16::MAX as usize {
        2
    } else {
        4
    }
}

fn put_index(out: &mut Vec<u8>, width: usize, v: u32) {
    out.extend_from_slice(&v.to_le_bytes()[..width]);
}

fn get_index(data: &[u8], width: usize, i: usize) -> u32 {
    let b = &data[i * width..(i + 1) * width];
    match width {
        1 => u32::from(b[0]),
        2 => u32::from(u16::from_le_bytes([b[0], b[1]])),
        _ => u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
    }
}

fn encode_indices(r: &Runs, pixels: usize, out: &mut Vec<u8>) {
    let w = index_width(pixels);
    out.reserve(r.starts.len() * 2 * w);
    for &s in &r.starts {
        put_index(out, w, s);
    }
    for &l in &r.lengths {
        put_index(out, w, l);
    }
}

/// Thesis RLE. The caller has validated shape and classes.
pub(crate) fn encode(mask: &[u8], out: &mut Vec<u8>) {
    let r = runs(mask);
    varint::put(out, r.values.len() as u64);
    out.extend_from_slice(&r.values);
    encode_indices(&r, mask.len(), out);
}

/// Thesis RLE-EX.
pub(crate) fn encode4(mask: &[u8], num_classes: u32, out: &mut Vec<u8>) -> Result<()> {
    check_nibble_classes(num_classes)?;
    let r = runs(mask);
    varint::put(out, r.values.len() as u64);
    for pair in r.values.chunks(2) {
        out.push(pair[0] | (pair.get(1).copied().unwrap_or(0) << 4));
    }
    encode_indices(&r, mask.len(), out);
    Ok(())
}

fn check_nibble_classes(num_classes: u32) -> Result<()> {
    if num_classes > 16 {
        return Err(CodecError::Classes { codec: "rle4", num_classes, why: "values are packed in 4 bits" });
    }
    Ok(())
}

fn bad_length(codec: &'static str, len: usize, shape: MaskShape, why: &'static str) -> CodecError {
    CodecError::BadLength { codec, len, height: shape.height, width: shape.width, channels: 1, why }
}

/// Validates the runs and fills `out`. `value(i)` gives run `i`'s value.
fn fill_runs(
    codec: &'static str,
    count: usize,
    value: impl Fn(usize) -> u8,
    index: &[u8],
    width: usize,
    num_classes: u32,
    out: &mut [u8],
) -> Result<()> {
    let n = out.len();
    let (starts, lengths) = index.split_at(count * width);
    let mut pos = 0usize;
    for i in 0..count {
        let v = value(i);
        if u32::from(v) >= num_classes {
            return Err(CodecError::ClassOutOfRange { codec, id: v.into(), num_classes });
        }
        let start = get_index(starts, width, i) as usize;
        if start != pos {
            return Err(CodecError::BadStart { codec, index: i, start: start as u64, expected: pos as u64 });
        }
        let len = get_index(lengths, width, i) as usize;
        if len == 0 {
            return Err(CodecError::EmptyRun { codec, index: i });
        }
        let end = pos + len;
        if end > n {
            return Err(CodecError::RunsDoNotSum { codec, covered: end as u64, expected: n as u64 });
        }
        out[pos..end].fill(v);
        pos = end;
    }
    if pos != n {
        return Err(CodecError::RunsDoNotSum { codec, covered: pos as u64, expected: n as u64 });
    }
    Ok(())
}

/// Reads the run count and checks the rest is exactly `body(count)` bytes.
fn read_count(
    codec: &'static str,
    data: &[u8],
    shape: MaskShape,
    pixels: usize,
    body: impl Fn(usize) -> usize,
) -> Result<(usize, usize)> {
    let mut pos = 0;
    let count = varint::get(data, &mut pos).map_err(|e| match e {
        VarintError::TooLong => bad_length(codec, data.len(), shape, "run count varint longer than 5 bytes"),
        VarintError::Truncated => CodecError::Truncated { codec, offset: data.len(), len: data.len() },
    })?;
    if count == 0 || count > pixels as u64 {
        return Err(bad_length(codec, data.len(), shape, "run count is 0 or above the pixel count"));
    }
    let count = count as usize;
    let need = pos + body(count);
    if data.len() < need {
        return Err(CodecError::Truncated { codec, offset: data.len(), len: need });
    }
    if data.len() > need {
        return Err(CodecError::TrailingBytes { codec, extra: data.len() - need });
    }
    Ok((count, pos))
}

/// Decodes thesis RLE into `out` (exactly the frame's pixels).
pub(crate) fn decode(data: &[u8], shape: MaskShape, num_classes: u32, out: &mut [u8]) -> Result<()> {
    let w = index_width(out.len());
    let (count, header) = read_count("rle", data, shape, out.len(), |c| c * (1 + 2 * w))?;
    let (values, index) = data[header..].split_at(count);
    fill_runs("rle", count, |i| values[i], index, w, num_classes, out)
}

/// Decodes thesis RLE-EX into `out`.
pub(crate) fn decode4(data: &[u8], shape: MaskShape, num_classes: u32, out: &mut [u8]) -> Result<()> {
    check_nibble_classes(num_classes)?;
    let w = index_width(out.len());
    let (count, header) = read_count("rle4", data, shape, out.len(), |c| c.div_ceil(2) + 2 * w * c)?;
    let (packed, index) = data[header..].split_at(count.div_ceil(2));
    if count % 2 == 1 && packed[count / 2] >> 4 != 0 {
        return Err(bad_length("rle4", data.len(), shape, "padding nibble is not zero"));
    }
    let value = |i: usize| (packed[i / 2] >> ((i % 2) * 4)) & 0x0f;
    fill_runs("rle4", count, value, index, w, num_classes, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_runs(m: &[u8]) -> Runs {
        let mut r = Runs::default();
        let mut s = 0;
        for i in 0..m.len() {
            if i + 1 == m.len() || m[i] != m[i + 1] {
                r.values.push(m[i]);
                r.starts.push(s as u32);
                r.lengths.push((i + 1 - s) as u32);
                s = i + 1;
            }
        }
        r
    }

    #[test]
    fn word_scan_matches_naive_scan() {
        let mut m = vec![0u8; 1000];
        for (i, v) in m.iter_mut().enumerate() {
            *v = ((i * 7919) % 13 < 3) as u8 + (i % 97 == 0) as u8 * 5;
        }
        for len in [1, 2, 7, 8, 9, 15, 16, 17, 100, 1000] {
            assert_eq!(runs(&m[..len]), naive_runs(&m[..len]), "len {len}");
        }
        assert_eq!(runs(&[]), Runs::default());
    }

    #[test]
    fn index_width_fits_the_frame() {
        assert_eq!(index_width(255), 1);
        assert_eq!(index_width(256), 2);
        assert_eq!(index_width(144 * 256), 2);
        assert_eq!(index_width(65_536), 4);
    }
}
