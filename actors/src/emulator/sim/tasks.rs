//! SimWorld's task suite: templates with seeded parameters, following AndroidWorld's contract.
//!
//! A [`Template`] builds a [`SimTask`] from a seeded generator and the device's base content:
//! it may add the rows the task is about (and noise around them), and returns the instruction,
//! the complexity (step budget = 10x), the success check (a pure function of the final probe
//! against the initial one and the agent's answer), ordered named sub-goals (each false on the
//! initial state; they feed hindsight goal-shifting), and the oracle's plan.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::task::{instance_seed, StateProbe, TaskInstance, TaskKind, Verdict};

use super::apps::{App, Realism};
use super::content;
use super::oracle::PlanStep;
use super::state::PhoneData;

pub mod calendar;
pub mod clock;
pub mod contacts;
pub mod cross_app;
pub mod expenses;
pub mod files;
pub mod messages;
pub mod notes;
pub mod settings;

/// A success check: (initial probe, final probe, the agent's answer) -> verdict.
pub type Check = Box<dyn Fn(&StateProbe, &StateProbe, Option<&str>) -> Verdict + Send + Sync>;

/// A sub-goal predicate: (initial probe, current probe) -> reached.
pub type Pred = Box<dyn Fn(&StateProbe, &StateProbe) -> bool + Send + Sync>;

/// A named intermediate goal, with the instruction that asks for exactly it (the relabelled
/// instruction of hindsight goal-shifting).
pub struct SubGoal {
    pub name: String,
    pub instruction: String,
    pub check: Pred,
}

impl SubGoal {
    pub fn new(
        name: &str,
        instruction: impl Into<String>,
        check: impl Fn(&StateProbe, &StateProbe) -> bool + Send + Sync + 'static,
    ) -> SubGoal {
        SubGoal {
            name: name.to_string(),
            instruction: instruction.into(),
            check: Box::new(check),
        }
    }
}

/// A built task instance.
pub struct SimTask {
    pub instruction: String,
    /// 1–12; the step budget is 10x this.
    pub complexity: u32,
    pub params: serde_json::Value,
    pub apps: Vec<App>,
    /// The answer an information-retrieval task expects.
    pub answer: Option<String>,
    pub check: Check,
    pub subgoals: Vec<SubGoal>,
    /// The oracle's plan (privileged: built from the task's parameters).
    pub plan: Vec<PlanStep>,
}

impl std::fmt::Debug for SimTask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimTask")
            .field("instruction", &self.instruction)
            .field("complexity", &self.complexity)
            .field("params", &self.params)
            .field("answer", &self.answer)
            .field(
                "subgoals",
                &self.subgoals.iter().map(|s| &s.name).collect::<Vec<_>>(),
            )
            .finish()
    }
}

/// A task template.
pub struct Template {
    /// `family.verb`, e.g. `contacts.add`.
    pub name: &'static str,
    /// The app family, or `cross_app`.
    pub family: &'static str,
    pub kinds: &'static [TaskKind],
    pub build: fn(&mut ChaCha8Rng, &mut PhoneData) -> SimTask,
}

/// Every template of the suite.
pub fn all() -> Vec<&'static Template> {
    [
        settings::TEMPLATES,
        clock::TEMPLATES,
        contacts::TEMPLATES,
        messages::TEMPLATES,
        calendar::TEMPLATES,
        notes::TEMPLATES,
        files::TEMPLATES,
        expenses::TEMPLATES,
        cross_app::TEMPLATES,
    ]
    .into_iter()
    .flatten()
    .collect()
}

pub fn find(name: &str) -> Option<&'static Template> {
    all().into_iter().find(|t| t.name == name)
}

/// The device content and the task for a seed.
pub fn generate(template: &Template, seed: u64, realism: &Realism) -> (PhoneData, SimTask) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut data = content::generate(&mut rng, realism);
    let task = (template.build)(&mut rng, &mut data);
    (data, task)
}

/// The `index`-th instance of a template in the suite seeded by `suite_seed`.
pub fn instance(template: &Template, suite_seed: u64, index: u32) -> TaskInstance {
    let seed = instance_seed(suite_seed, template.name, index);
    let (_, task) = generate(template, seed, &Realism::default());
    TaskInstance {
        template: template.name.to_string(),
        index,
        seed,
        instruction: task.instruction,
        complexity: task.complexity,
        step_budget: 10 * task.complexity,
        family: template.family.to_string(),
        kinds: template.kinds.to_vec(),
        apps: task.apps.iter().map(|a| a.name().to_string()).collect(),
        params: task.params,
    }
}

/// `per_template` instances of every template whose name starts with one of `filters` (all
/// templates when `filters` is empty).
pub fn suite(suite_seed: u64, per_template: u32, filters: &[String]) -> Vec<TaskInstance> {
    let mut out = Vec::new();
    for t in all() {
        if !filters.is_empty() && !filters.iter().any(|f| t.name.starts_with(f.as_str())) {
            continue;
        }
        for i in 0..per_template {
            out.push(instance(t, suite_seed, i));
        }
    }
    out
}

// ---- helpers shared by the template modules ----

/// `after.foreground` is `app`.
pub fn in_app(p: &StateProbe, app: App) -> bool {
    p.foreground.as_deref() == Some(app.package())
}

/// The current screen's key starts with `prefix` (`contacts/New`).
pub fn on_screen(p: &StateProbe, prefix: &str) -> bool {
    p.screen.starts_with(prefix)
}

/// A draft field's text on the current screen.
pub fn field<'a>(p: &'a StateProbe, id: &str) -> &'a str {
    p.fields.get(id).map_or("", String::as_str)
}

/// A checked part of a verdict.
pub fn part(name: &str, ok: bool) -> (String, bool) {
    (name.to_string(), ok)
}

/// Parameters as JSON for the record.
pub fn params(pairs: &[(&str, serde_json::Value)]) -> serde_json::Value {
    let mut map = serde_json::Map::new();
    for (k, v) in pairs {
        map.insert(k.to_string(), v.clone());
    }
    serde_json::Value::Object(map)
}

/// A check for information-retrieval tasks: the answer matches.
pub fn answer_check(expected: String) -> Check {
    Box::new(move |_, _, answer| {
        let ok = answer.is_some_and(|a| crate::task::answer_matches(a, &expected));
        Verdict::from_parts(vec![part("answer", ok)])
    })
}

/// `json!` re-exported for the template modules.
pub fn j<T: serde::Serialize>(v: T) -> serde_json::Value {
    json!(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn suite_is_large_and_well_formed() {
        let all = all();
        let names: BTreeSet<_> = all.iter().map(|t| t.name).collect();
        assert_eq!(names.len(), all.len(), "template names are unique");
        assert!(all.len() >= 40, "at least 40 templates, have {}", all.len());
        let cross = all.iter().filter(|t| t.family == "cross_app").count();
        assert!(cross >= 10, "at least 10 cross-app templates, have {cross}");
        for t in &all {
            assert!(
                t.name.contains('.'),
                "template names are family.verb: {}",
                t.name
            );
        }
    }

    /// The first step after which each sub-goal held on the oracle's run, and the app in the
    /// foreground then.
    fn oracle_reaches(t: &Template, index: u32) -> (SimTask, Vec<(String, Option<String>)>) {
        use crate::emulator::env::Env;
        use crate::emulator::sim::{SimConfig, SimWorld};
        use crate::inference::policy::{OraclePolicy, Policy};
        let task = instance(t, 3, index);
        let cfg = SimConfig {
            width: 360,
            height: 800,
            ..SimConfig::default()
        };
        let (_, sim) = SimWorld::build_world(&cfg, &task).unwrap();
        let mut env = SimWorld::new(cfg);
        let mut obs = env.reset(&task).unwrap();
        let start = env.probe().unwrap();
        let mut oracle = OraclePolicy::new();
        oracle.begin(&task).unwrap();
        let mut reached: Vec<(String, Option<String>)> = Vec::new();
        for _ in 0..task.step_budget {
            let a = oracle.act(&obs).unwrap();
            let done = env.step(&a).unwrap().done;
            let p = env.probe().unwrap();
            for g in &sim.subgoals {
                if !reached.iter().any(|(n, _)| *n == g.name) && (g.check)(&start, &p) {
                    reached.push((g.name.clone(), p.foreground.clone()));
                }
            }
            if done {
                break;
            }
            obs = env.observe().unwrap();
        }
        (sim, reached)
    }

    /// Hindsight goal-shifting needs sub-goals: every template of complexity >= 2 has at least
    /// one, each with its own instruction phrased as a task, and every app a cross-app task
    /// touches has a sub-goal of its own part (one that first holds while that app is in the
    /// foreground, other than merely opening it).
    #[test]
    fn subgoals_cover_the_suite() {
        let mut problems = Vec::new();
        for t in all() {
            let inst = instance(t, 3, 0);
            let (_, sim) = generate(t, inst.seed, &Realism::default());
            if inst.complexity >= 2 && sim.subgoals.is_empty() {
                problems.push(format!(
                    "{}: complexity {} and no sub-goal",
                    t.name, inst.complexity
                ));
            }
            let names: BTreeSet<_> = sim.subgoals.iter().map(|g| g.name.as_str()).collect();
            if names.len() != sim.subgoals.len() {
                problems.push(format!("{}: sub-goal names repeat", t.name));
            }
            for g in &sim.subgoals {
                let i = g.instruction.trim();
                let starts_upper = i.chars().next().is_some_and(char::is_uppercase);
                if i.split_whitespace().count() < 3 || !starts_upper || !i.ends_with('.') {
                    problems.push(format!(
                        "{}/{}: not phrased as a task: {i:?}",
                        t.name, g.name
                    ));
                }
            }
            if !sim.subgoals.is_empty()
                && sim
                    .subgoals
                    .iter()
                    .all(|g| g.instruction == inst.instruction)
            {
                problems.push(format!(
                    "{}: no sub-goal asks for less than the task",
                    t.name
                ));
            }
            if t.family != "cross_app" {
                continue;
            }
            let (sim, reached) = oracle_reaches(t, 0);
            for app in &sim.apps {
                let generic = format!("{}_open", app.name().to_lowercase());
                let own = reached
                    .iter()
                    .any(|(name, fg)| *name != generic && fg.as_deref() == Some(app.package()));
                if !own {
                    problems.push(format!(
                        "{}: no sub-goal for its {} part (reached: {reached:?})",
                        t.name,
                        app.name()
                    ));
                }
            }
        }
        assert!(problems.is_empty(), "{}", problems.join("\n"));
    }

    #[test]
    fn instances_are_reproducible() {
        for t in all() {
            let a = instance(t, 7, 3);
            let b = instance(t, 7, 3);
            assert_eq!(a, b, "{}", t.name);
            assert!(!a.instruction.is_empty());
            assert!((1..=12).contains(&a.complexity), "{}", t.name);
            let (d1, _) = generate(t, a.seed, &Realism::default());
            let (d2, _) = generate(t, a.seed, &Realism::default());
            assert_eq!(d1, d2, "{}", t.name);
        }
    }
}
