//! LEB128 unsigned varints, bounded to `u32`-sized values.

/// Appends `v` as LEB128.
#[inline]
pub(crate) fn put(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Why a varint could not be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum VarintError {
    /// The data ends inside the varint.
    Truncated,
    /// More than 5 bytes: no valid frame holds a value above `u32::MAX`.
    TooLong,
}

/// Reads a varint at `*pos`, advancing it.
#[inline]
pub(crate) fn get(data: &[u8], pos: &mut usize) -> Result<u64, VarintError> {
    let mut v = 0u64;
    for shift in (0..35).step_by(7) {
        let byte = *data.get(*pos).ok_or(VarintError::Truncated)?;
        *pos += 1;
        v |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(VarintError::TooLong)
}

#[cfg(test)]
mod tests {
    #[test]
    fn round_trip_and_limits() {
        for v in [0u64, 1, 127, 128, 255, 16_383, 16_384, 36_864, u32::MAX as u64] {
            let mut buf = Vec::new();
            super::put(&mut buf, v);
            let mut pos = 0;
            assert_eq!(super::get(&buf, &mut pos), Ok(v));
            assert_eq!(pos, buf.len());
            let mut pos = 0;
            assert_eq!(super::get(&buf[..buf.len() - 1], &mut pos), Err(super::VarintError::Truncated), "{v}");
        }
        let mut pos = 0;
        assert_eq!(super::get(&[0xff; 6], &mut pos), Err(super::VarintError::TooLong));
    }
}
