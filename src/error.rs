//! Error classes and the exit codes the binary maps them to (as dicom-rs's tools do).
//!
//! The library returns typed errors (thiserror) from each module; the binary wraps them in an `anyhow` chain with
//! context and prints `{:#}`. This module only classifies a chain; it defines no errors of its own.
//!
//! Codes: 0 success, 2 bad command line (clap), [`EXIT_INPUT`] 3, [`EXIT_OUTPUT`] 4, [`EXIT_NOT_RECOMMENDED`] 5, [`EXIT_BUSY`] 6,
//! [`EXIT_INTERNAL`] 1. A stage that failed while the run carried on to write the report
//! ([`crate::pipeline::StageFailed`]) exits with its own failure's code. With `cli.rs` and `main.rs` it is the top
//! of the crate: it knows every module's errors, and no module but the runner's callers imports it.

/// Exit code: bad input (unreadable or inconsistent DICOM, bad procedure file, missing path).
pub const EXIT_INPUT: i32 = 3;
/// Exit code: the output could not be written.
pub const EXIT_OUTPUT: i32 = 4;
/// Exit code: every file was written, but the report recommends no ports (the plan failed its verification or
/// found no feasible set-up); batch mode marks such a study failed.
pub const EXIT_NOT_RECOMMENDED: i32 = 5;
/// Exit code: anything else (a bug, or a computation that failed).
pub const EXIT_INTERNAL: i32 = 1;
/// Exit code: the output folder is locked by another portplan run (the message names its PID).
pub const EXIT_BUSY: i32 = 6;

/// The exit code for an error chain: the first typed error in the chain decides.
pub fn exit_code(err: &anyhow::Error) -> i32 {
    for cause in err.chain() {
        if let Some(f) = cause.downcast_ref::<crate::pipeline::StageFailed>() {
            return exit_code(&f.cause);
        }
        if cause.downcast_ref::<crate::report::NotRecommended>().is_some() {
            return EXIT_NOT_RECOMMENDED;
        }
        match cause.downcast_ref::<crate::pipeline::LockError>() {
            Some(crate::pipeline::LockError::Held { .. }) => return EXIT_BUSY,
            Some(crate::pipeline::LockError::Io { .. }) => return EXIT_OUTPUT,
            None => {}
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
        let held = crate::pipeline::LockError::Held { out: "o".into(), pid: "12".into() };
        assert_eq!(exit_code(&anyhow::Error::new(held).context("run")), EXIT_BUSY);
        let failed = crate::pipeline::StageFailed {
            stage: "plan".into(),
            reason: "x: cannot read".into(),
            report: "o/report".into(),
            cause: anyhow::Error::new(crate::ingest::IngestError::EmptyFolder("x".into())),
        };
        assert_eq!(exit_code(&anyhow::Error::new(failed)), EXIT_INPUT);
    }
}
