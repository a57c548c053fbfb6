//! Experiential memory M^EXP (paper §4.1): entries m^exp_i = ⟨τ_i, g(τ_i), k^intent_i,
//! k^task_i⟩ — a trajectory, its reflective summary, k^intent = φ(instruction) and
//! k^task = ψ(screens) — retrieved by the hybrid score
//!
//! S^exp(Q, o_t) = λ·Sim(φ(Q), k^intent_i) + (1−λ)·Sim(ψ(o_t), k^task_i)
//!
//! whose top K summaries form C^exp. The retrieval strategies are the paper appendix's
//! (Table "Comparison of different retrieval strategies"): top-k over everything, mixed (a
//! fixed share of successes, the rest failures) and success-only. Successes and failures live
//! in two indexes so every strategy is an exact top-k of its side, never a filtered guess.
//!
//! k^task is ψ averaged over the screens the episode saw (then normalised): a trajectory is
//! about a sequence of screens, and at step t the query ψ(o_t) should match an experience that
//! passed through that screen, not only one that started on it.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::memory::encoders::MemoryError;
use crate::memory::index::{HybridLayout, IndexConfig, IndexError, TieredIndex};
use crate::memory::store::{dumps, Entry, TierLog};
use crate::memory::Retrieved;

/// One stored experience.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExperienceEntry {
    pub id: u64,
    pub episode_id: String,
    pub template: String,
    /// Q: the instruction the episode pursued (after hindsight relabelling, the new goal's).
    pub instruction: String,
    pub success: bool,
    pub score: f32,
    /// g(τ): the reflective summary the prompt shows.
    pub summary: String,
    /// τ, compactly: one line per step (`click(0.41, 0.22) on 'Battery'`).
    pub trajectory: Vec<String>,
    pub policy: String,
    /// Who wrote `summary`: the policy model, or the rule-based reflection (entries from
    /// before this field were all rule-based).
    #[serde(default)]
    pub written_by: Writer,
}

/// Who wrote an experience's reflection g(τ).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Writer {
    /// The rule-based reflection (`verifier::summary::reflect`).
    #[default]
    Rules,
    /// The policy model, asked through the Inference actor.
    Model,
}

impl Writer {
    pub fn as_str(self) -> &'static str {
        match self {
            Writer::Rules => "rules",
            Writer::Model => "model",
        }
    }
}

impl Entry for ExperienceEntry {
    fn id(&self) -> u64 {
        self.id
    }
}

/// An experience to add (ids are assigned on insert).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExperienceDraft {
    pub episode_id: String,
    pub template: String,
    pub instruction: String,
    pub success: bool,
    pub score: f32,
    pub summary: String,
    pub trajectory: Vec<String>,
    pub policy: String,
    /// k^task: ψ pooled over the episode's screens.
    pub task_key: Vec<f32>,
    #[serde(default)]
    pub written_by: Writer,
}

/// Which experiences C^exp draws from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Strategy {
    /// The K best by S^exp, successes and failures alike (the paper's default).
    #[default]
    TopK,
    /// round(share·K) best successes and the rest best failures; a side with too few entries
    /// is filled from the other.
    Mixed { success_share: f32 },
    /// The K best successes.
    SuccessOnly,
}

impl std::str::FromStr for Strategy {
    type Err = String;
    /// `top-k`, `success-only`, `mixed` (share 2/3) or `mixed:SHARE`.
    fn from_str(s: &str) -> Result<Strategy, String> {
        match s {
            "top-k" | "topk" => Ok(Strategy::TopK),
            "success-only" => Ok(Strategy::SuccessOnly),
            "mixed" => Ok(Strategy::Mixed {
                success_share: DEFAULT_SUCCESS_SHARE,
            }),
            _ => match s.strip_prefix("mixed:").map(str::parse::<f32>) {
                Some(Ok(share)) if (0.0..=1.0).contains(&share) => Ok(Strategy::Mixed {
                    success_share: share,
                }),
                _ => Err(format!(
                    "unknown retrieval strategy {s:?}: expected top-k, success-only, mixed or mixed:SHARE with SHARE in [0, 1]"
                )),
            },
        }
    }
}

/// The mixed strategy's default share of successes: with K = 3, two successes and one failure.
pub const DEFAULT_SUCCESS_SHARE: f32 = 2.0 / 3.0;

/// How many of K slots the mixed strategy gives to successes.
pub fn success_slots(k: usize, share: f32) -> usize {
    ((share.clamp(0.0, 1.0) * k as f32).round() as usize).min(k)
}

/// The experiential tier.
pub struct ExperientialTier {
    log: TierLog<ExperienceEntry>,
    entries: Vec<ExperienceEntry>,
    layout: HybridLayout,
    successes: TieredIndex,
    failures: TieredIndex,
    episodes: HashSet<String>,
    reindexed: usize,
}

impl ExperientialTier {
    /// Opens the tier in `dir`; vectors are stored raw (`[k_intent ; k_task]`) so the layout's
    /// λ₀ can change without losing anything. Returns it and the torn records discarded.
    pub fn open(
        dir: &Path,
        layout: HybridLayout,
        index: &IndexConfig,
    ) -> Result<(Self, usize), MemoryError> {
        let dim = layout.dim();
        let opened = TierLog::<ExperienceEntry>::open(dir, "experiential", dim)?;
        let cfg = IndexConfig {
            dim,
            ..index.clone()
        };
        let n = opened.entries.len() as u64;
        let loaded = (
            dumps::load(dir, "experiential-success", &cfg, n),
            dumps::load(dir, "experiential-failure", &cfg, n),
        );
        let (successes, failures, covered) = match loaded {
            (Some((s, a)), Some((f, b))) if a == b => (s, f, a),
            _ => (
                TieredIndex::new(cfg.clone()).map_err(MemoryError::Index)?,
                TieredIndex::new(cfg).map_err(MemoryError::Index)?,
                0,
            ),
        };
        let mut tier = ExperientialTier {
            log: opened.log,
            entries: Vec::new(),
            layout,
            successes,
            failures,
            episodes: HashSet::new(),
            reindexed: (n - covered) as usize,
        };
        for (e, raw) in opened
            .entries
            .into_iter()
            .zip(opened.vectors.chunks_exact(dim))
        {
            if e.id >= covered {
                tier.index(&e, raw)?;
            }
            tier.episodes.insert(e.episode_id.clone());
            tier.entries.push(e);
        }
        Ok((tier, opened.discarded))
    }

    fn index(&self, e: &ExperienceEntry, raw: &[f32]) -> Result<(), MemoryError> {
        let (t, v) = raw.split_at(self.layout.text_dim);
        let side = if e.success {
            &self.successes
        } else {
            &self.failures
        };
        match self
            .layout
            .entry(t, v)
            .and_then(|vec| side.insert(e.id, &vec))
        {
            // An entry with a zero key half cannot be scored; it is kept in the log.
            Ok(()) | Err(IndexError::Degenerate { .. }) => Ok(()),
            Err(err) => Err(MemoryError::Index(err)),
        }
    }

    pub fn layout(&self) -> HybridLayout {
        self.layout
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn entries(&self) -> &[ExperienceEntry] {
        &self.entries
    }

    /// Entries indexed from their vectors on open (not covered by an index dump).
    /// Blocks until both indexes have built every graph pending.
    pub fn wait_indexed(&self) {
        self.successes.wait_idle();
        self.failures.wait_idle();
    }

    pub fn reindexed(&self) -> usize {
        self.reindexed
    }

    /// Dumps both indexes into `dir` (see [`dumps`]).
    pub fn checkpoint(&self, dir: &Path) -> Result<(), MemoryError> {
        let n = self.entries.len() as u64;
        dumps::save(dir, "experiential-success", &self.successes, n)?;
        dumps::save(dir, "experiential-failure", &self.failures, n)
    }

    /// Whether an experience of this episode is held.
    pub fn holds_episode(&self, episode_id: &str) -> bool {
        self.episodes.contains(episode_id)
    }

    /// Successes held.
    pub fn successes(&self) -> usize {
        self.entries.iter().filter(|e| e.success).count()
    }

    /// Adds experiences with k^intent (one fsync). Returns their ids.
    pub fn add(
        &mut self,
        drafts: Vec<(ExperienceDraft, Vec<f32>)>,
    ) -> Result<Vec<u64>, MemoryError> {
        let mut rows = Vec::with_capacity(drafts.len());
        for (k, (d, intent)) in drafts.into_iter().enumerate() {
            if intent.len() != self.layout.text_dim || d.task_key.len() != self.layout.image_dim {
                return Err(MemoryError::Index(IndexError::Dimension {
                    op: "adding an experience",
                    expected: self.layout.dim(),
                    got: intent.len() + d.task_key.len(),
                }));
            }
            let mut raw = intent;
            raw.extend_from_slice(&d.task_key);
            let e = ExperienceEntry {
                id: self.log.next_id() + k as u64,
                episode_id: d.episode_id,
                template: d.template,
                instruction: d.instruction,
                success: d.success,
                score: d.score,
                summary: d.summary,
                trajectory: d.trajectory,
                policy: d.policy,
                written_by: d.written_by,
            };
            rows.push((e, raw));
        }
        let batch: Vec<(&ExperienceEntry, &[f32])> =
            rows.iter().map(|(e, v)| (e, v.as_slice())).collect();
        self.log.append(&batch)?;
        let mut ids = Vec::with_capacity(rows.len());
        for (e, raw) in rows {
            self.index(&e, &raw)?;
            ids.push(e.id);
            self.episodes.insert(e.episode_id.clone());
            self.entries.push(e);
        }
        Ok(ids)
    }

    /// C^exp's entries for query vectors φ(Q) and ψ(o_t) at weight `lambda`, under `strategy`.
    pub fn top_k(
        &self,
        q_text: &[f32],
        q_image: &[f32],
        lambda: f32,
        k: usize,
        strategy: Strategy,
    ) -> Result<Vec<Retrieved>, MemoryError> {
        if k == 0 || self.entries.is_empty() {
            return Ok(Vec::new());
        }
        let search = |side: &TieredIndex, n: usize| -> Result<Vec<Retrieved>, MemoryError> {
            if n == 0 {
                return Ok(Vec::new());
            }
            // Over-fetch: episodes that went the same way share one summary, and K copies of
            // one text tell the agent no more than one does.
            let fetch = n.saturating_mul(DISTINCT_OVERFETCH);
            let hits = match side.search_hybrid(&self.layout, q_text, q_image, lambda, fetch) {
                Ok(h) => h,
                Err(IndexError::Degenerate { .. }) => return Ok(Vec::new()),
                Err(e) => return Err(MemoryError::Index(e)),
            };
            Ok(hits
                .into_iter()
                .filter_map(|h| {
                    self.entries.get(h.id as usize).map(|e| Retrieved {
                        id: e.id,
                        score: h.score,
                        text: e.summary.clone(),
                        success: Some(e.success),
                    })
                })
                .collect::<Vec<_>>())
            .map(|mut v| {
                sort_best_first(&mut v);
                distinct(&mut v, n);
                v
            })
        };
        let mut out = match strategy {
            Strategy::SuccessOnly => search(&self.successes, k)?,
            Strategy::TopK => {
                let mut all = search(&self.successes, k)?;
                all.extend(search(&self.failures, k)?);
                sort_best_first(&mut all);
                distinct(&mut all, k);
                all
            }
            Strategy::Mixed { success_share } => {
                let want_s = success_slots(k, success_share);
                // Fetch K from each side so a short side can be filled from the other.
                let s = search(&self.successes, k)?;
                let f = search(&self.failures, k)?;
                let take_s = want_s.min(s.len());
                let take_f = (k - take_s).min(f.len());
                let take_s = (k - take_f).min(s.len());
                let mut all: Vec<Retrieved> = s.into_iter().take(take_s).collect();
                all.extend(f.into_iter().take(take_f));
                all
            }
        };
        sort_best_first(&mut out);
        Ok(out)
    }
}

fn sort_best_first(v: &mut [Retrieved]) {
    v.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.id.cmp(&b.id)));
}

/// How many hits a side fetches per slot, so that `k` distinct texts survive [`distinct`].
const DISTINCT_OVERFETCH: usize = 4;

/// Keeps the first (best) entry of each text, at most `k` of them, in order. `k` is a prompt's
/// handful, so a scan of what is kept beats hashing (and cloning) every text.
fn distinct(v: &mut Vec<Retrieved>, k: usize) {
    let mut kept: Vec<Retrieved> = Vec::with_capacity(k.min(v.len()));
    for r in v.drain(..) {
        if kept.len() == k {
            break;
        }
        if !kept.iter().any(|x| x.text == r.text) {
            kept.push(r);
        }
    }
    *v = kept;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strategies_parse() {
        assert_eq!("top-k".parse::<Strategy>().unwrap(), Strategy::TopK);
        assert_eq!(
            "success-only".parse::<Strategy>().unwrap(),
            Strategy::SuccessOnly
        );
        assert_eq!(
            "mixed:0.5".parse::<Strategy>().unwrap(),
            Strategy::Mixed { success_share: 0.5 }
        );
        assert!("mixed:1.5".parse::<Strategy>().is_err());
        assert!("best".parse::<Strategy>().is_err());
    }

    #[test]
    fn success_slots_round_the_share() {
        assert_eq!(success_slots(3, DEFAULT_SUCCESS_SHARE), 2);
        assert_eq!(success_slots(3, 0.5), 2); // 1.5 rounds away from zero
        assert_eq!(success_slots(4, 0.5), 2);
        assert_eq!(success_slots(3, 0.0), 0);
        assert_eq!(success_slots(3, 1.0), 3);
    }
}
