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

/// Reads a varint at `*pos`, advancing it. `None` if truncated or longer than
/// 5 bytes (values above `u32::MAX` never occur in a valid frame).
#[inline]
pub(crate) fn get(data: &[u8], pos: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..35).step_by(7) {
        let byte = *data.get(*pos)?;
        *pos += 1;
        v |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    #[test]
    fn round_trip_and_limits() {
        for v in [0u64, 1, 127, 128, 255, 16_383, 16_384, 36_864, u32::MAX as u64] {
            let mut buf = Vec::new();
            super::put(&mut buf, v);
            let mut pos = 0;
            assert_eq!(super::get(&buf, &mut pos), Some(v));
            assert_eq!(pos, buf.len());
            let mut pos = 0;
            assert_eq!(super::get(&buf[..buf.len() - 1], &mut pos), None, "truncated {v}");
        }
        let mut pos = 0;
        assert_eq!(super::get(&[0xff; 6], &mut pos), None, "overlong");
    }
}
