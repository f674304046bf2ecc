//! Why a CABG pair ended where it did: its starts, which of its feasible starts pass the independent verification
//! (and the failed checks of the others), and a start's constraint values as the optimiser sees them (smooth
//! maxima) beside the hard ones.
//!
//! `cargo run --release --example verify_restarts -- OUT/fit/anatomy.json (OUT/plan/plan.json | seed=N) R/L
//! [--starts] [--values=INDEX]`. With `seed=N` the plan is made here (without the label map, as `seed_spread`
//! and the tests do); with a plan.json the pair's recorded starts are used. The port-site check needs the label
//! map and is not run here.

use portplan::fit::Anatomy;
use portplan::labels::Side;
use portplan::plan::cabg::{self, PairScene, Problem};
use portplan::plan::{Plan, PlanConfig};
use portplan::procedure::Procedure;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: verify_restarts ANATOMY.json (PLAN.json | seed=N) R/L [--starts] [--values=INDEX]";
    let [anatomy, source, pair, ..] = args.as_slice() else { anyhow::bail!(usage) };
    let a: Anatomy = serde_json::from_slice(&std::fs::read(anatomy)?)?;
    let (r, l) = pair.split_once('/').ok_or_else(|| anyhow::anyhow!("{pair}: expected R/L"))?;
    let (r, l): (u8, u8) = (r.parse()?, l.parse()?);
    let mut p = Procedure::load(std::path::Path::new("pipelines/cabg.toml"))?;
    p.base_dir = Some(std::path::PathBuf::from("pipelines"));
    let cfg = p.cabg_plan().cloned().ok_or_else(|| anyhow::anyhow!("pipelines/cabg.toml: no [plan]"))?;
    let robot = portplan::pipeline::plan_robot(&p, &cfg)?;
    let plan: Plan = match source.strip_prefix("seed=") {
        Some(seed) => cabg::plan(&a, &robot, &PlanConfig { seed: seed.parse()?, ..cfg.clone() }, "verify_restarts")?,
        None => serde_json::from_slice(&std::fs::read(source)?)?,
    };
    // The values the plan reports are the refined model's (see `polish_smoothing`).
    let pr = Problem::new(&a, robot.model, &cfg.refined())?;
    let scene = PairScene {
        problem: &pr,
        right: a.ics(Side::Left, r).ok_or_else(|| anyhow::anyhow!("left ICS {r} not fitted"))?,
        left: a.ics(Side::Left, l).ok_or_else(|| anyhow::anyhow!("left ICS {l} not fitted"))?,
    };
    let q = plan
        .pairs
        .iter()
        .find(|q| (q.right_ics, q.left_ics) == (r, l))
        .ok_or_else(|| anyhow::anyhow!("pair {r}/{l} not in the plan"))?;
    if args.iter().any(|a| a == "--starts") {
        for x in &q.restarts {
            println!(
                "start {:2}: u {:.3}/{:.3} -> {:.3}/{:.3}, objective {:.4}, feasible {} (violation {:.2e}), {} its, {}; q0 {:.3?} -> q {:.3?}",
                x.index,
                x.x0[0],
                x.x0[1],
                x.x[0],
                x.x[1],
                x.objective,
                x.feasible,
                x.max_violation,
                x.iterations,
                x.status,
                &x.x0[2..],
                &x.x[2..]
            );
        }
    }
    if let Some(i) = args.iter().find_map(|a| a.strip_prefix("--values=")) {
        let i: usize = i.parse()?;
        let x = q.restarts.iter().find(|r| r.index == i).ok_or_else(|| anyhow::anyhow!("no start {i}"))?;
        let v = scene.evaluate(&x.x, &mut Vec::new());
        println!("start {i}: objective {:.4}, {}", v.f, x.status);
        for k in 0..cabg::N_IN {
            println!("  {:22} smooth {:10.4}  hard {:10.4}", cabg::CONSTRAINT_NAMES[k], v.ineq[k], v.hard[k]);
        }
    }
    let mut feasible: Vec<_> = q.restarts.iter().filter(|x| x.feasible).collect();
    feasible.sort_by(|a, b| a.objective.total_cmp(&b.objective));
    for x in feasible {
        let v = cabg::verify_pair(&scene, &cabg::solution(&scene, &x.x, cfg.tol_feasibility));
        let failed: Vec<String> = v
            .checks
            .iter()
            .filter(|c| !c.passed)
            .map(|c| format!("{} {:.4} against {:.4} ({})", c.name, c.worst, c.limit, c.detail))
            .collect();
        println!(
            "#{:2} objective {:.4} u {:.3}/{:.3}: verification {} {}",
            x.index,
            x.objective,
            x.x[0],
            x.x[1],
            if v.passed { "passed" } else { "FAILED" },
            failed.join("; ")
        );
    }
    Ok(())
}
