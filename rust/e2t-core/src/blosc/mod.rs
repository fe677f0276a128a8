//! Reading parts of Blosc-compressed chunks: the loaders' decode path.
//!
//! A Blosc (format 2, c-blosc 1.x, the `blosc` codec of Zarr v3) buffer is a header,
//! a table of block offsets, and independently compressed blocks. `blosc_getitem`
//! decompresses only the blocks that hold a range of items, so a window of a long
//! chunk costs the blocks it touches, not the chunk.
//!
//! e2t stores 2-D arrays channel-major inside each chunk (a `transpose` codec): a chunk
//! of `rows` samples and `cols` channels holds channel `c`'s samples at items
//! `c*rows .. (c+1)*rows`. [`gather_rows`] copies rows `r0..r1` of every channel into
//! a channel-major destination, one `getitem` per channel.
//!
//! Every buffer is validated (`blosc_cbuffer_validate`: the header's sizes against the
//! buffer's length) before any decompression; decoding never reads past the buffer.
//!
//! The loaders decode in batches: [`gather_windows`] (rows of many chunks into the
//! windows of one output) and [`decompress_into`] (whole chunks into their own outputs),
//! each split between threads that own disjoint parts of the output.

use std::fmt;
use std::os::raw::{c_int, c_void};

mod batch;

pub use batch::{decompress_into, gather_windows, BatchError, GatherTask};

/// What went wrong decoding a chunk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BloscError {
    /// The buffer is not a valid Blosc buffer (or its header disagrees with its length).
    Invalid(&'static str),
    /// The chunk's shape does not match the request.
    Shape(String),
    /// c-blosc reported an error code while decompressing.
    Decode(i32),
}

impl fmt::Display for BloscError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BloscError::Invalid(why) => write!(f, "not a valid Blosc buffer: {why}"),
            BloscError::Shape(why) => write!(f, "{why}"),
            BloscError::Decode(code) => write!(f, "Blosc decompression failed (code {code})"),
        }
    }
}

impl std::error::Error for BloscError {}

/// A validated Blosc buffer.
#[derive(Debug, Clone, Copy)]
pub struct Chunk<'a> {
    src: &'a [u8],
    nbytes: usize,
    typesize: usize,
}

impl<'a> Chunk<'a> {
    /// Check `src` and read its header.
    pub fn new(src: &'a [u8]) -> Result<Self, BloscError> {
        if src.len() < 16 {
            return Err(BloscError::Invalid("shorter than its 16-byte header"));
        }
        if src[0] != 2 {
            return Err(BloscError::Invalid("unknown format version (not Blosc 1)"));
        }
        let mut nbytes: usize = 0;
        // SAFETY: src is a live slice of src.len() bytes; blosc only reads the header.
        let rc = unsafe {
            blosc_src::blosc_cbuffer_validate(src.as_ptr() as *const c_void, src.len(), &mut nbytes)
        };
        if rc != 0 {
            return Err(BloscError::Invalid(
                "header sizes disagree with the buffer length",
            ));
        }
        let typesize = src[3] as usize;
        if typesize == 0 {
            return Err(BloscError::Invalid("type size 0"));
        }
        Ok(Chunk {
            src,
            nbytes,
            typesize,
        })
    }

    /// Decompressed size in bytes.
    pub fn nbytes(&self) -> usize {
        self.nbytes
    }

    /// Item size the buffer was shuffled with.
    pub fn typesize(&self) -> usize {
        self.typesize
    }

    /// Items `start..start + n` (in units of the type size) into `dest`
    /// (`n * typesize` bytes).
    pub fn get_items(&self, start: usize, n: usize, dest: &mut [u8]) -> Result<(), BloscError> {
        let ts = self.typesize;
        let end = start
            .checked_add(n)
            .ok_or(BloscError::Invalid("item range overflows"))?;
        if end.checked_mul(ts).is_none_or(|b| b > self.nbytes) {
            return Err(BloscError::Shape(format!(
                "items {start}..{end} of {ts} bytes lie outside a chunk of {} bytes",
                self.nbytes
            )));
        }
        if dest.len() != n * ts {
            return Err(BloscError::Shape(format!(
                "destination of {} bytes for {n} items of {ts} bytes",
                dest.len()
            )));
        }
        if n == 0 {
            return Ok(());
        }
        let (start, n) = (
            c_int::try_from(start).map_err(|_| BloscError::Invalid("item index too large"))?,
            c_int::try_from(n).map_err(|_| BloscError::Invalid("item count too large"))?,
        );
        // SAFETY: the buffer was validated (its header's compressed size equals or is
        // below its length), the range lies inside the decompressed size, and dest has
        // exactly n*typesize bytes. blosc_getitem uses a local context (thread-safe).
        let rc = unsafe {
            blosc_src::blosc_getitem(
                self.src.as_ptr() as *const c_void,
                start,
                n,
                dest.as_mut_ptr() as *mut c_void,
            )
        };
        if rc < 0 {
            return Err(BloscError::Decode(rc));
        }
        if rc as usize != dest.len() {
            return Err(BloscError::Decode(rc));
        }
        Ok(())
    }

    /// The whole decompressed buffer.
    pub fn decompress(&self) -> Result<Vec<u8>, BloscError> {
        let mut out = vec![0u8; self.nbytes];
        self.get_items(0, self.nbytes / self.typesize, &mut out)?;
        Ok(out)
    }
}

/// Rows `rows_wanted` of a channel-major chunk of `rows` rows and `cols` channels of
/// f32 into `dest`, a channel-major block of `cols` rows of `stride` values: channel
/// `c`'s values go to `dest[c*stride + offset ..][..rows_wanted.len()]`.
pub fn gather_rows(
    chunk: &Chunk<'_>,
    rows: usize,
    cols: usize,
    rows_wanted: std::ops::Range<usize>,
    dest: &mut [f32],
    stride: usize,
    offset: usize,
) -> Result<(), BloscError> {
    let (r0, r1) = (rows_wanted.start, rows_wanted.end);
    if chunk.typesize != 4 {
        return Err(BloscError::Shape(format!(
            "chunk shuffled with type size {}, expected 4 (float32)",
            chunk.typesize
        )));
    }
    if rows.checked_mul(cols).and_then(|v| v.checked_mul(4)) != Some(chunk.nbytes) {
        return Err(BloscError::Shape(format!(
            "chunk holds {} bytes, expected {rows} x {cols} float32",
            chunk.nbytes
        )));
    }
    if r0 > r1 || r1 > rows {
        return Err(BloscError::Shape(format!(
            "rows {r0}..{r1} outside 0..{rows}"
        )));
    }
    let n = r1 - r0;
    if offset.checked_add(n).is_none_or(|e| e > stride)
        || cols.checked_mul(stride).is_none_or(|m| dest.len() < m)
    {
        return Err(BloscError::Shape(format!(
            "destination of {} values too small for {cols} x {stride} (offset {offset}, {n} rows)",
            dest.len()
        )));
    }
    for c in 0..cols {
        let out = &mut dest[c * stride + offset..c * stride + offset + n];
        chunk.get_items(c * rows + r0, n, bytes_mut(out))?;
    }
    Ok(())
}

/// Compress `data` (for tests and benchmarks; the store is written by zarr-python).
/// `cname`: "lz4", "lz4hc", "zstd", "blosclz"; `shuffle`: 0 none, 1 byte, 2 bit.
pub fn compress(
    data: &[u8],
    typesize: usize,
    cname: &str,
    clevel: i32,
    shuffle: i32,
    blocksize: usize,
) -> Result<Vec<u8>, BloscError> {
    let cname = std::ffi::CString::new(cname).map_err(|_| BloscError::Invalid("bad codec name"))?;
    let mut out = vec![0u8; data.len() + 16];
    // SAFETY: sizes passed are the slices' lengths; the context variant is thread-safe.
    let rc = unsafe {
        blosc_src::blosc_compress_ctx(
            clevel,
            shuffle,
            typesize,
            data.len(),
            data.as_ptr() as *const c_void,
            out.as_mut_ptr() as *mut c_void,
            out.len(),
            cname.as_ptr(),
            blocksize,
            1,
        )
    };
    if rc <= 0 {
        return Err(BloscError::Decode(rc));
    }
    out.truncate(rc as usize);
    Ok(out)
}

/// The bytes of f32 values, the view `get_items` writes into.
pub(crate) fn bytes_mut(x: &mut [f32]) -> &mut [u8] {
    // SAFETY: f32 has no invalid bit patterns and no padding; the byte view covers
    // exactly `x` and borrows it mutably for its lifetime.
    unsafe { std::slice::from_raw_parts_mut(x.as_mut_ptr() as *mut u8, std::mem::size_of_val(x)) }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(super) fn signal(rows: usize, cols: usize) -> Vec<f32> {
        // channel-major, smooth plus a little structure
        (0..cols * rows)
            .map(|k| {
                let (c, t) = (k / rows, k % rows);
                ((t as f32) * 0.01 * (c + 1) as f32).sin() + (t % 7) as f32 * 1e-3
            })
            .collect()
    }

    pub(super) fn bytes(x: &[f32]) -> Vec<u8> {
        x.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn gather_equals_slicing_for_every_codec_and_range() {
        let (rows, cols) = (3000, 5);
        let x = signal(rows, cols);
        for (cname, shuffle, block) in [
            ("lz4hc", 1, 4096),
            ("zstd", 1, 8192),
            ("lz4", 2, 0),
            ("blosclz", 0, 512),
        ] {
            let buf = compress(&bytes(&x), 4, cname, 5, shuffle, block).unwrap();
            let chunk = Chunk::new(&buf).unwrap();
            assert_eq!(chunk.nbytes(), rows * cols * 4);
            for (r0, r1) in [
                (0, rows),
                (0, 1),
                (1023, 1025),
                (2999, 3000),
                (500, 500),
                (17, 2900),
            ] {
                let (stride, off) = (r1 - r0 + 3, 2);
                let mut dest = vec![-1.0f32; cols * stride];
                gather_rows(&chunk, rows, cols, r0..r1, &mut dest, stride, off).unwrap();
                for c in 0..cols {
                    assert_eq!(
                        &dest[c * stride + off..c * stride + off + r1 - r0],
                        &x[c * rows + r0..c * rows + r1]
                    );
                    assert!(dest[c * stride..c * stride + off]
                        .iter()
                        .all(|&v| v == -1.0));
                }
            }
            assert_eq!(chunk.decompress().unwrap(), bytes(&x));
        }
    }

    #[test]
    fn bad_buffers_and_ranges_are_errors() {
        let x = signal(100, 2);
        let buf = compress(&bytes(&x), 4, "lz4", 5, 1, 0).unwrap();
        assert!(matches!(
            Chunk::new(&buf[..10]),
            Err(BloscError::Invalid(_))
        ));
        assert!(matches!(
            Chunk::new(&buf[..buf.len() - 1]),
            Err(BloscError::Invalid(_))
        ));
        let mut bad = buf.clone();
        bad[0] = 9;
        assert!(matches!(Chunk::new(&bad), Err(BloscError::Invalid(_))));
        let chunk = Chunk::new(&buf).unwrap();
        let mut dest = vec![0f32; 400];
        assert!(matches!(
            gather_rows(&chunk, 100, 2, 50..101, &mut dest, 200, 0),
            Err(BloscError::Shape(_))
        ));
        assert!(matches!(
            gather_rows(&chunk, 50, 4, 0..10, &mut dest, 200, 0),
            Err(BloscError::Shape(_))
        ));
        assert!(matches!(
            gather_rows(&chunk, 100, 2, 0..100, &mut dest, 200, 150),
            Err(BloscError::Shape(_))
        ));
        let mut few = vec![0u8; 8];
        assert!(matches!(
            chunk.get_items(199, 2, &mut few),
            Err(BloscError::Shape(_))
        ));
    }
}
