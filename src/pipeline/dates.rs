//! The report date's rules: `--date`, else `SOURCE_DATE_EPOCH`, else the scan date, else 1970-01-01 with a
//! warning, so that the same inputs give the same PDF bytes.
//!
//! Only the date: the report stage's key and files are [`super::report`]'s.

use anyhow::{Context, Result};

use super::report::ReportConfig;
use crate::report;

/// The report date: `--date`, else `SOURCE_DATE_EPOCH`, else the scan date, else 1970-01-01 (with a warning).
pub fn report_date(
    config: &ReportConfig,
    study_date: &str,
    warnings: &mut Vec<String>,
) -> Result<report::pdf::PdfDate> {
    use report::pdf::PdfDate;
    if let Some(d) = &config.date {
        return PdfDate::parse(d).ok_or_else(|| report::ReportError::Date(d.clone()).into());
    }
    if let Some(e) = std::env::var_os("SOURCE_DATE_EPOCH") {
        let s = e.to_string_lossy().to_string();
        let secs: i64 =
            s.trim().parse().with_context(|| format!("SOURCE_DATE_EPOCH={s:?} is not a number of seconds"))?;
        return Ok(PdfDate::from_unix(secs));
    }
    Ok(PdfDate::from_dicom(study_date).unwrap_or_else(|| {
        warnings.push(format!("the study date {study_date:?} does not parse; the report is dated 1970-01-01"));
        PdfDate::from_unix(0)
    }))
}
