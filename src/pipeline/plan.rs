//! The plan stage's wiring, for both planners (`OUT/plan/`): the CABG plan's key (the `[plan]` section, the
//! robot file's hash, the fit key), reading `plan.json` back, the computation with `plan.json` and
//! `ports.mrk.json`; and the same for the abdominal plan (Song et al.).
//!
//! The planning itself is [`crate::plan`]; when the stage runs is [`super::runner`]'s.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use super::cache::Stage;
use super::fit::FitOptions;
use super::runner::{progress_bar, Computed, Runner, StageSpec};
use crate::fit;
use crate::ingest::IngestConfig;
use crate::plan::{self, Plan, PlanError};
use crate::procedure::{Procedure, ProcedureKind};

/// Resolves the procedure's robot: the model and the TOML text it came from (hashed into the plan's cache key).
pub fn plan_robot(procedure: &Procedure, cfg: &plan::PlanConfig) -> Result<plan::cabg::RobotInput> {
    let base = procedure.base_dir.clone().unwrap_or_else(|| PathBuf::from("."));
    let origin = format!("procedure {}", procedure.name);
    let model = cfg.robot.resolve(&base, &origin).map_err(PlanError::Robot)?;
    let (origin, toml) = match (&cfg.robot.file, &cfg.robot.inline) {
        (Some(f), _) => {
            let p = base.join(f);
            (p.display().to_string(), fs::read_to_string(&p).with_context(|| format!("{}: cannot read", p.display()))?)
        }
        (None, Some(inline)) => (origin, toml::to_string(inline)?),
        (None, None) => (origin, String::new()),
    };
    // The collision override is part of the model too: recorded and keyed beside the file, not mixed into its text.
    let collision_override = cfg.robot.collision.as_ref().map(serde_json::to_string).transpose()?;
    Ok(plan::cabg::RobotInput { model, origin, toml, collision_override })
}

impl Runner {
    /// Run (or reuse) plan, computing fit (and everything before it) first if needed.
    pub fn plan(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        options: &FitOptions,
    ) -> Result<Arc<Stage<Plan>>> {
        if procedure.kind() == ProcedureKind::Abdominal {
            return Err(PlanError::AbdominalNotHere.into());
        }
        let cfg = procedure.cabg_plan().cloned().ok_or(PlanError::NoPlanSection)?;
        let fit = self.fit(dir, ingest_cfg, procedure, options)?;
        let robot = plan_robot(procedure, &cfg)?;
        let spec = StageSpec {
            stage: "plan",
            label: "plan",
            format_version: plan::PLAN_FORMAT_VERSION,
            config: serde_json::json!({
                "plan": cfg,
                "procedure": procedure.name,
                "robot_sha256": crate::provenance::sha256_hex(robot.toml.as_bytes()),
                "robot_collision_override": robot.collision_override,
            }),
            upstream: vec![fit.manifest.key.clone()],
            deferred: &[],
        };
        let load = |d: &Path, _: &_| Ok(serde_json::from_slice::<Plan>(&fs::read(d.join("plan.json"))?)?);
        self.step(spec, load, |w| {
            // The verification probes the final ports on the label map (in a `run`, the memo's; alone, read back).
            let ing = self.ingest(dir, ingest_cfg)?;
            let seg = self.segment(dir, ingest_cfg, procedure)?;
            let t0 = Instant::now();
            let pb = progress_bar(self.verbosity, "plan");
            let v = &ing.value.volume;
            let sites = crate::fit::site::SiteGrid::new(&v.geometry, &seg.value.labels, &v.hu);
            let result = plan::cabg::plan_with_progress(&fit.value, Some(&sites), &robot, &cfg, &procedure.name, &pb)?;
            pb.finish_and_clear();
            let t_run = t0.elapsed().as_secs_f64();
            w.write("plan.json", &serde_json::to_vec_pretty(&result)?)?;
            w.write(
                "ports.mrk.json",
                &serde_json::to_vec_pretty(&fit::markups::to_markups(&plan::cabg::port_markups(&result)))?,
            )?;
            let best = result.best.map(|b| &result.pairs[b]);
            let metadata = serde_json::json!({
                "pairs": result.pairs.len(),
                "feasible_pairs": result.pairs.iter().filter(|p| p.feasible).count(),
                "best": best.map(|b| format!(
                    "robot's right instrument: patient's left ICS {}; robot's left instrument: patient's left ICS {}",
                    b.right_ics, b.left_ics
                )),
                "verified": result.verification.as_ref().map(|v| v.passed),
                "starts": result.solver.n_starts,
                "feasible_starts": result.solver.n_feasible_starts,
            });
            let best_words = match best {
                Some(b) => format!(
                    "best pair: robot's right instrument in the patient's left {} ICS, robot's left instrument in \
                     the patient's left {} ICS (U = {:.4}, clearance {:.1} mm), verification {}",
                    crate::fit::ics::ordinal(b.right_ics),
                    crate::fit::ics::ordinal(b.left_ics),
                    b.solution.as_ref().map(|s| s.objective).unwrap_or(f64::NAN),
                    b.solution.as_ref().map(|s| s.terms.clearance_mm).unwrap_or(f64::NAN),
                    if result.verification.as_ref().is_some_and(|v| v.passed) { "passed" } else { "FAILED" }
                ),
                None => "no feasible pair".into(),
            };
            let best_words = match &result.tie {
                Some(_) => format!(
                    "{best_words}; tied with {} other pair(s), see plan.json `tie`",
                    result.recommended.len() - 1
                ),
                None => best_words,
            };
            let summary = format!(
                "{} pairs, {}/{} starts feasible; {best_words}",
                result.pairs.len(),
                result.solver.n_feasible_starts,
                result.solver.n_starts
            );
            Ok(Computed {
                timings_s: BTreeMap::from([("optimise_and_verify".to_string(), t_run)]),
                warnings: result.warnings.clone(),
                metadata,
                ..Computed::new(result, summary)
            })
        })
    }

    /// Run (or reuse) the abdominal plan (Song et al.: NSGA-II over the passive joints), computing fit first if
    /// needed; writes `OUT/plan/plan.json` (the Pareto front, the chosen set-up, Schemes I-III) and `ports.mrk.json`.
    pub fn plan_abdominal(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        options: &FitOptions,
    ) -> Result<Arc<Stage<plan::abdominal::AbdominalPlan>>> {
        let fit = self.fit(dir, ingest_cfg, procedure, options)?;
        let cfg = plan::abdominal::AbdominalConfig::from_procedure(procedure)?;
        let base = procedure.base_dir.clone().unwrap_or_else(|| PathBuf::from("."));
        let robot = cfg.load_robot(&base)?;
        // Keyed by the robot file's content (as the CABG robot is), not by the parsed model's Debug text.
        let robot_path = base.join(&cfg.robot);
        let robot_bytes = fs::read(&robot_path).with_context(|| format!("reading {}", robot_path.display()))?;
        let spec = StageSpec {
            stage: "plan",
            label: "plan (abdominal)",
            format_version: plan::PLAN_FORMAT_VERSION,
            config: serde_json::json!({
                "config": cfg,
                "procedure": procedure.name,
                "robot_sha256": crate::provenance::sha256_hex(&robot_bytes),
            }),
            upstream: vec![fit.manifest.key.clone()],
            deferred: &[],
        };
        let load = |d: &Path, _: &_| {
            Ok(serde_json::from_slice::<plan::abdominal::AbdominalPlan>(&fs::read(d.join("plan.json"))?)?)
        };
        self.step(spec, load, |w| {
            let model = fit.value.abdomen.as_ref().context("the fit stage built no abdominal model")?;
            let run = plan::abdominal::plan(model, &robot, &cfg)?;
            let result = run.plan;
            w.write("plan.json", &serde_json::to_vec_pretty(&result)?)?;
            w.write(
                "ports.mrk.json",
                &serde_json::to_vec_pretty(&fit::markups::to_markups(&plan::abdominal::port_markups(&result)))?,
            )?;
            let summary = format!(
                "{} set-ups on the Pareto front, chosen: {} ({})",
                result.front.len(),
                result.chosen.description,
                if result.chosen.feasible { "satisfies its constraints" } else { "VIOLATES a constraint" }
            );
            Ok(Computed {
                timings_s: BTreeMap::from([
                    ("nsga2".to_string(), run.nsga2_seconds),
                    ("planner".to_string(), run.total_seconds),
                ]),
                warnings: result.warnings.clone(),
                metadata: serde_json::json!({
                    "front": result.front.len(),
                    "hypervolume": result.hypervolume,
                    "chosen": result.chosen.name,
                    "chosen_feasible": result.chosen.feasible,
                }),
                ..Computed::new(result, summary)
            })
        })
    }
}
