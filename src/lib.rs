//! portplan: CT-based port placement and arm set-up planning for robot-assisted surgery.
//!
//! A library with a thin binary: every stage is a module with a function from a typed input artifact to a typed
//! output artifact; [`pipeline`] owns all disk I/O and caching. See `ARCHITECTURE.md` for the map.

pub mod cli;
pub mod dicom_out;
pub mod dicomweb;
pub mod edt;
pub mod error;
pub mod fit;
pub mod hull;
pub mod ingest;
pub mod labels;
pub mod nifti;
pub mod optim;
pub mod phantom;
pub mod pipeline;
pub mod plan;
pub mod procedure;
pub mod provenance;
pub mod render;
pub mod report;
pub mod robot;
pub mod segment;
pub mod volume;
