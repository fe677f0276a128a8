//! CRC32C checksums as Zarr v3 stores them: the `crc32c` codec appends the CRC32C
//! (Castagnoli) of the bytes before it, 4 bytes little-endian; the sharding codec's
//! index ends the same way (`index_codecs = [bytes, crc32c]`).
//!
//! The checksum is computed by the `crc32c` crate (SSE 4.2 / ARMv8 CRC instructions
//! where the CPU has them, a table otherwise).

use std::fmt;

/// A buffer whose trailing checksum does not match its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChecksumError {
    /// Shorter than the 4-byte checksum.
    TooShort(usize),
    /// The stored and the computed checksum differ.
    Mismatch { stored: u32, computed: u32 },
}

impl fmt::Display for ChecksumError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ChecksumError::TooShort(n) => {
                write!(f, "{n} bytes: shorter than its 4-byte CRC32C checksum")
            }
            ChecksumError::Mismatch { stored, computed } => write!(
                f,
                "CRC32C checksum mismatch (stored {stored:#010x}, computed {computed:#010x}): the bytes are corrupt"
            ),
        }
    }
}

impl std::error::Error for ChecksumError {}

/// CRC32C of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    crc32c::crc32c(data)
}

/// `data` without its trailing checksum, if the checksum matches.
pub fn verified(data: &[u8]) -> Result<&[u8], ChecksumError> {
    if data.len() < 4 {
        return Err(ChecksumError::TooShort(data.len()));
    }
    let (body, tail) = data.split_at(data.len() - 4);
    let stored = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
    let computed = crc32c(body);
    if stored != computed {
        return Err(ChecksumError::Mismatch { stored, computed });
    }
    Ok(body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        // RFC 3720 (iSCSI) B.4 test vectors, and the usual check value
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xFFu8; 32]), 0x62A8_AB43);
        let inc: Vec<u8> = (0u8..32).collect();
        assert_eq!(crc32c(&inc), 0x46DD_794E);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn verified_strips_a_good_checksum_and_catches_any_flipped_bit() {
        let body: Vec<u8> = (0..1000u32).map(|k| (k * 7 + 3) as u8).collect();
        let mut buf = body.clone();
        buf.extend_from_slice(&crc32c(&body).to_le_bytes());
        assert_eq!(verified(&buf).unwrap(), &body[..]);
        for bit in [0usize, 9, 4000, 8 * 1000 + 5] {
            let mut bad = buf.clone();
            bad[bit / 8] ^= 1 << (bit % 8);
            assert!(matches!(
                verified(&bad),
                Err(ChecksumError::Mismatch { .. })
            ));
        }
        assert_eq!(verified(&buf[..3]), Err(ChecksumError::TooShort(3)));
    }
}
