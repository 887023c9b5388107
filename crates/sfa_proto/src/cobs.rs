//! COBS (consistent overhead byte stuffing): encode into a caller's buffer, decode in place.

/// Worst-case COBS output length for `len` input bytes (no delimiter).
pub const fn cobs_max_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// COBS-encode `src` into `dst` (no delimiter). Returns the encoded length, or None when `dst`
/// is shorter than `cobs_max_len(src.len())`. The output contains no 0x00.
pub fn cobs_encode(src: &[u8], dst: &mut [u8]) -> Option<usize> {
    if dst.len() < cobs_max_len(src.len()) {
        return None;
    }
    let mut code_at = 0; // where the current block's code byte goes
    let mut out = 1;
    let mut code: u8 = 1; // 1 + bytes in the current block
    for &b in src {
        if b == 0 {
            dst[code_at] = code;
            code_at = out;
            out += 1;
            code = 1;
        } else {
            dst[out] = b;
            out += 1;
            code += 1;
            if code == 0xFF {
                dst[code_at] = code;
                code_at = out;
                out += 1;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    Some(out)
}

/// COBS-decode `buf[..len]` in place (the decoded data is never longer than the encoded).
/// Returns the decoded length, or None when the encoding is malformed (a 0x00 inside, or a
/// block running past the end).
pub fn cobs_decode_in_place(buf: &mut [u8], len: usize) -> Option<usize> {
    let len = len.min(buf.len());
    let (mut read, mut write) = (0, 0);
    while read < len {
        let code = buf[read];
        if code == 0 {
            return None;
        }
        read += 1;
        let block_end = read + usize::from(code) - 1;
        if block_end > len {
            return None;
        }
        buf.copy_within(read..block_end, write);
        if buf[write..write + (block_end - read)].contains(&0) {
            return None;
        }
        write += block_end - read;
        read = block_end;
        if code != 0xFF && read < len {
            buf[write] = 0;
            write += 1;
        }
    }
    Some(write)
}
