//! The `volume.bin` format, the ingest stage's fast-reload copy of the volume: `magic | u32 header length | JSON
//! header (format version, geometry, dtype) | int16 little-endian samples`. The reader checks every length against
//! the file's size before allocating, and can hash the file while it reads it (so a cached ingest is hashed in
//! the pass that loads it).
//!
//! Only the file format: which files the ingest stage writes, and when, is [`super::ingest`]'s job.

use std::fs;
use std::io::{BufReader, Read, Write};
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::volume::{Geometry, Volume};

/// Format version of the ingest artifacts (`volume.bin`, `volume.nii.gz`, the manifest's metadata).
pub const INGEST_FORMAT_VERSION: u32 = 1;

/// Magic of `volume.bin`.
const VOLUME_MAGIC: &[u8; 8] = b"PPVOL\0\0\x01";

/// The JSON header of `volume.bin`.
#[derive(Debug, Serialize, Deserialize)]
struct VolumeHeader {
    format_version: u32,
    geometry: Geometry,
    dtype: String,
}

/// Write a volume as `magic | u32 header length | JSON header | int16 little-endian samples`.
pub fn write_volume_bin(w: &mut impl Write, v: &Volume) -> std::io::Result<()> {
    let header = serde_json::to_vec(&VolumeHeader {
        format_version: INGEST_FORMAT_VERSION,
        geometry: v.geometry.clone(),
        dtype: "int16-le".into(),
    })?;
    w.write_all(VOLUME_MAGIC)?;
    w.write_all(&(header.len() as u32).to_le_bytes())?;
    w.write_all(&header)?;
    let data = v.hu.as_slice().expect("volumes are contiguous");
    let mut buf = Vec::with_capacity(1 << 20);
    for chunk in data.chunks(1 << 19) {
        buf.clear();
        for s in chunk {
            buf.extend_from_slice(&s.to_le_bytes());
        }
        w.write_all(&buf)?;
    }
    Ok(())
}

/// Largest JSON header [`read_volume_bin`] accepts (a real one is a few hundred bytes).
const VOLUME_HEADER_MAX: u64 = 1 << 20;

/// Read a volume written by [`write_volume_bin`]. Every length is checked against the file's size before anything
/// is allocated: a damaged or foreign file is an error naming it, never a panic or a huge allocation.
pub fn read_volume_bin(path: &Path) -> Result<Volume> {
    Ok(read_volume_bin_hashed(path)?.0)
}

/// A reader that hashes what it reads (XXH3-128).
struct HashingReader<R: Read> {
    inner: R,
    hasher: xxhash_rust::xxh3::Xxh3,
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
}

/// [`read_volume_bin`], also returning the file's content hash ([`content_hash`]'s form), computed while reading
/// (the whole file is read: its size is checked against the header's grid).
pub fn read_volume_bin_hashed(path: &Path) -> Result<(Volume, String)> {
    let f = fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let file_len = f.metadata().with_context(|| format!("{}: cannot stat", path.display()))?.len();
    let mut r = BufReader::with_capacity(1 << 20, HashingReader { inner: f, hasher: xxhash_rust::xxh3::Xxh3::new() });
    let mut magic = [0u8; 8];
    r.read_exact(&mut magic).with_context(|| format!("{}: truncated", path.display()))?;
    if &magic != VOLUME_MAGIC {
        bail!("{}: not a portplan volume file", path.display());
    }
    let mut len = [0u8; 4];
    r.read_exact(&mut len).with_context(|| format!("{}: truncated header", path.display()))?;
    let header_len = u32::from_le_bytes(len) as u64;
    if header_len > VOLUME_HEADER_MAX || 12 + header_len > file_len {
        bail!("{}: header length {header_len} does not fit the file ({file_len} bytes)", path.display());
    }
    let mut header = vec![0u8; header_len as usize];
    r.read_exact(&mut header).with_context(|| format!("{}: truncated header", path.display()))?;
    let h: VolumeHeader = serde_json::from_slice(&header).with_context(|| format!("{}: bad header", path.display()))?;
    if h.format_version != INGEST_FORMAT_VERSION || h.dtype != "int16-le" {
        bail!("{}: volume format {} ({}) is not {}", path.display(), h.format_version, h.dtype, INGEST_FORMAT_VERSION);
    }
    let g = h.geometry;
    let samples = g.dims.iter().try_fold(1u64, |n, &d| n.checked_mul(d as u64)).filter(|&n| n > 0);
    let data_len = file_len - 12 - header_len;
    if samples.and_then(|n| n.checked_mul(2)) != Some(data_len) {
        bail!(
            "{}: the header's grid {:?} does not match the {data_len} bytes of samples in the file",
            path.display(),
            g.dims
        );
    }
    if !(g.spacing.iter().chain(g.origin.iter()).chain(g.axes.iter().flatten()).all(|v| v.is_finite())
        && g.spacing.iter().all(|&v| v > 0.0))
    {
        bail!("{}: the header's geometry has a non-finite or non-positive value", path.display());
    }
    let mut data = vec![0i16; g.len()];
    let mut buf = vec![0u8; 1 << 20];
    for chunk in data.chunks_mut(1 << 19) {
        let b = &mut buf[..chunk.len() * 2];
        r.read_exact(b).with_context(|| format!("{}: truncated volume data", path.display()))?;
        for (s, c) in chunk.iter_mut().zip(b.chunks_exact(2)) {
            *s = i16::from_le_bytes([c[0], c[1]]);
        }
    }
    let hu = ndarray::Array3::from_shape_vec(g.shape(), data)?;
    let mut rest = Vec::new();
    r.read_to_end(&mut rest)?;
    let hash = format!("{:032x}", r.get_ref().hasher.digest128());
    Ok((Volume { geometry: g, hu }, hash))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn volume_bin_round_trip_and_truncation_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let g = Geometry {
            dims: [3, 2, 4],
            spacing: [0.5, 0.5, 2.0],
            origin: [1.0, 2.0, 3.0],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let hu = ndarray::Array3::from_shape_fn(g.shape(), |(k, j, i)| (k * 100 + j * 10 + i) as i16 - 1000);
        let v = Volume { geometry: g, hu };
        let p = dir.path().join("v.bin");
        let mut f = fs::File::create(&p).unwrap();
        write_volume_bin(&mut f, &v).unwrap();
        drop(f);
        let back = read_volume_bin(&p).unwrap();
        assert_eq!(back.hu, v.hu);
        assert_eq!(back.geometry, v.geometry);
        let len = fs::metadata(&p).unwrap().len();
        fs::OpenOptions::new().write(true).open(&p).unwrap().set_len(len - 3).unwrap();
        assert!(read_volume_bin(&p).is_err());
    }
}
