//! Error classes and the exit codes the binary maps them to (as dicom-rs's tools do).
//!
//! The library returns typed errors (thiserror) from each module; the binary wraps them in an `anyhow` chain with
//! context and prints `{:#}`. This module only classifies a chain; it defines no errors of its own.

/// Exit code: bad input (unreadable or inconsistent DICOM, bad procedure file, missing path).
pub const EXIT_INPUT: i32 = 3;
/// Exit code: the output could not be written.
pub const EXIT_OUTPUT: i32 = 4;
/// Exit code: every file was written, but the report recommends no ports (the plan failed its verification or
/// found no feasible set-up); batch mode marks such a study failed.
pub const EXIT_NOT_RECOMMENDED: i32 = 5;
/// Exit code: anything else (a bug, or a computation that failed).
pub const EXIT_INTERNAL: i32 = 1;

/// The exit code for an error chain: the first typed error in the chain decides.
pub fn exit_code(err: &anyhow::Error) -> i32 {
    for cause in err.chain() {
        if cause.downcast_ref::<crate::report::NotRecommended>().is_some() {
            return EXIT_NOT_RECOMMENDED;
        }
        if cause.downcast_ref::<crate::ingest::IngestError>().is_some()
            || cause.downcast_ref::<crate::nifti::NiftiError>().is_some()
            || cause.downcast_ref::<toml::de::Error>().is_some()
            || cause.downcast_ref::<crate::procedure::ProcedureError>().is_some()
            || cause.downcast_ref::<crate::fit::FitError>().is_some()
            || cause.downcast_ref::<crate::fit::markups::MarkupsError>().is_some()
        {
            return EXIT_INPUT;
        }
        if cause.downcast_ref::<std::io::Error>().is_some() {
            return EXIT_OUTPUT;
        }
    }
    EXIT_INTERNAL
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes() {
        let e = anyhow::Error::new(crate::ingest::IngestError::EmptyFolder("x".into())).context("ingest");
        assert_eq!(exit_code(&e), EXIT_INPUT);
        let e = anyhow::Error::new(std::io::Error::other("disk full")).context("writing");
        assert_eq!(exit_code(&e), EXIT_OUTPUT);
        assert_eq!(exit_code(&anyhow::anyhow!("bug")), EXIT_INTERNAL);
    }
}
