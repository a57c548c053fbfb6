//! `segactl sim tasks|show`.

use anyhow::Context;
use sega_actors::emulator::env::Env;
use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::{tasks, SimWorld};
use sega_actors::inference::policy::{OraclePolicy, Policy};

use crate::cli::SimCommand;

pub fn run(cmd: SimCommand) -> anyhow::Result<()> {
    match cmd {
        SimCommand::Tasks { json } => list(json),
        SimCommand::Show {
            task,
            seed,
            index,
            steps,
            out,
            tree,
            sim,
        } => {
            let template = tasks::find(&task).with_context(|| {
                format!("unknown task template {task:?}; `segactl sim tasks` lists them")
            })?;
            let instance = tasks::instance(template, seed, index);
            let mut world = SimWorld::new(super::sim_config(&sim)?);
            let mut obs = world.reset(&instance)?;
            let mut oracle = OraclePolicy::new();
            oracle.begin(&instance)?;
            for _ in 0..steps {
                let action = oracle.act(&obs)?;
                outln!("oracle: {}", action.describe())?;
                if world.step(&action)?.done {
                    break;
                }
                obs = world.observe()?;
            }
            obs.screenshot
                .save(&out)
                .with_context(|| format!("writing {}", out.display()))?;
            outln!(
                "task: {} (seed {}, budget {} steps)",
                instance.template,
                instance.seed,
                instance.step_budget
            )?;
            outln!("instruction: {}", instance.instruction)?;
            outln!("wrote {} ({}x{})", out.display(), obs.width(), obs.height())?;
            if tree {
                out!("{}", obs.describe_ui())?;
            }
            Ok(())
        }
    }
}

/// Instance 0's sub-goals as (name, instruction).
fn subgoals(t: &tasks::Template, inst: &sega_actors::task::TaskInstance) -> Vec<(String, String)> {
    let (_, sim) = tasks::generate(t, inst.seed, &Realism::default());
    sim.subgoals
        .into_iter()
        .map(|g| (g.name, g.instruction))
        .collect()
}

fn list(json: bool) -> anyhow::Result<()> {
    let all = tasks::all();
    if json {
        for t in &all {
            let inst = tasks::instance(t, 0, 0);
            let goals: Vec<_> = subgoals(t, &inst)
                .into_iter()
                .map(|(name, instruction)| serde_json::json!({"name": name, "instruction": instruction}))
                .collect();
            outln!(
                "{}",
                serde_json::json!({
                    "template": t.name,
                    "family": t.family,
                    "kinds": t.kinds,
                    "complexity": inst.complexity,
                    "step_budget": inst.step_budget,
                    "apps": inst.apps,
                    "example": inst.instruction,
                    "subgoals": goals,
                })
            )?;
        }
        return Ok(());
    }
    outln!(
        "{:<32} {:<10} {:>4}  example instruction",
        "template",
        "family",
        "cx"
    )?;
    for t in &all {
        let inst = tasks::instance(t, 0, 0);
        outln!(
            "{:<32} {:<10} {:>4}  {}",
            t.name,
            t.family,
            inst.complexity,
            inst.instruction
        )?;
        for (name, instruction) in subgoals(t, &inst) {
            outln!("{:<49}  sub-goal {name}: {instruction}", "")?;
        }
    }
    let cross = all.iter().filter(|t| t.family == "cross_app").count();
    outln!("\n{} templates ({} cross-app)", all.len(), cross)?;
    Ok(())
}
