//! `segv1`, segdoom's default mask codec: runs of the pixels that differ from
//! the row above.
//!
//! Why: in a Doom frame 70-75 % of rows equal the row above (ViZDoom has no
//! pitch, so wall edges are vertical), and where a row differs it differs in a
//! few short stretches at sloped wall tops and sprites. The thesis RLE pays
//! 5 bytes for every horizontal run (~200-270 runs a frame); coding only the
//! differences to the row above needs ~60 short sections a frame. Measured on
//! Map 1 frames with `segdoom codec bench`.
//!
//! The mask is taken flattened row-major; the *prediction* of pixel `p` is
//! pixel `p - width` (the pixel above), or class 0 in the first row. The stream
//! is a sequence of sections:
//!
//! ```text
//! section := varint(copy << 1 | multi)      copy pixels equal to their prediction
//!            [ varint(count) if multi ]     count >= 2 runs follow, else 1 run
//!            run*                           (absent when the copy reaches the end)
//! run     := byte(value << 4 | len4)        len4 in 1..=15 is the length;
//!            [ varint(len - 16) if len4 == 0 ]
//! ```
//!
//! The stream ends exactly when the frame is full; data that stops early or
//! runs past the frame is an error. Values are 4 bits, so at most 16 classes.

use crate::varint::{self, VarintError};
use crate::{CodecError, Result};

const CODEC: &str = "segv1";

/// Length of the longest prefix of `a` equal to the same prefix of `b`.
///
/// This scan is most of the encoder's time (it touches every copied pixel),
/// so it compares 32-byte blocks as fixed-size arrays, which the compiler
/// turns into a few vector compares with no bounds checks, and only looks for
/// the exact byte inside the first block that differs.
#[inline]
fn common_prefix(a: &[u8], b: &[u8]) -> usize {
    const BLOCK: usize = 32;
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut i = 0;
    for (ca, cb) in a.chunks_exact(BLOCK).zip(b.chunks_exact(BLOCK)) {
        let (ca, cb): (&[u8; BLOCK], &[u8; BLOCK]) = match (ca.try_into(), cb.try_into()) {
            (Ok(x), Ok(y)) => (x, y),
            _ => break,
        };
        if ca != cb {
            break;
        }
        i += BLOCK;
    }
    while i + 8 <= n {
        let x = u64::from_le_bytes(a[i..i + 8].try_into().unwrap_or_default())
            ^ u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or_default());
        if x != 0 {
            return i + (x.trailing_zeros() / 8) as usize;
        }
        i += 8;
    }
    while i < n && a[i] == b[i] {
        i += 1;
    }
    i
}

/// Length of the longest prefix of `a` that is all zero.
#[inline]
fn zero_prefix(a: &[u8]) -> usize {
    const ZEROS: [u8; 64] = [0; 64];
    let mut i = 0;
    while i < a.len() {
        let k = (a.len() - i).min(64);
        let c = common_prefix(&a[i..i + k], &ZEROS[..k]);
        i += c;
        if c < k {
            break;
        }
    }
    i
}

/// Pixels from `pos` on that equal their prediction.
#[inline]
fn copy_len(mask: &[u8], width: usize, pos: usize) -> usize {
    let mut p = pos;
    if p < width {
        let z = zero_prefix(&mask[p..width]);
        p += z;
        if p < width {
            return p - pos;
        }
    }
    p + common_prefix(&mask[p..], &mask[p - width..]) - pos
}

#[inline]
fn predicted(mask: &[u8], width: usize, p: usize) -> u8 {
    if p < width { 0 } else { mask[p - width] }
}

fn put_run(out: &mut Vec<u8>, value: u8, len: usize) {
    if len < 16 {
        out.push(value << 4 | len as u8);
    } else {
        out.push(value << 4);
        varint::put(out, (len - 16) as u64);
    }
}

/// Encodes `mask` (shape validated by the caller), checking ids on the way.
pub(crate) fn encode(mask: &[u8], width: usize, num_classes: u32, out: &mut Vec<u8>) -> Result<()> {
    if num_classes > 16 {
        return Err(CodecError::Classes { codec: CODEC, num_classes, why: "values are packed in 4 bits" });
    }
    let n = mask.len();
    let mut pos = 0;
    loop {
        let copy = copy_len(mask, width, pos);
        pos += copy;
        if pos == n {
            varint::put(out, (copy as u64) << 1);
            return Ok(());
        }
        // The literal section ends at the next pixel equal to its prediction.
        let mut end = pos + 1;
        while end < n && mask[end] != predicted(mask, width, end) {
            end += 1;
        }
        let lit = &mask[pos..end];
        // The only check the ids need (see MaskCodec::encode): copies repeat
        // checked pixels, and the first row's copies are zeros.
        if let Some(&id) = lit.iter().find(|&&v| u32::from(v) >= num_classes) {
            return Err(CodecError::ClassOutOfRange { codec: CODEC, id: id.into(), num_classes });
        }
        let count = 1 + lit.windows(2).filter(|w| w[0] != w[1]).count();
        varint::put(out, (copy as u64) << 1 | u64::from(count > 1));
        if count > 1 {
            varint::put(out, count as u64);
        }
        let mut start = 0;
        for i in 1..=lit.len() {
            if i == lit.len() || lit[i] != lit[start] {
                put_run(out, lit[start], i - start);
                start = i;
            }
        }
        pos = end;
        if pos == n {
            return Ok(());
        }
    }
}

/// Writes `len` predicted pixels at `pos`.
#[inline]
fn fill_predicted(out: &mut [u8], width: usize, mut pos: usize, len: usize) {
    let end = pos + len;
    if pos < width {
        let z = end.min(width);
        out[pos..z].fill(0);
        pos = z;
    }
    // Copy from the row above in chunks of at most `width`, so each chunk's
    // source is already final when it is read.
    while pos < end {
        let k = (end - pos).min(width);
        out.copy_within(pos - width..pos - width + k, pos);
        pos += k;
    }
}

fn truncated(data: &[u8], offset: usize) -> CodecError {
    CodecError::Truncated { codec: CODEC, offset, len: data.len() }
}

fn malformed(data: &[u8], width: usize, n: usize, why: &'static str) -> CodecError {
    CodecError::BadLength {
        codec: CODEC,
        len: data.len(),
        height: (n / width.max(1)) as u32,
        width: width as u32,
        channels: 1,
        why,
    }
}

/// Reads a varint as a codec error.
fn read_varint(data: &[u8], i: &mut usize, width: usize, n: usize) -> Result<u64> {
    varint::get(data, i).map_err(|e| match e {
        VarintError::TooLong => malformed(data, width, n, "varint longer than 5 bytes"),
        VarintError::Truncated => truncated(data, data.len()),
    })
}

/// A stretch of the frame as the stream describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Span {
    /// `len` pixels equal to their prediction (the pixel above; 0 in row 0).
    Copy(usize),
    /// `len` pixels of class `value`.
    Run(u8, usize),
}

/// Walks the stream of a frame of `n` pixels, checking it whole, and calls
/// `f` with each span in order; on success the spans sum to exactly `n` (on
/// error `f` may have seen the spans before the fault). This is the one
/// parser: the host decoder fills pixels from it, and device-side decoding
/// (`segdoom_policy::obs::MaskDecode::Device`, through
/// [`crate::append_spans`]) ships the spans instead.
pub fn for_each_span(data: &[u8], width: usize, num_classes: u32, n: usize, mut f: impl FnMut(Span)) -> Result<()> {
    if num_classes > 16 {
        return Err(CodecError::Classes { codec: CODEC, num_classes, why: "values are packed in 4 bits" });
    }
    let over = |covered: u64| CodecError::RunsDoNotSum { codec: CODEC, covered, expected: n as u64 };
    let mut pos = 0usize;
    let mut i = 0usize;
    loop {
        if i == data.len() {
            return Err(truncated(data, i));
        }
        let head = read_varint(data, &mut i, width, n)?;
        let copy = head >> 1;
        if copy > (n - pos) as u64 {
            return Err(over(pos as u64 + copy));
        }
        if copy > 0 {
            f(Span::Copy(copy as usize));
        }
        pos += copy as usize;
        if pos == n {
            if head & 1 != 0 {
                return Err(malformed(data, width, n, "runs announced after the frame is full"));
            }
            if i != data.len() {
                return Err(CodecError::TrailingBytes { codec: CODEC, extra: data.len() - i });
            }
            return Ok(());
        }
        let count = if head & 1 == 1 {
            let c = read_varint(data, &mut i, width, n)?;
            if c < 2 || c > (n - pos) as u64 {
                return Err(malformed(data, width, n, "section run count out of range"));
            }
            c as usize
        } else {
            1
        };
        for index in 0..count {
            let b = *data.get(i).ok_or_else(|| truncated(data, i))?;
            i += 1;
            let value = b >> 4;
            if u32::from(value) >= num_classes {
                return Err(CodecError::ClassOutOfRange { codec: CODEC, id: value.into(), num_classes });
            }
            let len = match b & 0x0f {
                0 => read_varint(data, &mut i, width, n)? + 16,
                l => u64::from(l),
            };
            if len == 0 {
                return Err(CodecError::EmptyRun { codec: CODEC, index });
            }
            if len > (n - pos) as u64 {
                return Err(over(pos as u64 + len));
            }
            f(Span::Run(value, len as usize));
            pos += len as usize;
        }
        if pos == n {
            if i != data.len() {
                return Err(CodecError::TrailingBytes { codec: CODEC, extra: data.len() - i });
            }
            return Ok(());
        }
    }
}

/// Decodes into `out` (exactly the frame's pixels).
pub(crate) fn decode(data: &[u8], width: usize, num_classes: u32, out: &mut [u8]) -> Result<()> {
    let mut pos = 0usize;
    for_each_span(data, width, num_classes, out.len(), |span| match span {
        Span::Copy(len) => {
            fill_predicted(out, width, pos, len);
            pos += len;
        }
        Span::Run(value, len) => {
            out[pos..pos + len].fill(value);
            pos += len;
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(mask: &[u8], width: usize) -> Vec<u8> {
        let mut enc = Vec::new();
        encode(mask, width, 16, &mut enc).expect("encode");
        let mut dec = vec![0xAA; mask.len()];
        decode(&enc, width, 16, &mut dec).expect("decode");
        assert_eq!(dec, mask);
        enc
    }

    #[test]
    fn uniform_frame_is_one_section() {
        assert_eq!(round_trip(&[0; 144 * 256], 256).len(), 3);
        // All class 1: the first row is a literal run, the rest copies it.
        let enc = round_trip(&[1; 144 * 256], 256);
        assert_eq!(enc, [0, 0x10, 240, 1, 0x80, 0xBC, 0x04], "one run then one copy");
    }

    #[test]
    fn vertical_edges_cost_nothing_after_the_first_row() {
        let mut m = vec![0u8; 120 * 256];
        for row in m.chunks_mut(256) {
            row[100..180].fill(1);
        }
        let enc = round_trip(&m, 256);
        assert!(enc.len() <= 8, "{} bytes", enc.len());
    }

    #[test]
    fn copies_longer_than_a_row_and_short_frames() {
        round_trip(&[3, 3, 3, 3, 3, 3], 2);
        round_trip(&[1], 1);
        round_trip(&[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15], 4);
    }
}
