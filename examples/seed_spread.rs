//! How far the CABG plan depends on the seed: plans one fitted anatomy with seeds 1..=N and prints, per ICS pair,
//! the best objective's range over the seeds, the top pair per seed, and the CPU and wall time per plan.
//!
//! `cargo run --release --example seed_spread -- OUT/fit/anatomy.json [N] [key=value ...]`, where `key=value`
//! overrides a `[plan]` number of `pipelines/cabg.toml` (e.g. `max_iterations=40`), and `show=R/L` prints that pair's
//! solution for every seed. The plan runs without the label
//! map (the fitted port loci bound the ports; the final sites are not probed again), as the tests do.

use std::time::Instant;

use portplan::fit::Anatomy;
use portplan::plan::cabg;
use portplan::procedure::Procedure;

fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let Some(rest) = stat.rfind(')').map(|i| &stat[i + 2..]) else { return f64::NAN };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(f64::NAN);
    (t(11) + t(12)) / 100.0
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args.first().ok_or_else(|| anyhow::anyhow!("usage: seed_spread ANATOMY.json [N] [key=value ...]"))?;
    let a: Anatomy = serde_json::from_slice(&std::fs::read(path)?)?;
    let n: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let mut text = std::fs::read_to_string("pipelines/cabg.toml")?;
    let mut show: Option<(u8, u8)> = None;
    for kv in args.iter().skip(2) {
        let (k, v) = kv.split_once('=').ok_or_else(|| anyhow::anyhow!("{kv}: expected key=value"))?;
        if k == "show" {
            let (r, l) = v.split_once('/').ok_or_else(|| anyhow::anyhow!("show={v}: expected show=R/L"))?;
            show = Some((r.parse()?, l.parse()?));
            continue;
        }
        let line = text.lines().find(|l| l.starts_with(&format!("{k} ="))).map(str::to_string);
        let line = line.ok_or_else(|| anyhow::anyhow!("{k}: not a line of pipelines/cabg.toml"))?;
        text = text.replace(&line, &format!("{k} = {v}"));
    }
    let mut p = Procedure::parse("pipelines/cabg.toml", &text)?;
    p.base_dir = Some(std::path::PathBuf::from("pipelines"));
    let base = p.cabg_plan().cloned().ok_or_else(|| anyhow::anyhow!("no [plan]"))?;
    let robot = portplan::pipeline::plan_robot(&p, &base)?;
    let mut per_pair: std::collections::BTreeMap<(u8, u8), Vec<Option<f64>>> = Default::default();
    for seed in 1..=n {
        let cfg = portplan::plan::PlanConfig { seed, ..base.clone() };
        let (t0, c0) = (Instant::now(), cpu_seconds());
        let plan = cabg::plan(&a, &robot, &cfg, "seed_spread")?;
        let (wall, cpu) = (t0.elapsed().as_secs_f64(), cpu_seconds() - c0);
        for q in &plan.pairs {
            let obj = q.feasible.then(|| q.solution.as_ref().map(|s| s.objective)).flatten();
            per_pair.entry((q.right_ics, q.left_ics)).or_default().push(obj);
        }
        let rec: Vec<String> = plan
            .recommended
            .iter()
            .map(|&k| format!("{}/{}", plan.pairs[k].right_ics, plan.pairs[k].left_ics))
            .collect();
        if let Some(q) = show.and_then(|(r, l)| plan.pairs.iter().find(|q| (q.right_ics, q.left_ics) == (r, l))) {
            if let Some(s) = &q.solution {
                let t = &s.terms;
                println!(
                    "  pair {}/{}: feasible {}, objective {:.4} (CGCI {:.4}, clearance {:.1} mm), u {:.3}/{:.3}, x {:.3?}",
                    q.right_ics, q.left_ics, q.feasible, s.objective, t.cgci, t.clearance_mm, s.x[0], s.x[1], s.x
                );
            }
        }
        let fragile = plan.robustness.iter().filter(|r| r.fragile).count();
        println!(
            "seed {seed:2}: recommended {rec:?}, {wall:.2} s wall, {cpu:.2} s CPU, {fragile} fragile of the best 3"
        );
    }
    let mut worst: f64 = 0.0;
    for ((r, l), objs) in &per_pair {
        let f: Vec<f64> = objs.iter().flatten().copied().collect();
        let (lo, hi) = f.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &o| (a.min(o), b.max(o)));
        if f.len() == objs.len() && !f.is_empty() {
            worst = worst.max(hi - lo);
        }
        println!(
            "pair {r}/{l}: feasible for {}/{} seeds, best objective {lo:.4}..{hi:.4} (spread {:.4})",
            f.len(),
            objs.len(),
            hi - lo
        );
        if hi - lo > 0.01 {
            let each: Vec<String> = objs.iter().map(|o| o.map_or("-".into(), |v| format!("{v:.3}"))).collect();
            println!("  per seed: {}", each.join(" "));
        }
    }
    println!("largest spread of a pair feasible for every seed: {worst:.4}");
    Ok(())
}
