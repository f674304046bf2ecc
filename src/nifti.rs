//! NIfTI-1 (`.nii.gz`) writing and reading, enough for the volumes and label maps the pipeline exchanges with
//! 3D Slicer, ITK-SNAP and TotalSegmentator.
//!
//! Written by hand rather than through the `nifti` crate because the header is where alignment goes wrong, and we
//! want every field we emit under our own eyes: the sform *and* the qform hold the same RAS affine (NIfTI is RAS,
//! DICOM is LPS: the first two rows of the LPS affine are negated), `xyzt_units` says millimetres, and the data are
//! stored with no scaling (`scl_slope = 0`), so int16 HU stay int16 HU. Compression runs in parallel: the data are cut
//! into chunks deflated independently (each ends on a sync flush) and joined into one valid gzip member, as pigz
//! does, so any gzip reader (zlib, Python, ITK) can read it.
//!
//! The reader handles the data types our inputs use (uint8, int16, uint16, int32, float32, float64) and applies
//! `scl_slope`/`scl_inter`; it reads single-file NIfTI-1 only (`.nii`, `.nii.gz`), not NIfTI-2 or `.hdr/.img` pairs.

use std::io::Read;

use rayon::prelude::*;

use crate::volume::{Geometry, Vec3};

/// NIfTI data type codes.
const DT_UINT8: i16 = 2;
const DT_INT16: i16 = 4;
const DT_INT32: i16 = 8;
const DT_FLOAT32: i16 = 16;
const DT_FLOAT64: i16 = 64;
const DT_UINT16: i16 = 512;

/// Errors reading a NIfTI file.
#[derive(Debug, thiserror::Error)]
pub enum NiftiError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not a NIfTI-1 file ({reason})")]
    Format { path: String, reason: String },
    #[error("{path}: NIfTI data type {code} is not supported (uint8, int16, uint16, int32, float32, float64 are)")]
    DataType { path: String, code: i16 },
}

/// Sample types we can write.
pub trait NiftiSample: Copy + Send + Sync {
    const CODE: i16;
    const BITS: i16;
    fn write_le(self, out: &mut Vec<u8>);
}

impl NiftiSample for i16 {
    const CODE: i16 = DT_INT16;
    const BITS: i16 = 16;
    fn write_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NiftiSample for u8 {
    const CODE: i16 = DT_UINT8;
    const BITS: i16 = 8;
    fn write_le(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

/// The 352-byte NIfTI-1 header (+ empty extension flag) for `geometry`.
pub fn header_bytes<T: NiftiSample>(geometry: &Geometry, description: &str) -> Vec<u8> {
    let mut h = vec![0u8; 352];
    let put_i16 = |h: &mut Vec<u8>, off: usize, v: i16| h[off..off + 2].copy_from_slice(&v.to_le_bytes());
    let put_i32 = |h: &mut Vec<u8>, off: usize, v: i32| h[off..off + 4].copy_from_slice(&v.to_le_bytes());
    let put_f32 = |h: &mut Vec<u8>, off: usize, v: f32| h[off..off + 4].copy_from_slice(&v.to_le_bytes());
    put_i32(&mut h, 0, 348);
    h[38] = b'r';
    let dims = [3i16, geometry.dims[0] as i16, geometry.dims[1] as i16, geometry.dims[2] as i16, 1, 1, 1, 1];
    for (n, d) in dims.iter().enumerate() {
        put_i16(&mut h, 40 + 2 * n, *d);
    }
    put_i16(&mut h, 70, T::CODE);
    put_i16(&mut h, 72, T::BITS);

    let ras = geometry.affine_ras();
    // Rotation part (unit columns) of the RAS affine.
    let mut r = [[0.0f64; 3]; 3];
    for row in 0..3 {
        for col in 0..3 {
            r[row][col] = ras[row][col] / geometry.spacing[col];
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    let qfac = if det < 0.0 { -1.0 } else { 1.0 };
    if qfac < 0.0 {
        for row in r.iter_mut() {
            row[2] = -row[2];
        }
    }
    let q = quaternion_from_rotation(&r);
    let pixdim = [qfac, geometry.spacing[0], geometry.spacing[1], geometry.spacing[2], 0.0, 0.0, 0.0, 0.0];
    for (n, p) in pixdim.iter().enumerate() {
        put_f32(&mut h, 76 + 4 * n, *p as f32);
    }
    put_f32(&mut h, 108, 352.0); // vox_offset
    put_f32(&mut h, 112, 0.0); // scl_slope 0: no scaling
    h[123] = 2; // xyzt_units: mm
    let desc = description.as_bytes();
    let n = desc.len().min(79);
    h[148..148 + n].copy_from_slice(&desc[..n]);
    put_i16(&mut h, 252, 1); // qform_code: scanner anatomical
    put_i16(&mut h, 254, 1); // sform_code: scanner anatomical
    put_f32(&mut h, 256, q[1] as f32);
    put_f32(&mut h, 260, q[2] as f32);
    put_f32(&mut h, 264, q[3] as f32);
    put_f32(&mut h, 268, ras[0][3] as f32);
    put_f32(&mut h, 272, ras[1][3] as f32);
    put_f32(&mut h, 276, ras[2][3] as f32);
    for row in 0..3 {
        for col in 0..4 {
            put_f32(&mut h, 280 + 16 * row + 4 * col, ras[row][col] as f32);
        }
    }
    h[344..348].copy_from_slice(b"n+1\0");
    h
}

/// Unit quaternion `[a, b, c, d]` (a >= 0) of a proper rotation matrix.
fn quaternion_from_rotation(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [(r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [(r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [(r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    [sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n]
}

/// Rotation matrix of a unit quaternion `[a, b, c, d]`.
fn rotation_from_quaternion(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [a, b, c, d] = q;
    [
        [a * a + b * b - c * c - d * d, 2.0 * (b * c - a * d), 2.0 * (b * d + a * c)],
        [2.0 * (b * c + a * d), a * a + c * c - b * b - d * d, 2.0 * (c * d - a * b)],
        [2.0 * (b * d - a * c), 2.0 * (c * d + a * b), a * a + d * d - c * c - b * b],
    ]
}

/// Encode a whole `.nii.gz` file (header + samples in `i`-fastest order) as gzip bytes, compressing in parallel.
///
/// Raw bytes are produced chunk by chunk inside the workers, so peak memory is the compressed output plus a few
/// chunks, not a second copy of the volume.
pub fn encode_nii_gz<T: NiftiSample>(geometry: &Geometry, samples: &[T], description: &str) -> Vec<u8> {
    assert_eq!(samples.len(), geometry.len(), "sample count does not match the geometry");
    let header = header_bytes::<T>(geometry, description);
    let width = T::BITS as usize / 8;
    let per_chunk = ((2 << 20) / width).max(1);
    let n_data = samples.len().div_ceil(per_chunk);
    gzip_parallel(1 + n_data, |n| {
        if n == 0 {
            return header.clone();
        }
        let c = &samples[(n - 1) * per_chunk..(n * per_chunk).min(samples.len())];
        let mut v = Vec::with_capacity(c.len() * width);
        for s in c {
            s.write_le(&mut v);
        }
        v
    })
}

/// One gzip member whose deflate stream is the concatenation of `n` independently compressed chunks, chunk `i`
/// being `chunk(i)`. Each chunk but the last ends with a sync flush (byte-aligned, non-final blocks), the last with
/// the final block; CRCs are combined. The header carries no time stamp, so the bytes are deterministic.
pub fn gzip_parallel(n: usize, chunk: impl Fn(usize) -> Vec<u8> + Sync) -> Vec<u8> {
    use flate2::{Compress, Compression, FlushCompress, Status};
    let last = n.saturating_sub(1);
    let parts: Vec<(Vec<u8>, crc32fast::Hasher, u64)> = (0..n)
        .into_par_iter()
        .map(|i| {
            let raw = chunk(i);
            let mut crc = crc32fast::Hasher::new();
            crc.update(&raw);
            let mut c = Compress::new(Compression::new(1), false);
            let mut out = Vec::with_capacity(raw.len() / 2 + 1024);
            let flush = if i == last { FlushCompress::Finish } else { FlushCompress::Sync };
            loop {
                if out.capacity() - out.len() < 64 {
                    out.reserve(raw.len() / 4 + 4096);
                }
                let consumed = c.total_in() as usize;
                let status = c.compress_vec(&raw[consumed..], &mut out, flush).expect("deflate of memory input");
                let all_in = c.total_in() as usize == raw.len();
                if i == last {
                    if status == Status::StreamEnd {
                        break;
                    }
                } else if all_in && out.capacity() - out.len() >= 64 {
                    // The flush completed with room to spare: nothing is pending.
                    break;
                }
            }
            (out, crc, raw.len() as u64)
        })
        .collect();
    let mut crc = crc32fast::Hasher::new();
    let mut total: u64 = 0;
    let mut out = Vec::with_capacity(parts.iter().map(|p| p.0.len()).sum::<usize>() + 18);
    out.extend_from_slice(&[0x1f, 0x8b, 8, 0, 0, 0, 0, 0, 0, 0xff]);
    for (d, c, len) in parts {
        out.extend_from_slice(&d);
        crc.combine(&c);
        total += len;
    }
    out.extend_from_slice(&crc.finalize().to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out
}

/// A NIfTI image as read back.
#[derive(Debug, Clone)]
pub struct NiftiImage {
    /// `[nx, ny, nz]`.
    pub dims: [usize; 3],
    /// Voxel sizes from `pixdim[1..4]`.
    pub pixdim: Vec3,
    /// sform as a row-major 4x4 RAS affine, if `sform_code > 0`.
    pub sform: Option<[[f64; 4]; 4]>,
    /// qform as a row-major 4x4 RAS affine, if `qform_code > 0`.
    pub qform: Option<[[f64; 4]; 4]>,
    pub datatype: i16,
    /// Samples, x fastest, scaling applied.
    pub data: Vec<f32>,
}

impl NiftiImage {
    /// The voxel-to-LPS geometry of this image (from the sform, else the qform), if its axes are orthogonal.
    pub fn geometry(&self) -> Option<Geometry> {
        let m = self.sform.or(self.qform)?;
        let mut axes = [[0.0; 3]; 3];
        let mut spacing = [0.0; 3];
        for a in 0..3 {
            let col = [-m[0][a], -m[1][a], m[2][a]];
            let n = (col[0] * col[0] + col[1] * col[1] + col[2] * col[2]).sqrt();
            if n == 0.0 {
                return None;
            }
            spacing[a] = n;
            axes[a] = [col[0] / n, col[1] / n, col[2] / n];
        }
        Some(Geometry { dims: self.dims, spacing, origin: [-m[0][3], -m[1][3], m[2][3]], axes })
    }
}

fn read_bytes(path: &std::path::Path) -> Result<Vec<u8>, NiftiError> {
    let p = path.display().to_string();
    let io = |source| NiftiError::Io { path: p.clone(), source };
    let raw = std::fs::read(path).map_err(io)?;
    Ok(if raw.starts_with(&[0x1f, 0x8b]) {
        let mut v = Vec::with_capacity(raw.len() * 4);
        flate2::read::MultiGzDecoder::new(&raw[..]).read_to_end(&mut v).map_err(io)?;
        v
    } else {
        raw
    })
}

fn fail(path: &std::path::Path, f: DecodeFail) -> NiftiError {
    let p = path.display().to_string();
    match f {
        DecodeFail::Format(reason) => NiftiError::Format { path: p, reason },
        DecodeFail::DataType(code) => NiftiError::DataType { path: p, code },
    }
}

/// Read a `.nii` or `.nii.gz` file.
pub fn read(path: &std::path::Path) -> Result<NiftiImage, NiftiError> {
    let bytes = read_bytes(path)?;
    decode(&bytes).map_err(|f| fail(path, f))
}

/// Read a uint8 label map as its LPS geometry and an `[k, j, i]` array, without a float copy.
pub fn read_labels(path: &std::path::Path) -> Result<(Geometry, ndarray::Array3<u8>), NiftiError> {
    let bytes = read_bytes(path)?;
    // Decode the header alone (no data) to get the geometry.
    let mut head = bytes[..bytes.len().min(352)].to_vec();
    if head.len() >= 348 {
        // Pretend the image has one voxel so that the header parses without the data.
        for a in 0..7 {
            head[42 + 2 * a..44 + 2 * a].copy_from_slice(&1i16.to_le_bytes());
        }
        head.resize(352 + 8, 0);
    }
    let mut hdr = decode(&head).map_err(|f| fail(path, f))?;
    if hdr.datatype != DT_UINT8 {
        return Err(NiftiError::DataType { path: path.display().to_string(), code: hdr.datatype });
    }
    let i16_at = |o: usize| i16::from_le_bytes([bytes[o], bytes[o + 1]]);
    hdr.dims = [i16_at(42).max(1) as usize, i16_at(44).max(1) as usize, i16_at(46).max(1) as usize];
    let geometry = hdr.geometry().ok_or_else(|| fail(path, DecodeFail::Format("no sform or qform".into())))?;
    let off = f32::from_le_bytes([bytes[108], bytes[109], bytes[110], bytes[111]]) as usize;
    let n = geometry.len();
    if off.checked_add(n).is_none_or(|end| bytes.len() < end) {
        return Err(fail(
            path,
            DecodeFail::Format(format!("{} data bytes, {} needed", bytes.len().saturating_sub(off), n)),
        ));
    }
    let arr = ndarray::Array3::from_shape_vec(geometry.shape(), bytes[off..off + n].to_vec())
        .map_err(|e| fail(path, DecodeFail::Format(e.to_string())))?;
    Ok((geometry, arr))
}

enum DecodeFail {
    Format(String),
    DataType(i16),
}

fn decode(b: &[u8]) -> Result<NiftiImage, DecodeFail> {
    if b.len() < 348 {
        return Err(DecodeFail::Format(format!("only {} bytes, a header needs 348", b.len())));
    }
    let i16_at = |o: usize| i16::from_le_bytes([b[o], b[o + 1]]);
    let i32_at = |o: usize| i32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    let f32_at = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as f64;
    if i32_at(0) != 348 {
        return Err(DecodeFail::Format(format!(
            "sizeof_hdr is {}, not 348 (big-endian files are not supported)",
            i32_at(0)
        )));
    }
    if &b[344..347] != b"n+1" {
        return Err(DecodeFail::Format("magic is not n+1 (only single-file NIfTI-1 is supported)".into()));
    }
    let ndim = i16_at(40);
    if !(1..=7).contains(&ndim) {
        return Err(DecodeFail::Format(format!("dim[0] = {ndim}")));
    }
    let mut dims = [1usize; 3];
    for a in 0..3 {
        if (a as i16) < ndim {
            dims[a] = i16_at(42 + 2 * a).max(1) as usize;
        }
    }
    let extra: usize = (3..ndim as usize)
        .try_fold(1usize, |n, a| n.checked_mul(i16_at(42 + 2 * a).max(1) as usize))
        .ok_or_else(|| DecodeFail::Format("the dimensions overflow".into()))?;
    let datatype = i16_at(70);
    let pixdim = [f32_at(80), f32_at(84), f32_at(88)];
    let qfac = if f32_at(76) < 0.0 { -1.0 } else { 1.0 };
    let vox_offset = f32_at(108) as usize;
    let slope = f32_at(112);
    let inter = f32_at(116);
    let qform_code = i16_at(252);
    let sform_code = i16_at(254);
    let sform = (sform_code > 0).then(|| {
        let mut m = [[0.0; 4]; 4];
        for row in 0..3 {
            for col in 0..4 {
                m[row][col] = f32_at(280 + 16 * row + 4 * col);
            }
        }
        m[3][3] = 1.0;
        m
    });
    let qform = (qform_code > 0).then(|| {
        let (qb, qc, qd) = (f32_at(256), f32_at(260), f32_at(264));
        let qa = (1.0 - (qb * qb + qc * qc + qd * qd)).max(0.0).sqrt();
        let r = rotation_from_quaternion([qa, qb, qc, qd]);
        let mut m = [[0.0; 4]; 4];
        for row in 0..3 {
            for col in 0..3 {
                let s = if col == 2 { pixdim[2] * qfac } else { pixdim[col] };
                m[row][col] = r[row][col] * s;
            }
        }
        m[0][3] = f32_at(268);
        m[1][3] = f32_at(272);
        m[2][3] = f32_at(276);
        m[3][3] = 1.0;
        m
    });
    let size = match datatype {
        DT_UINT8 => 1,
        DT_INT16 | DT_UINT16 => 2,
        DT_INT32 | DT_FLOAT32 => 4,
        DT_FLOAT64 => 8,
        other => return Err(DecodeFail::DataType(other)),
    };
    // Every length checked (a damaged header must be an error, never an overflow or a slice out of range).
    let n = dims.iter().try_fold(extra, |n, &d| n.checked_mul(d));
    let bytes_needed = n.and_then(|n| n.checked_mul(size));
    let need = bytes_needed.and_then(|m| m.checked_add(vox_offset));
    if vox_offset < 348 || need.is_none_or(|need| b.len() < need) {
        return Err(DecodeFail::Format(format!(
            "data are {} bytes from offset {vox_offset}, the header needs {}",
            b.len().saturating_sub(vox_offset),
            bytes_needed.map(|m| m.to_string()).unwrap_or_else(|| "more than can be addressed".into())
        )));
    }
    let need = need.expect("checked");
    let d = &b[vox_offset..need];
    let mut data: Vec<f32> = match datatype {
        DT_UINT8 => d.iter().map(|&v| v as f32).collect(),
        DT_INT16 => d.chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]]) as f32).collect(),
        DT_UINT16 => d.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f32).collect(),
        DT_INT32 => d.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect(),
        DT_FLOAT32 => d.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        _ => d.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect(),
    };
    data.truncate(dims[0] * dims[1] * dims[2]);
    if slope != 0.0 && !(slope == 1.0 && inter == 0.0) {
        for v in &mut data {
            *v = (*v as f64 * slope + inter) as f32;
        }
    }
    Ok(NiftiImage { dims, pixdim, sform, qform, datatype, data })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::cross;

    fn geometry() -> Geometry {
        // Oblique, anisotropic, head-first-supine-like grid.
        let a0 = [0.96, 0.28, 0.0];
        let a1 = [-0.28, 0.96, 0.0];
        Geometry {
            dims: [7, 5, 3],
            spacing: [0.7, 0.8, 2.5],
            origin: [-120.0, -80.5, 300.25],
            axes: [a0, a1, cross(a0, a1)],
        }
    }

    #[test]
    fn round_trip_preserves_samples_and_both_affines() {
        let g = geometry();
        let samples: Vec<i16> = (0..g.len() as i32).map(|v| (v * 37 - 1000) as i16).collect();
        let gz = encode_nii_gz(&g, &samples, "test");
        let mut raw = Vec::new();
        flate2::read::GzDecoder::new(&gz[..]).read_to_end(&mut raw).unwrap();
        let img = decode(&raw).ok().unwrap();
        assert_eq!(img.dims, g.dims);
        assert_eq!(img.datatype, DT_INT16);
        assert!(img.data.iter().zip(&samples).all(|(a, b)| *a == *b as f32));
        let want = g.affine_ras();
        for m in [img.sform.unwrap(), img.qform.unwrap()] {
            for r in 0..3 {
                for c in 0..4 {
                    assert!((m[r][c] - want[r][c]).abs() < 1e-4, "affine[{r}][{c}] {} vs {}", m[r][c], want[r][c]);
                }
            }
        }
        let back = img.geometry().unwrap();
        for a in 0..3 {
            assert!((back.origin[a] - g.origin[a]).abs() < 1e-4);
            assert!((back.spacing[a] - g.spacing[a]).abs() < 1e-5);
        }
    }

    #[test]
    fn label_maps_read_back_as_u8() {
        let g = geometry();
        let labels: Vec<u8> = (0..g.len()).map(|v| (v % 251) as u8).collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.nii.gz");
        std::fs::write(&p, encode_nii_gz(&g, &labels, "labels")).unwrap();
        let (g2, arr) = read_labels(&p).unwrap();
        assert_eq!(g2.dims, g.dims);
        assert_eq!(arr.as_slice().unwrap(), &labels[..]);
        assert!((g2.origin[0] - g.origin[0]).abs() < 1e-3);
    }

    #[test]
    fn parallel_gzip_of_many_chunks_is_one_valid_member() {
        let chunks: Vec<Vec<u8>> =
            (0..9).map(|n| (0..100_000u32).map(|v| ((v * (n + 3)) % 251) as u8).collect()).collect();
        let gz = gzip_parallel(chunks.len(), |i| chunks[i].clone());
        let mut raw = Vec::new();
        // GzDecoder reads exactly one member: everything must be in it.
        flate2::read::GzDecoder::new(&gz[..]).read_to_end(&mut raw).unwrap();
        assert_eq!(raw, chunks.concat());
    }

    #[test]
    fn quaternion_round_trip() {
        let g = geometry();
        let ras = g.affine_ras();
        let mut r = [[0.0; 3]; 3];
        for row in 0..3 {
            for col in 0..3 {
                r[row][col] = ras[row][col] / g.spacing[col];
            }
        }
        let back = rotation_from_quaternion(quaternion_from_rotation(&r));
        for row in 0..3 {
            for col in 0..3 {
                assert!((back[row][col] - r[row][col]).abs() < 1e-12);
            }
        }
    }
}
