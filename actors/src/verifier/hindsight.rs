//! Hindsight goal-shifting (paper §4.2): a failed trajectory τ for goal g whose prefix τ_{0:k}
//! reached another sub-goal g' of its task becomes a success for g'. That is
//! D_GS = {(τ_{0:k}, g') | Verify(τ_{0:k}, g') = 1}.
//!
//! For each sub-goal g' the relabel uses the *earliest* k after which g' holds — and only
//! sub-goals that did not hold on the initial state, so nothing is learnt from a state the
//! agent found rather than made. Verify is real:
//!
//! - **SimWorld** ([`Hindsight::Replay`]): the episode's actions are replayed from the
//!   instance's initial state (a SimWorld instance is deterministic in its seed: the same
//!   actions give the same states, pop-ups included), and g' is checked on the state each
//!   prefix leaves. One replay of the whole episode yields the end state of every prefix, so
//!   Verify(τ_{0:k}, g') for every k costs one replay. A replay whose states disagree with what
//!   the episode itself probed (an environment that was not the plain instance, e.g. injected
//!   faults that changed state) yields no sub-goal at all: it is counted, never guessed.
//! - **adb** ([`Hindsight::Probes`]): a device cannot be replayed, so sub-goals are judged on
//!   the state probes the worker took after every step of the episode, and only for the
//!   templates whose checks the adb probe can evaluate ([`probe::SUPPORTED`]); the test
//!   `adb_probes_judge_subgoals_as_simworld_does` holds each of their sub-goals to the same
//!   per-step verdicts on the adb-visible probe as on SimWorld's full one.
//!
//! Successful episodes record which sub-goals they reached too (`EpisodeRecord::subgoals`),
//! but only failures feed D_GS ([`relabels`]).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::action::Action;
use crate::emulator::adb::probe;
use crate::emulator::env::{EmulatorError, Env, TaskJudge};
use crate::emulator::sim::tasks::{self, SubGoal};
use crate::emulator::sim::{SimConfig, SimWorld};
use crate::task::{StateProbe, TaskInstance, Verdict};
use crate::trajectory::{EpisodeRecord, Outcome, SubgoalReached, Trajectory};

/// How the Verifier establishes which sub-goals an episode reached.
#[derive(Clone, Debug, PartialEq)]
pub enum Hindsight {
    /// Replay the episode on a SimWorld built with this configuration.
    Replay(SimConfig),
    /// Judge the episode's own per-step probes (adb devices), with the sub-goals SimWorld
    /// builds for the instance under this configuration.
    Probes(SimConfig),
    /// No goal-shifting (a backend without sub-goals).
    Off,
}

/// What verified a sub-goal.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Replay,
    Probes,
    /// Not evaluated (goal-shifting off, or the template's sub-goals are not judgeable here).
    None,
}

impl Method {
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Replay => "replay",
            Method::Probes => "probes",
            Method::None => "none",
        }
    }
}

/// The sub-goals an episode reached, and how that was established.
#[derive(Clone, Debug, PartialEq)]
pub struct Shift {
    pub reached: Vec<SubgoalReached>,
    pub method: Method,
    /// Time the replay took (SimWorld).
    pub replay: Option<Duration>,
    /// The replay disagreed with the episode's own probes: nothing was kept.
    pub diverged: bool,
}

impl Shift {
    fn none() -> Shift {
        Shift {
            reached: Vec::new(),
            method: Method::None,
            replay: None,
            diverged: false,
        }
    }
}

/// The earliest k for each sub-goal: `states[k]` is the state after step k; a sub-goal that
/// holds on `start` already is left out. In the task's sub-goal order.
pub fn earliest(
    goals: &[SubGoal],
    start: &StateProbe,
    states: &[StateProbe],
) -> Vec<SubgoalReached> {
    goals
        .iter()
        .filter(|g| !(g.check)(start, start))
        .filter_map(|g| {
            let k = states.iter().position(|s| (g.check)(start, s))?;
            Some(SubgoalReached {
                name: g.name.clone(),
                instruction: g.instruction.clone(),
                step: k as u32,
            })
        })
        .collect()
}

/// The sub-goals SimWorld builds for an instance.
pub fn subgoals(cfg: &SimConfig, task: &TaskInstance) -> Result<Vec<SubGoal>, EmulatorError> {
    let template = tasks::find(&task.template)
        .ok_or_else(|| EmulatorError::UnknownTask(task.template.clone()))?;
    Ok(tasks::generate(template, task.seed, &cfg.realism)
        .1
        .subgoals)
}

/// Replays `actions` from the instance's initial state: the initial probe and the probe after
/// each action (nothing is rendered; the UI tree is composed for the probe).
pub fn replay(
    cfg: &SimConfig,
    task: &TaskInstance,
    actions: &[Action],
) -> Result<(StateProbe, Vec<StateProbe>), EmulatorError> {
    replay_world(cfg, task, actions).map(|(start, states, _)| (start, states))
}

/// [`replay`], and the world it ran on, which holds the instance's check and sub-goals.
fn replay_world(
    cfg: &SimConfig,
    task: &TaskInstance,
    actions: &[Action],
) -> Result<(StateProbe, Vec<StateProbe>, SimWorld), EmulatorError> {
    let mut sim = SimWorld::new(cfg.clone());
    sim.reset_without_render(task)?;
    let start = sim.probe()?;
    let mut states = Vec::with_capacity(actions.len());
    for a in actions {
        sim.step(a)?;
        states.push(sim.probe()?);
    }
    Ok((start, states, sim))
}

/// Verify(τ_{0:k}, g'): replays the prefix from the instance's initial state and checks the
/// sub-goal named `goal` on the state it leaves (false if it held from the start).
pub fn verify(
    cfg: &SimConfig,
    task: &TaskInstance,
    prefix: &[Action],
    goal: &str,
) -> Result<bool, EmulatorError> {
    let goals = subgoals(cfg, task)?;
    let Some(g) = goals.iter().find(|g| g.name == goal) else {
        return Ok(false);
    };
    let (start, states) = replay(cfg, task, prefix)?;
    let end = states.last().unwrap_or(&start);
    Ok(!(g.check)(&start, &start) && (g.check)(&start, end))
}

/// What the worker saw of an episode live: the probe at the start, the one after the last
/// step (the start's, for an episode with no steps), and every step's where the sub-goals are
/// judged on the episode's own probes (adb devices; empty otherwise: a replay is checked
/// against the start and the end alone, so a SimWorld worker keeps no per-step probe).
#[derive(Clone, Copy)]
pub struct Live<'a> {
    pub start: &'a StateProbe,
    pub end: &'a StateProbe,
    pub steps: &'a [StateProbe],
}

impl<'a> Live<'a> {
    /// From every step's probe: the end is the last of them.
    pub fn of_steps(start: &'a StateProbe, steps: &'a [StateProbe]) -> Live<'a> {
        Live {
            start,
            end: steps.last().unwrap_or(start),
            steps,
        }
    }
}

/// Whether a replay reproduced the episode: the same device data at the start and after the
/// last step.
fn agrees(start: &StateProbe, states: &[StateProbe], live: Live<'_>) -> bool {
    start.device == live.start.device && states.last().unwrap_or(start).device == live.end.device
}

/// The sub-goals an episode reached: `actions` are its steps' actions, `live` the probes the
/// worker took.
pub fn shift(
    how: &Hindsight,
    task: &TaskInstance,
    actions: &[Action],
    live: Live<'_>,
) -> Result<Shift, EmulatorError> {
    shift_with_world(how, task, actions, live).map(|(s, _)| s)
}

/// [`shift`], and the episode's success check run on `live`'s start and end with `answer`
/// where the shift replayed it: the replay's world holds the instance's check, so the
/// Verifier need not build the world once more to judge (`None` without a replay).
pub fn shift_and_judge(
    how: &Hindsight,
    task: &TaskInstance,
    actions: &[Action],
    live: Live<'_>,
    answer: Option<&str>,
) -> Result<(Shift, Option<Verdict>), EmulatorError> {
    let (shift, world) = shift_with_world(how, task, actions, live)?;
    let verdict = match world {
        Some(w) => Some(w.judge(task, live.start, live.end, answer)?),
        None => None,
    };
    Ok((shift, verdict))
}

fn shift_with_world(
    how: &Hindsight,
    task: &TaskInstance,
    actions: &[Action],
    live: Live<'_>,
) -> Result<(Shift, Option<SimWorld>), EmulatorError> {
    match how {
        Hindsight::Off => Ok((Shift::none(), None)),
        Hindsight::Replay(cfg) => {
            let t0 = Instant::now();
            let (start, states, world) = replay_world(cfg, task, actions)?;
            let replay = Some(t0.elapsed());
            let diverged = !agrees(&start, &states, live);
            let reached = match world.subgoals() {
                Some(goals) if !diverged => earliest(goals, &start, &states),
                _ => Vec::new(),
            };
            let shift = Shift {
                reached,
                method: Method::Replay,
                replay,
                diverged,
            };
            Ok((shift, Some(world)))
        }
        Hindsight::Probes(cfg) => {
            if !probe::is_supported(&task.template) || live.steps.len() != actions.len() {
                return Ok((Shift::none(), None));
            }
            let goals = subgoals(cfg, task)?;
            let shift = Shift {
                reached: earliest(&goals, live.start, live.steps),
                method: Method::Probes,
                replay: None,
                diverged: false,
            };
            Ok((shift, None))
        }
    }
}

/// One D_GS sample: the prefix τ_{0:k} of a failed episode under the instruction of the
/// sub-goal g' it reached. Written to the run directory's `relabels.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Relabel {
    /// `<episode id>><sub-goal>`: unique within a run (the exactly-once key).
    pub id: String,
    /// The episode the prefix comes from.
    pub episode_id: String,
    /// The original task instance (its template and seed rebuild the initial state).
    pub task: TaskInstance,
    pub policy: String,
    /// How the original episode ended (never `success`).
    pub outcome: Outcome,
    /// g': the sub-goal's name.
    pub subgoal: String,
    /// k: the last step of the prefix.
    pub step: u32,
    /// (τ_{0:k}, g'): the steps 0..=k under g''s instruction.
    pub trajectory: Trajectory,
}

/// The relabel id of an episode's sub-goal.
pub fn relabel_id(episode_id: &str, subgoal: &str) -> String {
    format!("{episode_id}>{subgoal}")
}

/// D_GS of one judged episode: one relabel per sub-goal it reached, none for a success.
pub fn relabels(record: &EpisodeRecord) -> Vec<Relabel> {
    if record.outcome == Outcome::Success {
        return Vec::new();
    }
    let trajectory = record.trajectory();
    record
        .subgoals
        .iter()
        .filter(|g| (g.step as usize) < record.steps.len())
        .map(|g| Relabel {
            id: relabel_id(&record.episode_id, &g.name),
            episode_id: record.episode_id.clone(),
            task: record.task.clone(),
            policy: record.policy.clone(),
            outcome: record.outcome,
            subgoal: g.name.clone(),
            step: g.step,
            trajectory: trajectory.relabelled_prefix(g.step as usize + 1, &g.instruction),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::Realism;
    use crate::inference::policy::{OraclePolicy, Policy};
    use crate::trajectory::Step;

    fn cfg() -> SimConfig {
        SimConfig {
            width: 360,
            height: 800,
            realism: Realism::default(),
        }
    }

    /// The oracle's actions on an instance, with SimWorld's probes after each.
    fn oracle_actions(task: &TaskInstance) -> Vec<Action> {
        let mut env = SimWorld::new(cfg());
        let mut obs = env.reset(task).unwrap();
        let mut oracle = OraclePolicy::new();
        oracle.begin(task).unwrap();
        let mut out = Vec::new();
        for _ in 0..task.step_budget {
            let a = oracle.act(&obs).unwrap();
            out.push(a.clone());
            if env.step(&a).unwrap().done {
                break;
            }
            obs = env.observe().unwrap();
        }
        out
    }

    fn record(task: &TaskInstance, actions: &[Action], outcome: Outcome) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: format!("{}#{}/0", task.template, task.index),
            task: task.clone(),
            replica: 0,
            policy: "test".into(),
            steps: actions
                .iter()
                .enumerate()
                .map(|(i, a)| Step::of_action(i as u32, a.clone()))
                .collect(),
            outcome,
            score: 0.0,
            reward: 0.0,
            answer: None,
            completed: false,
            parts: vec![],
            subgoals: vec![],
            error: None,
            wall_ms: 0,
            node: None,
        }
    }

    fn instance(name: &str) -> TaskInstance {
        tasks::instance(tasks::find(name).unwrap(), 11, 0)
    }

    #[test]
    fn earliest_skips_goals_true_at_the_start_and_takes_the_first_k() {
        let goals = vec![
            SubGoal::new("wifi_on", "Turn Wi-Fi on.", |_, a| a.device.settings.wifi),
            SubGoal::new("in_settings", "Open Settings.", |_, a| {
                a.screen == "settings"
            }),
        ];
        let start = StateProbe {
            screen: "settings".into(),
            ..StateProbe::default()
        };
        let mut s1 = start.clone();
        s1.device.settings.wifi = !start.device.settings.wifi;
        let on = s1.device.settings.wifi;
        let mut s2 = s1.clone();
        s2.screen = "home".into();
        let states = vec![start.clone(), s1.clone(), s2.clone(), s1.clone()];
        let r = earliest(&goals, &start, &states);
        if on {
            assert_eq!(r.len(), 1, "{r:?}");
            assert_eq!((r[0].name.as_str(), r[0].step), ("wifi_on", 1));
            assert_eq!(r[0].instruction, "Turn Wi-Fi on.");
        } else {
            assert!(r.is_empty(), "wifi was on at the start: {r:?}");
        }
        // `in_settings` held at the start: never a relabel, even though it holds again later.
        assert!(r.iter().all(|g| g.name != "in_settings"));
    }

    /// A failed cross-app episode that finished its first app's part (the note is saved) and
    /// then wandered off yields exactly the relabels of the sub-goals it reached, each at the
    /// earliest k, and each relabel's prefix passes Verify on an independent replay; the second
    /// app's sub-goals yield none.
    #[test]
    fn a_cross_app_failure_relabels_its_finished_first_part() {
        let task = instance("cross_app.note_share_sms");
        let oracle = oracle_actions(&task);
        let (start, states) = replay(&cfg(), &task, &oracle).unwrap();
        let goals = subgoals(&cfg(), &task).unwrap();
        let saved = goals.iter().find(|g| g.name == "note_saved").unwrap();
        let k = states
            .iter()
            .position(|s| (saved.check)(&start, s))
            .unwrap();
        // The first part's prefix, then the agent goes home and gives up.
        let mut actions = oracle[..=k].to_vec();
        actions.extend([Action::NavigateHome, Action::Impossible]);
        let mut rec = record(&task, &actions, Outcome::Failure);
        let live = replay(&cfg(), &task, &actions).unwrap();
        let s = shift(
            &Hindsight::Replay(cfg()),
            &task,
            &actions,
            Live::of_steps(&live.0, &live.1),
        )
        .unwrap();
        assert!(!s.diverged);
        assert_eq!(s.method, Method::Replay);
        let names: Vec<&str> = s.reached.iter().map(|g| g.name.as_str()).collect();
        assert!(names.contains(&"note_saved"), "{names:?}");
        for later in ["messages_open", "message_typed", "message_sent"] {
            assert!(
                !names.contains(&later),
                "{later} was never reached: {names:?}"
            );
        }
        let got = s.reached.iter().find(|g| g.name == "note_saved").unwrap();
        assert_eq!(got.step as usize, k, "the earliest prefix end");
        rec.subgoals = s.reached.clone();
        let rl = relabels(&rec);
        assert_eq!(rl.len(), s.reached.len());
        for r in &rl {
            assert_eq!(r.trajectory.steps.len(), r.step as usize + 1);
            assert_eq!(r.id, relabel_id(&rec.episode_id, &r.subgoal));
            let prefix = r.trajectory.actions();
            assert!(
                verify(&cfg(), &task, &prefix, &r.subgoal).unwrap(),
                "{}",
                r.subgoal
            );
            // One step shorter does not reach it: k is the earliest.
            let shorter = &prefix[..prefix.len() - 1];
            assert!(
                !verify(&cfg(), &task, shorter, &r.subgoal).unwrap(),
                "{}",
                r.subgoal
            );
        }
        let note = rl.iter().find(|r| r.subgoal == "note_saved").unwrap();
        assert_eq!(note.trajectory.instruction, saved.instruction);
    }

    #[test]
    fn a_success_reaches_subgoals_but_yields_no_relabel() {
        let task = instance("clock.alarm_create");
        let oracle = oracle_actions(&task);
        let live = replay(&cfg(), &task, &oracle).unwrap();
        let s = shift(
            &Hindsight::Replay(cfg()),
            &task,
            &oracle,
            Live::of_steps(&live.0, &live.1),
        )
        .unwrap();
        assert!(!s.reached.is_empty());
        let mut rec = record(&task, &oracle, Outcome::Success);
        rec.subgoals = s.reached;
        assert!(relabels(&rec).is_empty());
        rec.outcome = Outcome::BudgetExhausted;
        assert_eq!(relabels(&rec).len(), rec.subgoals.len());
    }

    #[test]
    fn a_replay_that_disagrees_with_the_episode_keeps_nothing() {
        let task = instance("clock.alarm_create");
        let oracle = oracle_actions(&task);
        let (start, mut states) = replay(&cfg(), &task, &oracle).unwrap();
        states.last_mut().unwrap().device.clock.alarms.clear();
        let s = shift(
            &Hindsight::Replay(cfg()),
            &task,
            &oracle,
            Live::of_steps(&start, &states),
        )
        .unwrap();
        assert!(s.diverged);
        assert!(s.reached.is_empty());
    }

    /// A SimWorld worker hands over only the start and the end: a replay that ends elsewhere is
    /// still caught, and one that ends where the episode did is not flagged.
    #[test]
    fn a_replay_is_checked_against_the_live_end_without_per_step_probes() {
        let task = instance("clock.alarm_create");
        let oracle = oracle_actions(&task);
        let (start, states) = replay(&cfg(), &task, &oracle).unwrap();
        let mut wrong = states.last().unwrap().clone();
        wrong.device.clock.alarms.clear();
        let live = |end| Live {
            start: &start,
            end,
            steps: &[],
        };
        let s = shift(&Hindsight::Replay(cfg()), &task, &oracle, live(&wrong)).unwrap();
        assert!(s.diverged && s.reached.is_empty());
        let end = states.last().unwrap();
        let s = shift(&Hindsight::Replay(cfg()), &task, &oracle, live(end)).unwrap();
        assert!(!s.diverged && !s.reached.is_empty());
    }

    #[test]
    fn doing_nothing_reaches_nothing() {
        for t in tasks::all() {
            let task = tasks::instance(t, 5, 0);
            let actions = vec![Action::Wait, Action::Wait];
            let (start, states) = replay(&cfg(), &task, &actions).unwrap();
            let s = shift(
                &Hindsight::Replay(cfg()),
                &task,
                &actions,
                Live::of_steps(&start, &states),
            )
            .unwrap();
            assert!(s.reached.is_empty(), "{}: {:?}", t.name, s.reached);
        }
    }

    /// On adb the sub-goals are judged on the adb-visible probe: for every supported template,
    /// along the oracle's run, each sub-goal holds on the projected probe exactly when it holds
    /// on SimWorld's full one.
    #[test]
    fn adb_probes_judge_subgoals_as_simworld_does() {
        for name in probe::SUPPORTED {
            let task = instance(name);
            let goals = subgoals(&cfg(), &task).unwrap();
            let mut env = SimWorld::new(cfg());
            let mut obs = env.reset(&task).unwrap();
            let start = env.probe().unwrap();
            let pstart = probe::project(&start, &env.ui_tree().unwrap());
            let mut oracle = OraclePolicy::new();
            oracle.begin(&task).unwrap();
            let (mut full, mut seen) = (Vec::new(), Vec::new());
            for _ in 0..task.step_budget {
                let a = oracle.act(&obs).unwrap();
                let done = env.step(&a).unwrap().done;
                let p = env.probe().unwrap();
                seen.push(probe::project(&p, &env.ui_tree().unwrap()));
                full.push(p);
                if done {
                    break;
                }
                obs = env.observe().unwrap();
            }
            let on_full = earliest(&goals, &start, &full);
            let on_adb = earliest(&goals, &pstart, &seen);
            assert_eq!(on_adb, on_full, "{name}");
            assert!(
                !on_full.is_empty(),
                "{name}: the oracle reaches its sub-goals"
            );
            let live = shift(
                &Hindsight::Probes(cfg()),
                &task,
                &vec![Action::Wait; seen.len()],
                Live::of_steps(&pstart, &seen),
            )
            .unwrap();
            assert_eq!(live.method, Method::Probes);
            assert_eq!(live.reached, on_full, "{name}");
        }
    }
}
