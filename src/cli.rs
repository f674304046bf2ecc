//! Command-line interface: argument parsing and dispatch to the pipeline runner. No stage logic lives here.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use crate::ingest::{self, IngestConfig};
use crate::pipeline::{self, FitOptions, ReportConfig, Runner, Verbosity};
use crate::procedure::{Procedure, ProcedureKind};

/// CT-based port placement and arm set-up planning for robot-assisted surgery.
#[derive(Debug, Parser)]
#[command(name = "portplan", version, about, long_about = None)]
pub struct Cli {
    /// Print only errors.
    #[arg(long, short, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

/// Options shared by every stage command.
#[derive(Debug, clap::Args)]
pub struct StageArgs {
    /// Folder holding the DICOM series (searched recursively; files are recognised by content).
    pub dir: PathBuf,
    /// Output folder; each stage writes OUT/<stage>/.
    #[arg(long)]
    pub out: PathBuf,
    /// Recompute the stage(s) even when the cache is up to date.
    #[arg(long)]
    pub force: bool,
    /// SeriesInstanceUID to use instead of the automatic choice.
    #[arg(long)]
    pub series: Option<String>,
    /// Skip damaged DICOM files (each named in a loud warning) instead of failing, even when the series then
    /// loses its first or last slice; a gap inside the series is still an error.
    #[arg(long)]
    pub skip_damaged: bool,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// List every series under DIR and say which one `ingest` would pick and why.
    Info {
        /// Folder to scan for DICOM files (recursively; files are recognised by content, not by name).
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// DICOM series -> HU volume (OUT/ingest/volume.bin, volume.nii.gz).
    Ingest(StageArgs),
    /// Volume -> labels (ribs numbered 1-12, sternum, spine, lungs, ...) and intercostal spaces (OUT/segment/).
    Segment {
        #[command(flatten)]
        stage: StageArgs,
        /// Procedure file (pipelines/*.toml) whose [segment] section to use; default: the built-in CABG
        /// procedure (pipelines/cabg.toml).
        #[arg(long)]
        procedure: Option<PathBuf>,
        /// Print the stage's intermediate findings (rib candidates and levels, the vertebral levels, rib-12 pieces
        /// weighed, step timings) to stderr when it computes (with --force to recompute a cached result).
        #[arg(long)]
        trace: bool,
    },
    /// Segmentation -> ICS curves, reference lines, LIMA/LAD targets, body surface (OUT/fit/).
    Fit {
        #[command(flatten)]
        stage: StageArgs,
        /// Procedure file (pipelines/*.toml) whose [segment] and [fit] sections to use; default: the built-in
        /// CABG procedure (pipelines/cabg.toml).
        #[arg(long)]
        procedure: Option<PathBuf>,
        #[arg(long, help = TARGETS_HELP)]
        targets: Option<PathBuf>,
    },
    /// Write the synthetic phantom (a CT DICOM series with exact ground truth) to DIR/dicom and DIR/truth.
    Phantom {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Seed: varies body size, rib spacing and noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Leave out the patient table.
        #[arg(long)]
        no_table: bool,
    },
    /// The demo: the phantom, then every stage on it, into OUT (phantom in OUT/phantom).
    Demo {
        /// Output folder: the phantom in OUT/phantom, every stage in OUT/<stage>.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the phantom: varies body size, rib spacing and noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Recompute every stage.
        #[arg(long)]
        force: bool,
    },
    /// Anatomy -> ports and arm set-up: ranked ICS pairs, the verified plan (OUT/plan/plan.json, ports.mrk.json).
    Plan {
        #[command(flatten)]
        stage: StageArgs,
        #[arg(long, help = PROCEDURE_HELP)]
        procedure: PathBuf,
        #[arg(long, help = TARGETS_HELP)]
        targets: Option<PathBuf>,
    },
    /// Every stage up to the report: OUT/report/report.pdf, one PNG per figure, summary.json.
    Report {
        #[command(flatten)]
        stage: StageArgs,
        #[arg(long, help = PROCEDURE_HELP)]
        procedure: PathBuf,
        #[arg(long, help = TARGETS_HELP)]
        targets: Option<PathBuf>,
        #[command(flatten)]
        report: ReportArgs,
    },
    /// Pull a study's CT series from a DICOMweb server (QIDO-RS, WADO-RS) into OUT, one sub-folder per series.
    /// Credentials from PORTPLAN_DICOMWEB_TOKEN (bearer) or PORTPLAN_DICOMWEB_USER / _PASSWORD (basic).
    Pull {
        /// The server's DICOMweb root, e.g. http://pacs:8042/dicom-web.
        url: String,
        /// StudyInstanceUID.
        #[arg(long)]
        study: String,
        /// Destination folder (written only once the whole study is there).
        #[arg(long)]
        out: PathBuf,
    },
    /// Store OUT/dicom/ (report.dcm, seg.dcm, sc/*.dcm) on a DICOMweb server (STOW-RS).
    Push {
        /// The server's DICOMweb root, e.g. http://pacs:8042/dicom-web.
        url: String,
        /// The output folder of `portplan run` (or any folder of .dcm files).
        out: PathBuf,
    },
    /// Every stage, DICOM to report. When DIR holds no DICOM itself but its sub-folders do, each sub-folder is a
    /// study: OUT/<study>/ per study and OUT/summary.csv + summary.md, carrying on past a study that fails.
    Run {
        #[command(flatten)]
        stage: StageArgs,
        #[arg(long, help = PROCEDURE_HELP)]
        procedure: PathBuf,
        #[arg(long, help = TARGETS_HELP)]
        targets: Option<PathBuf>,
        #[command(flatten)]
        report: ReportArgs,
    },
}

/// `--procedure` of plan, report and run: required, so that a plan is never made for a procedure nobody chose.
const PROCEDURE_HELP: &str = "Procedure file (required): pipelines/cabg.toml or \
    pipelines/cholecystectomy-appendectomy.toml; it decides every stage's settings and which planner runs";

/// `--targets`.
const TARGETS_HELP: &str = "3D Slicer markups file (.mrk.json, as Slicer saves it) with corrected LIMA and/or LAD \
    curves, used instead of the estimates; a markup is named by its name, else the file name (LAD.mrk.json), else \
    its point labels (LAD-1, LAD-2); names must be exactly LIMA or LAD";

/// Options of the report.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// Leave the patient's name, ID, age and sex out of the report.
    #[arg(long)]
    pub anonymise: bool,
    /// Creation date written into the PDF (YYYY-MM-DD); default SOURCE_DATE_EPOCH, else the scan date.
    #[arg(long)]
    pub date: Option<String>,
}

impl ReportArgs {
    fn config(&self) -> ReportConfig {
        ReportConfig { anonymise: self.anonymise, date: self.date.clone() }
    }
}

fn procedure(path: &Option<PathBuf>) -> Result<Procedure> {
    match path {
        Some(p) => Ok(Procedure::load(p)?),
        None => Ok(Procedure::default_cabg()),
    }
}

fn runner(args: &StageArgs, quiet: bool) -> Runner {
    Runner::new(args.out.clone(), args.force, if quiet { Verbosity::Quiet } else { Verbosity::Normal })
}

fn ingest_config(args: &StageArgs) -> IngestConfig {
    IngestConfig { series: args.series.clone(), skip_damaged: args.skip_damaged, ..Default::default() }
}

fn info(dir: &Path, json: bool) -> Result<()> {
    let scan = ingest::scan(dir)?;
    let choice = ingest::choose(&scan, None);
    let infos: Vec<_> = scan.series.iter().map(|s| s.info()).collect();
    if json {
        let v = serde_json::json!({
            "dir": dir.display().to_string(),
            "files_seen": scan.files_seen,
            "skipped": scan.skipped.iter().map(|(p, w)| serde_json::json!({"path": p.display().to_string(), "reason": w})).collect::<Vec<_>>(),
            "series": infos,
            "chosen": choice.as_ref().ok().map(|c| scan.series[c.index].uid.clone()),
            "reason": choice.as_ref().map(|c| c.reason.clone()).unwrap_or_else(|e| e.to_string()),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("{}: {} file(s), {} series, {} skipped", dir.display(), scan.files_seen, infos.len(), scan.skipped.len());
    for (n, s) in infos.iter().enumerate() {
        let chosen = matches!(&choice, Ok(c) if c.index == n);
        println!("{} series {}", if chosen { "*" } else { " " }, s.uid);
        println!(
            "    modality {}, \"{}\", {} slices, {}x{} (cols x rows)",
            s.modality, s.description, s.slices, s.cols, s.rows
        );
        let ps = s.pixel_spacing_mm.map(|p| format!("{:.4} x {:.4} mm (row x col)", p[0], p[1])).unwrap_or("?".into());
        let ss = s.slice_spacing_mm.map(|v| format!("{v:.4} mm")).unwrap_or("?".into());
        println!("    pixel spacing {ps}, slice spacing {ss}, orientation {}", s.orientation_name);
        println!("    transfer syntax {} ({})", s.transfer_syntax, s.transfer_syntax_name);
        if let Some(e) = &s.excluded {
            println!("    not eligible: {e}");
        }
    }
    for (p, why) in &scan.skipped {
        println!("  skipped {}: {why}", p.display());
    }
    match choice {
        Ok(c) => println!("ingest would pick {}: {}", scan.series[c.index].uid, c.reason),
        Err(e) => println!("ingest would fail: {e}"),
    }
    Ok(())
}

/// Err([`crate::report::NotRecommended`], exit code 5) when the report recommends no ports.
fn not_recommended(rep: &pipeline::ReportArtifact) -> Result<()> {
    match crate::report::NotRecommended::from_summary(&rep.summary, &rep.dir.join("report.pdf")) {
        Some(e) => Err(e.into()),
        None => Ok(()),
    }
}

/// Run the parsed command.
pub fn run(cli: Cli) -> Result<()> {
    match &cli.command {
        Command::Info { dir, json } => info(dir, *json),
        Command::Ingest(args) => {
            runner(args, cli.quiet)
                .ingest(&args.dir, &ingest_config(args))
                .with_context(|| format!("ingest of {} failed", args.dir.display()))?;
            Ok(())
        }
        Command::Phantom { out, seed, no_table } => {
            let spec = crate::phantom::PhantomSpec { seed: *seed, table: !no_table, ..Default::default() };
            let ph = crate::phantom::generate(&spec);
            let w = crate::phantom::write_series(&ph, out).context("writing the phantom failed")?;
            if !cli.quiet {
                eprintln!(
                    "phantom (seed {seed}): {} slices in {}, ground truth in {}",
                    w.files.len(),
                    w.dicom_dir.display(),
                    w.truth_json.display()
                );
            }
            Ok(())
        }
        Command::Demo { out, seed, force } => {
            let ph_dir = out.join("phantom");
            let spec = crate::phantom::PhantomSpec { seed: *seed, ..Default::default() };
            // The phantom is deterministic: write it only when absent (or forced), so a rerun does no work.
            if *force || !ph_dir.join("truth/ground_truth.json").exists() {
                let ph = crate::phantom::generate(&spec);
                crate::phantom::write_series(&ph, &ph_dir).context("writing the phantom failed")?;
                if !cli.quiet {
                    eprintln!("demo: phantom (seed {seed}) written to {}", ph_dir.display());
                }
            }
            let stage = StageArgs {
                dir: ph_dir.join("dicom"),
                out: out.clone(),
                force: *force,
                series: None,
                skip_damaged: false,
            };
            let proc_ = Procedure::default_cabg();
            // The phantom's report date is pinned (its scan date), so the demo's PDF is byte-for-byte repeatable.
            let report = ReportConfig { anonymise: false, date: None };
            runner(&stage, cli.quiet)
                .report(&stage.dir, &ingest_config(&stage), &proc_, &FitOptions::default(), &report)
                .context("the demo failed")?;
            if !cli.quiet {
                eprintln!(
                    "demo: done; the report is {}, the plan {}",
                    out.join("report/report.pdf").display(),
                    out.join("plan/plan.json").display()
                );
            }
            Ok(())
        }
        Command::Segment { stage, procedure: p, trace } => {
            let mut proc_ = procedure(p)?;
            proc_.segment.trace = *trace;
            runner(stage, cli.quiet)
                .segment(&stage.dir, &ingest_config(stage), &proc_)
                .with_context(|| format!("segment of {} failed", stage.dir.display()))?;
            Ok(())
        }
        Command::Plan { stage, procedure: p, targets } => {
            let proc_ = Procedure::load(p)?;
            let r = runner(stage, cli.quiet);
            let opts = FitOptions { targets: targets.clone() };
            match proc_.kind() {
                ProcedureKind::Abdominal => {
                    r.plan_abdominal(&stage.dir, &ingest_config(stage), &proc_, &opts).map(|_| ())
                }
                ProcedureKind::Cabg => r.plan(&stage.dir, &ingest_config(stage), &proc_, &opts).map(|_| ()),
            }
            .with_context(|| format!("plan of {} failed", stage.dir.display()))?;
            Ok(())
        }
        Command::Report { stage, procedure: p, targets, report } => {
            let proc_ = Procedure::load(p)?;
            let rep = runner(stage, cli.quiet)
                .report(
                    &stage.dir,
                    &ingest_config(stage),
                    &proc_,
                    &FitOptions { targets: targets.clone() },
                    &report.config(),
                )
                .with_context(|| format!("report of {} failed", stage.dir.display()))?;
            not_recommended(&rep.value)
        }
        Command::Pull { url, study, out } => {
            let mut client = crate::dicomweb::Client::new(url);
            client.verbose = !cli.quiet;
            let rec = crate::dicomweb::pull(&client, study, out)
                .with_context(|| format!("pull of study {study} failed; nothing was written to {}", out.display()))?;
            if !cli.quiet {
                let n: usize = rec.series.iter().map(|s| s.2).sum();
                eprintln!("pull: {} series, {n} instance(s) in {}", rec.series.len(), out.display());
            }
            Ok(())
        }
        Command::Push { url, out } => {
            let mut client = crate::dicomweb::Client::new(url);
            client.verbose = !cli.quiet;
            let files = crate::dicomweb::files_to_push(out)?;
            let n = client.store(&files).with_context(|| format!("push of {} failed", out.display()))?;
            if !cli.quiet {
                eprintln!("push: {n} object(s) stored on {}", crate::dicomweb::redact(url));
            }
            Ok(())
        }
        Command::Run { stage, procedure: p, targets, report } => {
            let proc_ = Procedure::load(p)?;
            // A DICOMweb study URL: pull it into OUT/source first (atomically), then run on that folder.
            let pulled;
            let stage = match stage.dir.to_str().filter(|s| crate::dicomweb::is_url(s)) {
                Some(url) => {
                    let (base, study) = crate::dicomweb::parse_study_url(url)?;
                    let dest = stage.out.join("source");
                    let mut client = crate::dicomweb::Client::new(&base);
                    client.verbose = !cli.quiet;
                    crate::dicomweb::pull(&client, &study, &dest)
                        .with_context(|| format!("pull of study {study} failed"))?;
                    pulled = StageArgs {
                        dir: dest,
                        out: stage.out.clone(),
                        force: stage.force,
                        series: stage.series.clone(),
                        skip_damaged: stage.skip_damaged,
                    };
                    &pulled
                }
                None => stage,
            };
            let fit_options = FitOptions { targets: targets.clone() };
            let r = runner(stage, cli.quiet);
            if let Some(studies) = pipeline::batch_studies(&stage.dir) {
                let rows =
                    pipeline::run_batch(&r, &studies, &ingest_config(stage), &proc_, &fit_options, &report.config())?;
                let failed: Vec<&str> = rows.iter().filter(|r| !r.ok).map(|r| r.study.as_str()).collect();
                if !failed.is_empty() {
                    anyhow::bail!(
                        "{} of {} studies failed: {} (see {})",
                        failed.len(),
                        rows.len(),
                        failed.join(", "),
                        stage.out.join("summary.md").display()
                    );
                }
                return Ok(());
            }
            let rep = r
                .report(&stage.dir, &ingest_config(stage), &proc_, &fit_options, &report.config())
                .with_context(|| format!("run of {} failed", stage.dir.display()))?;
            // The results as DICOM in the CT's study (after the report, whose PDF it carries).
            r.dicom(&stage.dir, &ingest_config(stage), &proc_, &fit_options, &report.config(), &rep)
                .with_context(|| format!("run of {} failed", stage.dir.display()))?;
            not_recommended(&rep.value)
        }
        Command::Fit { stage, procedure: p, targets } => {
            let proc_ = procedure(p)?;
            runner(stage, cli.quiet)
                .fit(&stage.dir, &ingest_config(stage), &proc_, &FitOptions { targets: targets.clone() })
                .with_context(|| format!("fit of {} failed", stage.dir.display()))?;
            Ok(())
        }
    }
}
