//! Semantic memory M^SEM (paper §4.1): entries m^sem_i = ⟨k^sem_i, d_i⟩, a rule text d_i and
//! its key k^sem_i = φ(Q_hist), retrieved by S^sem(Q, m_i) = cos(φ(Q), k^sem_i); the top K
//! descriptions form C^sem.
//!
//! Seeded from a rules file (TOML `[[rule]]` tables with `text` and an optional `when`, the
//! situations it applies to, whose embedding is the key), and grown from successful
//! trajectories (key: φ of that episode's instruction). A rule text already held is not added
//! twice.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::memory::encoders::MemoryError;
use crate::memory::index::{IndexConfig, TieredIndex};
use crate::memory::store::{dumps, Entry, TierLog};
use crate::memory::Retrieved;

/// The SimWorld seed rules shipped with segactl.
pub const SIMWORLD_RULES: &str = include_str!("../../assets/memory/simworld-rules.toml");

/// Where a rule came from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RuleSource {
    /// A rules file.
    Seed { file: String },
    /// Distilled from a successful episode.
    Learned { episode: String },
    /// `segactl memory import`.
    Imported,
}

/// One stored rule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SemanticEntry {
    pub id: u64,
    /// d_i, as the prompt shows it.
    pub text: String,
    /// The text whose embedding is the key (the rule's situations, or the instruction it was
    /// learned from); `text` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub when: Option<String>,
    pub source: RuleSource,
}

impl Entry for SemanticEntry {
    fn id(&self) -> u64 {
        self.id
    }
}

impl SemanticEntry {
    /// The text φ embeds into the key.
    pub fn key_text(&self) -> &str {
        self.when.as_deref().unwrap_or(&self.text)
    }
}

/// A rule to add (the id is assigned on insert).
#[derive(Clone, Debug, PartialEq)]
pub struct RuleDraft {
    pub text: String,
    pub when: Option<String>,
    pub source: RuleSource,
}

impl RuleDraft {
    pub fn key_text(&self) -> &str {
        self.when.as_deref().unwrap_or(&self.text)
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RulesFile {
    #[serde(default)]
    rule: Vec<RuleRow>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RuleRow {
    text: String,
    #[serde(default)]
    when: Option<String>,
}

/// Parses a rules file (`[[rule]] text = "…" when = "…"`); `origin` names it in errors and in
/// each rule's source.
pub fn parse_rules(origin: &str, toml_text: &str) -> Result<Vec<RuleDraft>, MemoryError> {
    let file: RulesFile = toml::from_str(toml_text).map_err(|e| MemoryError::Corrupt {
        path: origin.into(),
        detail: format!("not a rules file: {e}"),
    })?;
    file.rule
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            if r.text.trim().is_empty() {
                return Err(MemoryError::Corrupt {
                    path: origin.into(),
                    detail: format!("rule {} has an empty text", i + 1),
                });
            }
            Ok(RuleDraft {
                text: r.text.trim().to_string(),
                when: r
                    .when
                    .map(|w| w.trim().to_string())
                    .filter(|w| !w.is_empty()),
                source: RuleSource::Seed {
                    file: origin.to_string(),
                },
            })
        })
        .collect()
}

/// The semantic tier: its log, entries and index.
pub struct SemanticTier {
    log: TierLog<SemanticEntry>,
    entries: Vec<SemanticEntry>,
    index: TieredIndex,
    texts: HashSet<String>,
    reindexed: usize,
}

impl SemanticTier {
    /// Opens the tier in `dir` for `dim`-dimensional keys; returns it and the number of torn
    /// records discarded.
    pub fn open(dir: &Path, dim: usize, index: &IndexConfig) -> Result<(Self, usize), MemoryError> {
        let opened = TierLog::<SemanticEntry>::open(dir, "semantic", dim)?;
        let cfg = IndexConfig {
            dim,
            ..index.clone()
        };
        let n = opened.entries.len() as u64;
        let (idx, covered) = match dumps::load(dir, "semantic", &cfg, n) {
            Some(found) => found,
            None => (TieredIndex::new(cfg).map_err(MemoryError::Index)?, 0),
        };
        for (e, v) in opened
            .entries
            .iter()
            .zip(opened.vectors.chunks_exact(dim))
            .skip(covered as usize)
        {
            match idx.insert(e.id, v) {
                Ok(()) | Err(crate::memory::index::IndexError::Degenerate { .. }) => {}
                Err(err) => return Err(MemoryError::Index(err)),
            }
        }
        let texts = opened.entries.iter().map(|e| e.text.clone()).collect();
        Ok((
            SemanticTier {
                log: opened.log,
                entries: opened.entries,
                index: idx,
                texts,
                reindexed: (n - covered) as usize,
            },
            opened.discarded,
        ))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn entries(&self) -> &[SemanticEntry] {
        &self.entries
    }

    /// Entries indexed from their vectors on open (not covered by an index dump).
    /// Blocks until the index has built every graph pending.
    pub fn wait_indexed(&self) {
        self.index.wait_idle();
    }

    pub fn reindexed(&self) -> usize {
        self.reindexed
    }

    /// Dumps the index into `dir` (see [`dumps`]).
    pub fn checkpoint(&self, dir: &Path) -> Result<(), MemoryError> {
        dumps::save(dir, "semantic", &self.index, self.entries.len() as u64)
    }

    /// Whether a rule with this text is held.
    pub fn contains(&self, text: &str) -> bool {
        self.texts.contains(text)
    }

    /// Adds rules with their keys (one fsync); rules whose text is already held are skipped.
    /// Returns the ids added.
    pub fn add(&mut self, rules: Vec<(RuleDraft, Vec<f32>)>) -> Result<Vec<u64>, MemoryError> {
        let mut fresh: Vec<(SemanticEntry, Vec<f32>)> = Vec::new();
        for (draft, key) in rules {
            if self.texts.contains(&draft.text) || fresh.iter().any(|(e, _)| e.text == draft.text) {
                continue;
            }
            let id = self.log.next_id() + fresh.len() as u64;
            fresh.push((
                SemanticEntry {
                    id,
                    text: draft.text,
                    when: draft.when,
                    source: draft.source,
                },
                key,
            ));
        }
        let batch: Vec<(&SemanticEntry, &[f32])> =
            fresh.iter().map(|(e, v)| (e, v.as_slice())).collect();
        self.log.append(&batch)?;
        let mut ids = Vec::with_capacity(fresh.len());
        for (e, v) in fresh {
            // Zero keys (an empty text under the hashed encoder) are kept but never retrieved.
            match self.index.insert(e.id, &v) {
                Ok(()) | Err(crate::memory::index::IndexError::Degenerate { .. }) => {}
                Err(err) => return Err(MemoryError::Index(err)),
            }
            ids.push(e.id);
            self.texts.insert(e.text.clone());
            self.entries.push(e);
        }
        Ok(ids)
    }

    /// The top `k` rules by cosine similarity with `query` (φ(Q)).
    pub fn top_k(&self, query: &[f32], k: usize) -> Result<Vec<Retrieved>, MemoryError> {
        if k == 0 || self.entries.is_empty() || query.iter().all(|x| *x == 0.0) {
            return Ok(Vec::new());
        }
        let hits = self.index.search(query, k).map_err(MemoryError::Index)?;
        Ok(hits
            .into_iter()
            .filter_map(|h| {
                self.entries.get(h.id as usize).map(|e| Retrieved {
                    id: e.id,
                    score: h.score,
                    text: e.text.clone(),
                    success: None,
                })
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_rules_parse() {
        let rules = parse_rules("simworld-rules.toml", SIMWORLD_RULES).unwrap();
        assert!(rules.len() >= 20, "{}", rules.len());
        assert!(rules.iter().all(|r| r.when.is_some()));
    }

    #[test]
    fn a_bad_rules_file_names_the_problem() {
        let err = parse_rules("r.toml", "[[rule]]\nwhen = \"x\"\n")
            .err()
            .unwrap();
        assert!(err.to_string().contains("r.toml"), "{err}");
        let err = parse_rules("r.toml", "[[rule]]\ntext = \"  \"\n")
            .err()
            .unwrap();
        assert!(err.to_string().contains("rule 1"), "{err}");
        let err = parse_rules("r.toml", "[[rule]]\ntext = \"a\"\ncolour = 1\n")
            .err()
            .unwrap();
        assert!(err.to_string().contains("colour"), "{err}");
    }
}
