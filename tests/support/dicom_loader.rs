//! Temporary DICOM series loader for the segment stage's tests and dev example, until `portplan::ingest` lands on
//! main. It reads every file of a directory, sorts the slices along the slice normal, takes the slice spacing from
//! the positions, applies the modality LUT and returns an HU `Volume` in LPS. It does no validation beyond what the
//! tests need (single series, uniform spacing assumed) and is to be deleted once ingest is merged.
#![allow(dead_code)]

use std::path::Path;

use dicom_dictionary_std::tags;
use dicom_object::open_file;
use dicom_pixeldata::PixelDecoder;
use ndarray::Array3;
use portplan::volume::{cross, dot, Geometry, Volume};
use rayon::prelude::*;

pub fn load_dir(dir: &Path) -> anyhow::Result<Volume> {
    let mut files: Vec<_> =
        std::fs::read_dir(dir)?.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
    files.sort();
    struct Slice {
        pos: [f64; 3],
        iop: [f64; 6],
        ps: [f64; 2],
        img: Vec<i16>,
        rows: usize,
        cols: usize,
    }
    let slices: Vec<Slice> = files
        .par_iter()
        .filter_map(|p| {
            let obj = open_file(p).ok()?;
            let f = |t| -> Option<Vec<f64>> { obj.element(t).ok()?.to_multi_float64().ok() };
            let pos = f(tags::IMAGE_POSITION_PATIENT)?;
            let iop = f(tags::IMAGE_ORIENTATION_PATIENT)?;
            let ps = f(tags::PIXEL_SPACING)?;
            let dec = obj.decode_pixel_data().ok()?;
            let arr = dec.to_ndarray::<f32>().ok()?;
            let sh = arr.shape().to_vec();
            let (rows, cols) = (sh[1], sh[2]);
            let img: Vec<i16> = arr.iter().map(|v| v.round().clamp(-32768.0, 32767.0) as i16).collect();
            Some(Slice {
                pos: [pos[0], pos[1], pos[2]],
                iop: [iop[0], iop[1], iop[2], iop[3], iop[4], iop[5]],
                ps: [ps[0], ps[1]],
                img,
                rows,
                cols,
            })
        })
        .collect();
    anyhow::ensure!(slices.len() >= 2, "fewer than 2 readable slices in {}", dir.display());
    let a0 = [slices[0].iop[0], slices[0].iop[1], slices[0].iop[2]];
    let a1 = [slices[0].iop[3], slices[0].iop[4], slices[0].iop[5]];
    let n = cross(a0, a1);
    let mut order: Vec<usize> = (0..slices.len()).collect();
    order.sort_by(|&a, &b| dot(slices[a].pos, n).partial_cmp(&dot(slices[b].pos, n)).unwrap());
    let nk = order.len();
    let (rows, cols) = (slices[0].rows, slices[0].cols);
    let first = dot(slices[order[0]].pos, n);
    let last = dot(slices[order[nk - 1]].pos, n);
    let dk = (last - first) / (nk - 1) as f64;
    let mut hu = Array3::<i16>::zeros((nk, rows, cols));
    for (k, &s) in order.iter().enumerate() {
        let sl = &slices[s];
        hu.index_axis_mut(ndarray::Axis(0), k).as_slice_mut().unwrap().copy_from_slice(&sl.img[..rows * cols]);
    }
    let s0 = &slices[order[0]];
    Ok(Volume {
        geometry: Geometry {
            dims: [cols, rows, nk],
            spacing: [s0.ps[1], s0.ps[0], dk],
            origin: s0.pos,
            axes: [a0, a1, n],
        },
        hu,
    })
}
