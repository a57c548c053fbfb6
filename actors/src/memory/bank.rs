//! The long-term memory as one synchronous object: the semantic and experiential tiers, the
//! encoders φ and ψ, and the memory directory they persist in. The Memory actor owns one; the
//! `segactl memory` commands open one directly.
//!
//! Directory layout: `memory.json` (encoder names and dimensions, λ₀ of the stored layout),
//! `semantic.{jsonl,vec}`, `experiential.{jsonl,vec}` (see [`crate::memory::store`]). The
//! indexes are rebuilt from the vectors on open: inserts land in the hot segment and the index's
//! background thread builds the graphs, so opening never waits for HNSW construction.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbaImage;
use serde::{Deserialize, Serialize};

use crate::memory::encoders::{ImageEncoder, MemoryError, TextEncoder};
use crate::memory::experiential::{ExperienceDraft, ExperientialTier, Strategy};
use crate::memory::index::{HybridLayout, IndexConfig};
use crate::memory::semantic::{parse_rules, RuleDraft, SemanticTier, SIMWORLD_RULES};
use crate::memory::{MemoryContext, Retrieved};

const MANIFEST: &str = "memory.json";
const MANIFEST_VERSION: u32 = 1;
/// Query embeddings of instructions kept (an episode asks with the same instruction each step).
const QUERY_CACHE: std::num::NonZeroUsize = std::num::NonZeroUsize::new(4096).expect("nonzero");

/// How the memory retrieves; defaults are the released SE-GA code's (H 10, K 3, λ 0.7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryConfig {
    /// The memory directory.
    pub dir: PathBuf,
    /// H: transitions in the episodic window.
    pub horizon: usize,
    /// K for C^sem.
    pub semantic_k: usize,
    /// K for C^exp.
    pub experiential_k: usize,
    /// λ of S^exp.
    pub lambda: f32,
    pub strategy: Strategy,
    /// Seed rules (TOML); `None` seeds the shipped SimWorld rules. Seeding happens once, into
    /// an empty semantic tier.
    pub rules: Option<PathBuf>,
    /// Add a navigation rule distilled from each successful episode.
    pub learn_rules: bool,
    /// Store failed episodes too (the top-k and mixed strategies use them).
    pub keep_failures: bool,
    pub index: IndexConfig,
    /// Injected faults (`--chaos memory=RATE`): the Memory thread panics with this probability
    /// per remembered episode. Not part of a memory's description, so never stored.
    #[serde(skip)]
    pub chaos_rate: f64,
    #[serde(skip)]
    pub chaos_seed: u64,
}

impl Default for MemoryConfig {
    fn default() -> MemoryConfig {
        MemoryConfig {
            dir: PathBuf::from("memory"),
            horizon: super::episodic::DEFAULT_HORIZON,
            semantic_k: 3,
            experiential_k: 3,
            lambda: 0.7,
            strategy: Strategy::TopK,
            rules: None,
            learn_rules: true,
            keep_failures: true,
            index: IndexConfig::default(),
            chaos_rate: 0.0,
            chaos_seed: 0,
        }
    }
}

impl MemoryConfig {
    pub fn validate(&self) -> Result<(), MemoryError> {
        let bad = |m: String| Err(MemoryError::Invalid(m));
        if !(0.0..=1.0).contains(&self.lambda) {
            return bad(format!("lambda must be in [0, 1], got {}", self.lambda));
        }
        if let Strategy::Mixed { success_share } = self.strategy {
            if !(0.0..=1.0).contains(&success_share) {
                return bad(format!(
                    "mixed strategy share must be in [0, 1], got {success_share}"
                ));
            }
        }
        self.index.validate().map_err(MemoryError::Index)
    }
}

/// `memory.json`: which encoders wrote the vectors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub version: u32,
    pub text_encoder: String,
    pub text_dim: usize,
    pub image_encoder: String,
    pub image_dim: usize,
    /// λ₀ the experiential vectors are laid out with in the index.
    pub layout_lambda: f32,
}

/// Reads a memory directory's manifest.
pub fn read_manifest(dir: &Path) -> Result<Manifest, MemoryError> {
    crate::memory::encoders::read_json("reading the memory manifest", &dir.join(MANIFEST))
}

/// Counts for `segactl memory stats` and the gauges.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MemoryStats {
    pub dir: PathBuf,
    pub text_encoder: String,
    pub image_encoder: String,
    pub semantic: usize,
    pub semantic_seeded: usize,
    pub semantic_learned: usize,
    pub experiential: usize,
    pub successes: usize,
    pub failures: usize,
    /// Torn records dropped from the logs when this memory was opened.
    pub discarded_on_open: usize,
}

/// The semantic and experiential memories with their encoders.
pub struct MemoryBank {
    cfg: MemoryConfig,
    text: Arc<dyn TextEncoder>,
    image: Arc<dyn ImageEncoder>,
    semantic: SemanticTier,
    experiential: ExperientialTier,
    query_cache: lru::LruCache<String, Arc<[f32]>>,
    discarded: usize,
    since_checkpoint: usize,
    /// Held for the bank's lifetime: one writer per directory.
    _lock: std::fs::File,
}

/// Hands the pages the allocator holds free back to the system. A memory reopened after its
/// Memory actor died loads every entry again while the old bank's freed pages stay resident
/// in the dead thread's malloc arena: the 10,000-episode soak's RSS stepped up by the
/// memory's whole size at each Memory restart. The lock is held here, so the predecessor's
/// bank (whose last field is its lock) is already gone. (The process's heap trimmer,
/// [`crate::heap::Trimmer`], does this every few seconds too; here it happens at once.)
fn release_freed_memory() {
    crate::heap::trim();
}

/// How long `open` waits for a previous owner (a Memory actor being replaced) to let go.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(15);

fn lock_dir(dir: &Path) -> Result<std::fs::File, MemoryError> {
    use crate::dirlock::DirLockError;
    crate::dirlock::lock_dir(dir, LOCK_WAIT).map_err(|e| match e {
        DirLockError::Held { dir } => MemoryError::Invalid(format!(
            "{} is in use by another segactl process (its LOCK is held)",
            dir.display()
        )),
        DirLockError::Io { path, source } => MemoryError::Io {
            op: "locking the memory directory",
            path,
            source,
        },
    })
}

impl MemoryBank {
    /// Opens (or creates) the memory in `cfg.dir`. A directory written with other encoders is
    /// refused: their vectors are not comparable.
    pub fn open(
        cfg: MemoryConfig,
        text: Arc<dyn TextEncoder>,
        image: Arc<dyn ImageEncoder>,
    ) -> Result<MemoryBank, MemoryError> {
        cfg.validate()?;
        let dir = cfg.dir.clone();
        std::fs::create_dir_all(&dir).map_err(|source| MemoryError::Io {
            op: "creating the memory directory",
            path: dir.clone(),
            source,
        })?;
        let lock = lock_dir(&dir)?;
        release_freed_memory();
        let manifest = Self::manifest(&cfg, text.as_ref(), image.as_ref())?;
        let layout = HybridLayout::new(text.dim(), image.dim(), manifest.layout_lambda)
            .map_err(MemoryError::Index)?;
        let (semantic, d1) = SemanticTier::open(&dir, text.dim(), &cfg.index)?;
        let (experiential, d2) = ExperientialTier::open(&dir, layout, &cfg.index)?;
        let (semantic_reindexed, experiential_reindexed) =
            (semantic.reindexed(), experiential.reindexed());
        let mut bank = MemoryBank {
            cfg,
            text,
            image,
            semantic,
            experiential,
            query_cache: lru::LruCache::new(QUERY_CACHE),
            discarded: d1 + d2,
            since_checkpoint: semantic_reindexed + experiential_reindexed,
            _lock: lock,
        };
        if bank.semantic.is_empty() {
            let rules = match &bank.cfg.rules {
                None => parse_rules("simworld-rules.toml", SIMWORLD_RULES)?,
                Some(path) => {
                    let text = crate::memory::encoders::read_text("reading seed rules", path)?;
                    parse_rules(&path.display().to_string(), &text)?
                }
            };
            bank.learn(rules)?;
        }
        Ok(bank)
    }

    fn manifest(
        cfg: &MemoryConfig,
        text: &dyn TextEncoder,
        image: &dyn ImageEncoder,
    ) -> Result<Manifest, MemoryError> {
        let path = cfg.dir.join(MANIFEST);
        let ours = Manifest {
            version: MANIFEST_VERSION,
            text_encoder: text.name().to_string(),
            text_dim: text.dim(),
            image_encoder: image.name().to_string(),
            image_dim: image.dim(),
            // λ₀ must lie strictly inside (0, 1) for the layout.
            layout_lambda: cfg.lambda.clamp(0.05, 0.95),
        };
        if !path.exists() {
            let json = serde_json::to_vec_pretty(&ours).expect("a manifest serialises");
            let tmp = path.with_extension("json.tmp");
            std::fs::write(&tmp, json)
                .and_then(|_| std::fs::rename(&tmp, &path))
                .map_err(|source| MemoryError::Io {
                    op: "writing the memory manifest",
                    path: path.clone(),
                    source,
                })?;
            return Ok(ours);
        }
        let stored: Manifest =
            crate::memory::encoders::read_json("reading the memory manifest", &path)?;
        if stored.version != MANIFEST_VERSION {
            return Err(MemoryError::Corrupt {
                path,
                detail: format!(
                    "manifest version {} (this segactl reads {MANIFEST_VERSION})",
                    stored.version
                ),
            });
        }
        if (stored.text_encoder.as_str(), stored.text_dim)
            != (ours.text_encoder.as_str(), ours.text_dim)
            || (stored.image_encoder.as_str(), stored.image_dim)
                != (ours.image_encoder.as_str(), ours.image_dim)
        {
            return Err(MemoryError::Invalid(format!(
                "{} was built with text encoder {} ({}-d) and image encoder {} ({}-d), but this run uses {} ({}-d) and {} ({}-d); vectors of different encoders cannot be compared — use the same encoders, or `segactl memory export` and re-import the rules",
                cfg.dir.display(),
                stored.text_encoder, stored.text_dim, stored.image_encoder, stored.image_dim,
                ours.text_encoder, ours.text_dim, ours.image_encoder, ours.image_dim,
            )));
        }
        Ok(stored)
    }

    pub fn config(&self) -> &MemoryConfig {
        &self.cfg
    }

    pub fn semantic(&self) -> &SemanticTier {
        &self.semantic
    }

    pub fn experiential(&self) -> &ExperientialTier {
        &self.experiential
    }

    pub fn text_encoder(&self) -> &dyn TextEncoder {
        self.text.as_ref()
    }

    pub fn image_encoder(&self) -> &dyn ImageEncoder {
        self.image.as_ref()
    }

    /// φ(Q) for instructions, cached (each step of an episode asks with the same one). The
    /// cache keeps the most recently used instructions; the batch's own answers never depend
    /// on what it evicts.
    pub fn embed_queries(&mut self, instructions: &[&str]) -> Result<Vec<Arc<[f32]>>, MemoryError> {
        let mut missing: Vec<&str> = instructions
            .iter()
            .copied()
            .filter(|q| !self.query_cache.contains(*q))
            .collect();
        missing.sort_unstable();
        missing.dedup();
        let fresh: HashMap<&str, Arc<[f32]>> = if missing.is_empty() {
            HashMap::new()
        } else {
            let vecs = self.text.encode_batch(&missing)?;
            missing
                .into_iter()
                .zip(vecs.into_iter().map(Arc::from))
                .collect()
        };
        let mut out = Vec::with_capacity(instructions.len());
        for q in instructions {
            let v = match fresh.get(q) {
                Some(v) => v.clone(),
                // Present when checked above; nothing was inserted (so nothing evicted) since.
                None => self.query_cache.get(*q).expect("checked above").clone(),
            };
            out.push(v);
        }
        for (q, v) in fresh {
            self.query_cache.put(q.to_string(), v);
        }
        Ok(out)
    }

    /// Instructions whose φ is cached.
    pub fn cached_queries(&self) -> usize {
        self.query_cache.len()
    }

    /// ψ of screenshots, batched.
    pub fn embed_screens(&self, images: &[&RgbaImage]) -> Result<Vec<Vec<f32>>, MemoryError> {
        self.image.encode_batch(images)
    }

    /// C^sem and C^exp for embedded queries φ(Q), ψ(o_t).
    pub fn retrieve_embedded(
        &self,
        q_text: &[f32],
        q_image: &[f32],
    ) -> Result<MemoryContext, MemoryError> {
        let semantic = self.semantic.top_k(q_text, self.cfg.semantic_k)?;
        let experiential = self.experiential.top_k(
            q_text,
            q_image,
            self.cfg.lambda,
            self.cfg.experiential_k,
            self.cfg.strategy,
        )?;
        Ok(MemoryContext {
            semantic,
            experiential,
        })
    }

    /// C^sem and C^exp for an instruction and the current screenshot; also returns ψ(o_t).
    pub fn retrieve(
        &mut self,
        instruction: &str,
        screenshot: &RgbaImage,
    ) -> Result<(MemoryContext, Vec<f32>), MemoryError> {
        let q = self.embed_queries(&[instruction])?.remove(0);
        let v = self.embed_screens(&[screenshot])?.remove(0);
        Ok((self.retrieve_embedded(&q, &v)?, v))
    }

    /// Adds experiences (k^intent = φ(instruction) computed here). Failures are dropped unless
    /// `keep_failures`.
    pub fn remember(&mut self, drafts: Vec<ExperienceDraft>) -> Result<Vec<u64>, MemoryError> {
        let drafts: Vec<ExperienceDraft> = drafts
            .into_iter()
            .filter(|d| d.success || self.cfg.keep_failures)
            .collect();
        if drafts.is_empty() {
            return Ok(Vec::new());
        }
        let texts: Vec<&str> = drafts.iter().map(|d| d.instruction.as_str()).collect();
        let keys: Vec<Vec<f32>> = self
            .embed_queries(&texts)?
            .into_iter()
            .map(|k| k.to_vec())
            .collect();
        let ids = self
            .experiential
            .add(drafts.into_iter().zip(keys).collect())?;
        self.since_checkpoint += ids.len();
        Ok(ids)
    }

    /// Adds rules (k^sem = φ(when or text)); texts already held are skipped.
    pub fn learn(&mut self, rules: Vec<RuleDraft>) -> Result<Vec<u64>, MemoryError> {
        let rules: Vec<RuleDraft> = rules
            .into_iter()
            .filter(|r| !self.semantic.contains(&r.text))
            .collect();
        if rules.is_empty() {
            return Ok(Vec::new());
        }
        let texts: Vec<String> = rules.iter().map(|r| r.key_text().to_string()).collect();
        let texts: Vec<&str> = texts.iter().map(String::as_str).collect();
        // Learned rules are keyed by their episode's instruction: already in the query cache.
        let keys: Vec<Vec<f32>> = self
            .embed_queries(&texts)?
            .into_iter()
            .map(|k| k.to_vec())
            .collect();
        let ids = self.semantic.add(rules.into_iter().zip(keys).collect())?;
        self.since_checkpoint += ids.len();
        Ok(ids)
    }

    /// Dumps the indexes (so the next open loads graphs instead of rebuilding them). Entries
    /// are durable without it; this only saves rebuild time.
    pub fn checkpoint(&mut self) -> Result<(), MemoryError> {
        let t0 = std::time::Instant::now();
        self.semantic.checkpoint(&self.cfg.dir)?;
        self.experiential.checkpoint(&self.cfg.dir)?;
        self.since_checkpoint = 0;
        tracing::debug!(
            "memory {}: indexes dumped in {:.0} ms",
            self.cfg.dir.display(),
            t0.elapsed().as_secs_f64() * 1e3
        );
        Ok(())
    }

    /// Blocks until every index has built the graphs pending (opening a memory returns before).
    pub fn wait_indexed(&self) {
        self.semantic.wait_indexed();
        self.experiential.wait_indexed();
    }

    /// Entries added since the last checkpoint.
    pub fn since_checkpoint(&self) -> usize {
        self.since_checkpoint
    }

    pub fn stats(&self) -> MemoryStats {
        use crate::memory::semantic::RuleSource;
        let entries = self.semantic.entries();
        let successes = self.experiential.successes();
        MemoryStats {
            dir: self.cfg.dir.clone(),
            text_encoder: self.text.name().to_string(),
            image_encoder: self.image.name().to_string(),
            semantic: entries.len(),
            semantic_seeded: entries
                .iter()
                .filter(|e| matches!(e.source, RuleSource::Seed { .. }))
                .count(),
            semantic_learned: entries
                .iter()
                .filter(|e| matches!(e.source, RuleSource::Learned { .. }))
                .count(),
            experiential: self.experiential.len(),
            successes,
            failures: self.experiential.len() - successes,
            discarded_on_open: self.discarded,
        }
    }
}

/// Whether `dir` holds a memory (its manifest).
pub fn is_memory_dir(dir: &Path) -> bool {
    dir.join(MANIFEST).is_file()
}

/// Retrieved entries' ids, for recording which memories a step saw.
pub fn ids(items: &[Retrieved]) -> Vec<u64> {
    items.iter().map(|r| r.id).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::encoders::{HashedNgramEncoder, ScreenDescriptorEncoder};
    use std::collections::HashSet;

    fn bank(name: &str) -> MemoryBank {
        let dir = std::env::temp_dir().join(format!("sega-bank-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = MemoryConfig {
            dir,
            ..MemoryConfig::default()
        };
        let text = Arc::new(HashedNgramEncoder::new(64));
        MemoryBank::open(cfg, text, Arc::new(ScreenDescriptorEncoder::new())).expect("opens")
    }

    #[test]
    fn a_full_query_cache_answers_a_batch_mixing_cached_and_new_instructions() {
        let mut bank = bank("query-cache");
        let full = QUERY_CACHE.get();
        let held: Vec<String> = (0..full).map(|i| format!("open app number {i}")).collect();
        for chunk in held.chunks(512) {
            let qs: Vec<&str> = chunk.iter().map(String::as_str).collect();
            bank.embed_queries(&qs).expect("embeds");
        }
        assert_eq!(bank.cached_queries(), full);
        // One cached instruction (twice) beside new ones: the cache overflows mid-batch.
        let batch = [
            held[7].as_str(),
            "a new instruction",
            held[7].as_str(),
            "another new one",
        ];
        let got = bank.embed_queries(&batch).expect("embeds");
        let direct = HashedNgramEncoder::new(64)
            .encode_batch(&batch)
            .expect("embeds");
        for (g, d) in got.iter().zip(&direct) {
            assert_eq!(g.as_ref(), d.as_slice());
        }
        assert_eq!(bank.cached_queries(), full, "bounded");
        // Two of the least recently used batch went; the instruction just asked for stayed.
        assert!(bank.query_cache.contains(held[7].as_str()));
        let first = held[..512]
            .iter()
            .filter(|q| bank.query_cache.contains(q.as_str()));
        assert_eq!(first.count(), 510);
        assert!(held[512..]
            .iter()
            .all(|q| bank.query_cache.contains(q.as_str())));
        let _ = std::fs::remove_dir_all(&bank.cfg.dir);
    }

    #[test]
    fn experiences_retrieved_are_distinct_texts() {
        let mut bank = bank("distinct");
        let screen = RgbaImage::from_pixel(36, 80, image::Rgba([200, 200, 200, 255]));
        let key = bank.embed_screens(&[&screen]).expect("embeds").remove(0);
        let draft = |i: usize, summary: &str| ExperienceDraft {
            episode_id: format!("e{i}"),
            template: "settings.wifi".into(),
            instruction: "Turn on Wi-Fi".into(),
            success: false,
            score: 0.0,
            summary: summary.into(),
            trajectory: Vec::new(),
            policy: "model".into(),
            task_key: key.clone(),
            written_by: Default::default(),
        };
        // Five episodes that went the same way, then two that did not.
        let mut drafts: Vec<ExperienceDraft> = (0..5)
            .map(|i| draft(i, "wait, wait, wait: failed"))
            .collect();
        drafts.push(draft(5, "opened Settings, then waited: failed"));
        drafts.push(draft(6, "tapped Bluetooth instead of Wi-Fi: failed"));
        bank.remember(drafts).expect("remembers");
        let (got, _) = bank.retrieve("Turn on Wi-Fi", &screen).expect("retrieves");
        let texts = crate::memory::texts(&got.experiential);
        assert_eq!(texts.len(), 3, "{texts:?}");
        let distinct: HashSet<&String> = texts.iter().collect();
        assert_eq!(distinct.len(), 3, "{texts:?}");
        let _ = std::fs::remove_dir_all(&bank.cfg.dir);
    }
}
