//! Conversion of the plan stages' artifacts into the report's [`super::view::PlanView`].
//!
//! The plan stages (CABG: `plan::cabg`, abdominal: `plan::abdominal`) are written in parallel with this one; this
//! module is where their types meet the report, so that a schema change touches only this file.
