//! The dispatcher's functional core: the episode queue (task instances x G replicas) and the
//! in-flight ledger that makes each assignment count exactly once.
//!
//! - Workers pull: [`Ledger::next`] hands the next queued member to a worker and records it in
//!   flight.
//! - [`Ledger::complete`] retires an assignment once; a second report of the same episode is
//!   refused (a worker that died after its episode was recorded may be retried, and the retry's
//!   report is then a duplicate).
//! - [`Ledger::fail`] retries a member on a fresh environment up to `max_attempts`; past that a
//!   single episode is given up (recorded as an error by the caller), and a GRPO group (G > 1)
//!   is requeued whole under a new generation, so no biased partial group reaches the learner.
//! - [`Ledger::held_by`] names what a dead worker held; the dispatcher fails each of those (a retry
//!   on a fresh environment, as above).
//! - A given-up episode is *owed* an error record until the recorder acknowledges it
//!   ([`Ledger::owe`], [`Ledger::settle`]); the run is not finished while any is owed, so a
//!   recorder that is down at that moment delays the record instead of losing it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;

use crate::task::TaskInstance;

/// One unit of work handed to a worker.
#[derive(Clone, Debug, PartialEq)]
pub struct Assignment {
    /// `<template>#<index>/<replica>`, with `@g<generation>` once a group was requeued.
    pub episode_id: String,
    pub task: Arc<TaskInstance>,
    pub group: usize,
    pub replica: u32,
    pub generation: u32,
    /// 1 for the first try.
    pub attempt: u32,
}

/// The episode id of a group member.
pub fn episode_id(task: &TaskInstance, replica: u32, generation: u32) -> String {
    if generation == 0 {
        format!("{}#{}/{}", task.template, task.index, replica)
    } else {
        format!(
            "{}#{}/{}@g{}",
            task.template, task.index, replica, generation
        )
    }
}

#[derive(Clone, Debug)]
struct Group {
    task: Arc<TaskInstance>,
    size: u32,
    generation: u32,
    /// Replicas of the current generation recorded.
    done: BTreeSet<u32>,
    /// Whether the group was given up (recorded as errors).
    abandoned: bool,
}

#[derive(Clone, Debug)]
struct Queued {
    group: usize,
    replica: u32,
    generation: u32,
    attempt: u32,
}

/// What [`Ledger::fail`] decided.
#[derive(Clone, Debug, PartialEq)]
pub enum FailAction {
    /// Requeued for another attempt on a fresh environment.
    Retry { attempt: u32 },
    /// The whole group was requeued under a new generation.
    GroupRequeued { generation: u32 },
    /// Given up: the caller records these episodes as errors.
    GiveUp { episodes: Vec<Assignment> },
    /// Not in flight (already completed or never assigned): nothing to do.
    Unknown,
}

/// Counts for metrics and progress.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LedgerStats {
    pub queued: usize,
    pub in_flight: usize,
    pub done: usize,
    /// Episodes expected when every group finishes its current generation.
    pub total: usize,
}

/// The queue and the in-flight ledger.
#[derive(Debug)]
pub struct Ledger {
    groups: Vec<Group>,
    queue: VecDeque<Queued>,
    in_flight: BTreeMap<String, (usize, Assignment)>,
    done: BTreeSet<String>,
    /// Given up, and not yet acknowledged by the recorder: the assignment and the last cause.
    owed: BTreeMap<String, (Assignment, &'static str)>,
    max_attempts: u32,
    max_generations: u32,
}

impl Ledger {
    /// A ledger over `tasks` x `group_size` replicas; episodes in `already_done` (a resumed
    /// run's records) are not queued again.
    pub fn new(
        tasks: Vec<TaskInstance>,
        group_size: u32,
        max_attempts: u32,
        already_done: &BTreeSet<String>,
    ) -> Ledger {
        let group_size = group_size.max(1);
        let mut groups = Vec::with_capacity(tasks.len());
        let mut queue = VecDeque::new();
        let mut done = BTreeSet::new();
        for (g, task) in tasks.into_iter().enumerate() {
            let task = Arc::new(task);
            // A resumed group continues at the newest generation it has records of.
            let generation = (0..8)
                .rev()
                .find(|gen| {
                    (0..group_size).any(|r| already_done.contains(&episode_id(&task, r, *gen)))
                })
                .unwrap_or(0);
            let mut group = Group {
                task: task.clone(),
                size: group_size,
                generation,
                done: BTreeSet::new(),
                abandoned: false,
            };
            for r in 0..group_size {
                let id = episode_id(&task, r, generation);
                if already_done.contains(&id) {
                    group.done.insert(r);
                    done.insert(id);
                } else {
                    queue.push_back(Queued {
                        group: g,
                        replica: r,
                        generation,
                        attempt: 1,
                    });
                }
            }
            groups.push(group);
        }
        Ledger {
            groups,
            queue,
            in_flight: BTreeMap::new(),
            done,
            owed: BTreeMap::new(),
            max_attempts: max_attempts.max(1),
            max_generations: 3,
        }
    }

    /// The next assignment for `worker`, if any is queued.
    pub fn next(&mut self, worker: usize) -> Option<Assignment> {
        while let Some(q) = self.queue.pop_front() {
            let group = &self.groups[q.group];
            if group.abandoned || q.generation != group.generation {
                continue;
            }
            let a = Assignment {
                episode_id: episode_id(&group.task, q.replica, q.generation),
                task: group.task.clone(),
                group: q.group,
                replica: q.replica,
                generation: q.generation,
                attempt: q.attempt,
            };
            self.in_flight
                .insert(a.episode_id.clone(), (worker, a.clone()));
            return Some(a);
        }
        None
    }

    /// Marks an episode recorded. Returns false for a duplicate or an unknown episode.
    pub fn complete(&mut self, episode_id: &str) -> bool {
        let Some((_, a)) = self.in_flight.remove(episode_id) else {
            return false;
        };
        if !self.done.insert(a.episode_id.clone()) {
            return false;
        }
        let group = &mut self.groups[a.group];
        if a.generation == group.generation {
            group.done.insert(a.replica);
        }
        true
    }

    /// Whether an episode is already recorded.
    pub fn is_done(&self, episode_id: &str) -> bool {
        self.done.contains(episode_id)
    }

    /// An in-flight episode failed (its worker survives or not).
    pub fn fail(&mut self, id: &str) -> FailAction {
        let Some((_, a)) = self.in_flight.remove(id) else {
            return FailAction::Unknown;
        };
        let group = &mut self.groups[a.group];
        if a.generation != group.generation {
            // A member of a generation already requeued: dropped.
            return FailAction::Unknown;
        }
        if group.abandoned {
            self.done.insert(a.episode_id.clone());
            return FailAction::GiveUp { episodes: vec![a] };
        }
        if a.attempt < self.max_attempts {
            // Retried first, before other queued work, on whichever fresh env asks next.
            self.queue.push_front(Queued {
                group: a.group,
                replica: a.replica,
                generation: a.generation,
                attempt: a.attempt + 1,
            });
            return FailAction::Retry {
                attempt: a.attempt + 1,
            };
        }
        if group.size > 1 && group.generation + 1 < self.max_generations {
            group.generation += 1;
            group.done.clear();
            let generation = group.generation;
            for r in 0..group.size {
                self.queue.push_back(Queued {
                    group: a.group,
                    replica: r,
                    generation,
                    attempt: 1,
                });
            }
            return FailAction::GroupRequeued { generation };
        }
        // Given up: the members of the current generation that are not recorded yet.
        group.abandoned = true;
        let (task, generation, size) = (group.task.clone(), group.generation, group.size);
        let mut episodes = vec![a.clone()];
        for r in (0..size).filter(|r| *r != a.replica && !group.done.contains(r)) {
            let id = episode_id(&task, r, generation);
            if self.in_flight.contains_key(&id) {
                // Still running: it will be recorded when it finishes.
                continue;
            }
            episodes.push(Assignment {
                episode_id: id,
                task: task.clone(),
                group: a.group,
                replica: r,
                generation,
                attempt: 0,
            });
        }
        for e in &episodes {
            self.done.insert(e.episode_id.clone());
        }
        FailAction::GiveUp { episodes }
    }

    /// The assignments a lost worker held (each is then failed by the caller).
    pub fn held_by(&self, worker: usize) -> Vec<String> {
        self.in_flight
            .iter()
            .filter(|(_, (w, _))| *w == worker)
            .map(|(id, _)| id.clone())
            .collect()
    }

    /// A given-up episode now needs its error record written.
    pub fn owe(&mut self, a: Assignment, cause: &'static str) {
        self.owed.insert(a.episode_id.clone(), (a, cause));
    }

    /// The error records still owed.
    pub fn owed(&self) -> Vec<(Assignment, &'static str)> {
        self.owed.values().cloned().collect()
    }

    /// The recorder acknowledged an owed record; false if it was not owed.
    pub fn settle(&mut self, id: &str) -> bool {
        self.owed.remove(id).is_some()
    }

    /// Every group finished (recorded, or given up with its error record written).
    pub fn finished(&self) -> bool {
        self.live_queued() == 0
            && self.in_flight.is_empty()
            && self.owed.is_empty()
            && self
                .groups
                .iter()
                .all(|g| g.abandoned || g.done.len() as u32 == g.size)
    }

    /// Queued members of live generations (stale entries are skipped by [`Ledger::next`]).
    fn live_queued(&self) -> usize {
        self.queue
            .iter()
            .filter(|q| {
                let g = &self.groups[q.group];
                !g.abandoned && q.generation == g.generation
            })
            .count()
    }

    pub fn stats(&self) -> LedgerStats {
        let remaining: usize = self
            .groups
            .iter()
            .filter(|g| !g.abandoned)
            .map(|g| (g.size as usize).saturating_sub(g.done.len()))
            .sum();
        let abandoned_running = self
            .in_flight
            .values()
            .filter(|(_, a)| self.groups[a.group].abandoned)
            .count();
        LedgerStats {
            queued: self.live_queued(),
            in_flight: self.in_flight.len(),
            done: self.done.len(),
            total: self.done.len() + remaining + abandoned_running,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn task(i: u32) -> TaskInstance {
        TaskInstance {
            template: "t.x".into(),
            index: i,
            seed: u64::from(i),
            instruction: String::new(),
            complexity: 1,
            step_budget: 10,
            family: "t".into(),
            kinds: vec![],
            apps: vec![],
            params: serde_json::Value::Null,
        }
    }

    #[test]
    fn a_given_up_episode_is_owed_until_its_record_is_acknowledged() {
        let mut l = Ledger::new(vec![task(0)], 1, 1, &BTreeSet::new());
        let a = l.next(0).unwrap();
        let FailAction::GiveUp { episodes } = l.fail(&a.episode_id) else {
            panic!("one attempt allowed")
        };
        for e in episodes {
            l.owe(e, "peer");
        }
        assert!(!l.finished(), "the error record is not written yet");
        assert_eq!(l.owed().len(), 1);
        assert!(!l.settle("someone else"));
        assert!(l.settle(&a.episode_id));
        assert!(l.finished());
        assert!(!l.settle(&a.episode_id), "settled once");
    }

    #[test]
    fn retries_then_gives_up_single_episodes() {
        let mut l = Ledger::new(vec![task(0)], 1, 2, &BTreeSet::new());
        let a = l.next(0).unwrap();
        assert_eq!(l.fail(&a.episode_id), FailAction::Retry { attempt: 2 });
        let b = l.next(1).unwrap();
        assert_eq!(b.attempt, 2);
        match l.fail(&b.episode_id) {
            FailAction::GiveUp { episodes } => assert_eq!(episodes.len(), 1),
            other => panic!("{other:?}"),
        }
        assert!(l.finished());
        assert_eq!(l.fail(&b.episode_id), FailAction::Unknown);
    }

    #[test]
    fn a_group_is_requeued_whole() {
        let mut l = Ledger::new(vec![task(0)], 3, 1, &BTreeSet::new());
        let a = l.next(0).unwrap();
        let b = l.next(1).unwrap();
        assert!(l.complete(&a.episode_id));
        assert_eq!(
            l.fail(&b.episode_id),
            FailAction::GroupRequeued { generation: 1 }
        );
        // The old generation's last member is dropped from the queue; three new ones follow.
        let ids: Vec<String> = std::iter::from_fn(|| l.next(0))
            .map(|a| a.episode_id)
            .collect();
        assert_eq!(ids, ["t.x#0/0@g1", "t.x#0/1@g1", "t.x#0/2@g1"]);
        for id in &ids {
            assert!(l.complete(id));
        }
        assert!(l.finished());
        assert!(!l.complete(&ids[0]), "a duplicate report is refused");
    }

    #[test]
    fn resume_skips_recorded_episodes() {
        let done: BTreeSet<String> = ["t.x#0/0".to_string(), "t.x#1/0".to_string()].into();
        let mut l = Ledger::new((0..3).map(task).collect(), 1, 3, &done);
        let a = l.next(0).unwrap();
        assert_eq!(a.episode_id, "t.x#2/0");
        assert!(l.next(0).is_none());
        assert!(l.complete(&a.episode_id));
        assert!(l.finished());
        assert_eq!(l.stats().done, 3);
    }

    #[derive(Clone, Debug)]
    enum Op {
        Next(usize),
        Complete(usize),
        Fail(usize),
        Lose(usize),
    }

    fn op() -> impl Strategy<Value = Op> {
        prop_oneof![
            (0usize..4).prop_map(Op::Next),
            (0usize..8).prop_map(Op::Complete),
            (0usize..8).prop_map(Op::Fail),
            (0usize..4).prop_map(Op::Lose),
        ]
    }

    proptest! {
        /// Whatever happens, every episode ends recorded or given up exactly once, nothing is
        /// lost, and no episode is completed twice.
        #[test]
        fn nothing_lost_nothing_duplicated(
            n in 1u32..6, g in 1u32..4, attempts in 1u32..4,
            ops in prop::collection::vec(op(), 0..80),
        ) {
            let mut l = Ledger::new((0..n).map(task).collect(), g, attempts, &BTreeSet::new());
            let mut held: Vec<(usize, String)> = Vec::new();
            let mut completed = BTreeSet::new();
            let mut given_up = BTreeSet::new();
            let mut apply = |l: &mut Ledger, held: &mut Vec<(usize, String)>, op: Op| match op {
                Op::Next(w) => if let Some(a) = l.next(w) { held.push((w, a.episode_id)); },
                Op::Complete(i) if !held.is_empty() => {
                    let (_, id) = held.remove(i % held.len());
                    if l.complete(&id) { assert!(completed.insert(id)); }
                }
                Op::Fail(i) if !held.is_empty() => {
                    let (_, id) = held.remove(i % held.len());
                    if let FailAction::GiveUp { episodes } = l.fail(&id) {
                        for e in episodes { assert!(given_up.insert(e.episode_id)); }
                    }
                }
                Op::Lose(w) => {
                    for id in l.held_by(w) {
                        held.retain(|(_, h)| *h != id);
                        if let FailAction::GiveUp { episodes } = l.fail(&id) {
                            for e in episodes { assert!(given_up.insert(e.episode_id)); }
                        }
                    }
                }
                _ => {}
            };
            for o in ops {
                apply(&mut l, &mut held, o);
            }
            // Drain: finish everything still queued or held.
            let mut guard = 0;
            while !l.finished() {
                guard += 1;
                prop_assert!(guard < 10_000, "the ledger never finishes");
                if let Some((_, id)) = held.pop() {
                    if l.complete(&id) { prop_assert!(completed.insert(id)); }
                } else if let Some(a) = l.next(0) {
                    held.push((0, a.episode_id));
                } else {
                    prop_assert!(false, "not finished, yet nothing queued or held: {:?}", l.stats());
                }
            }
            prop_assert!(completed.is_disjoint(&given_up));
            // Every group's final generation is fully accounted for.
            for t in 0..n {
                let task = task(t);
                let accounted = (0..8).any(|gen| (0..g).all(|r| {
                    let id = episode_id(&task, r, gen);
                    completed.contains(&id) || given_up.contains(&id)
                }));
                prop_assert!(accounted, "task {t} has no complete generation");
            }
            prop_assert_eq!(l.stats().done, completed.len() + given_up.len());
        }
    }
}
