//! Automatic prefix caching (vLLM's automatic prefix caching, SGLang's RadixAttention): the
//! keys and values of prompt blocks that several requests share — the SE-GA system text and
//! template, a GRPO group's context, an episode's previous step up to where it changed — are
//! computed once and reused by every later request on the same model thread.
//!
//! A prompt is cut into blocks of [`PREFIX_BLOCK`] tokens; block `i`'s key chains the key of
//! block `i - 1` with the block's token ids and, at the first token of each image, a hash of
//! that image's grid and pixels ([`image_salt`]). Image tokens share one placeholder id, so
//! without the salt two screenshots would look alike; with it a key fixes everything the
//! block's keys and values depend on: the tokens before and in the block, the pixels of every
//! image among them, and therefore the rotary positions too (M-RoPE positions are a function
//! of the ids and the image grids). Entries keep their parent's key, ids and salts and are
//! compared on lookup, so a hash collision is a miss, never a wrong prefix.
//!
//! Entries are evicted least recently used under a capacity in tokens (the server gives it
//! what the KV budget leaves after the running sequences' reservations). A lookup or insert
//! stamps the whole chain it walks with one tick, so a parent is never older than its
//! children; evicting the oldest, deepest entry first removes leaves before their parents and
//! every cached block stays reachable. The cache is tied to one weights version: a new
//! version ([`PrefixCache::set_version`]) empties it, so a stale prefix is never served after
//! a weight change.

use std::cmp::Reverse;
use std::collections::{BTreeSet, HashMap};
use std::hash::{DefaultHasher, Hash, Hasher};

/// Tokens per cached block.
pub const PREFIX_BLOCK: usize = 32;

/// A salt at token `index`: mixed into the key of the block holding that token.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Salt {
    pub index: usize,
    pub value: u64,
}

/// The hash of one image as the model sees it: its grid and the bits of its pixels.
pub fn image_salt(grid: &[usize], pixels: &[f32]) -> u64 {
    let mut h = DefaultHasher::new();
    grid.hash(&mut h);
    for p in pixels {
        p.to_bits().hash(&mut h);
    }
    h.finish()
}

/// One block of a prompt: its chained key and what the key was made of.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlockKey {
    pub hash: u64,
    parent: Option<u64>,
    ids: Vec<u32>,
    salts: Vec<Salt>,
}

/// The keys of the full blocks of `ids`; `salts` sorted by index (an image's salt at its first
/// token).
pub fn block_keys(ids: &[u32], salts: &[Salt], block: usize) -> Vec<BlockKey> {
    let block = block.max(1);
    let mut keys: Vec<BlockKey> = Vec::with_capacity(ids.len() / block);
    for (b, chunk) in ids.chunks_exact(block).enumerate() {
        let range = b * block..(b + 1) * block;
        let salts: Vec<Salt> = salts
            .iter()
            .filter(|s| range.contains(&s.index))
            .copied()
            .collect();
        let parent = keys.last().map(|k| k.hash);
        let mut h = DefaultHasher::new();
        (parent, chunk, &salts).hash(&mut h);
        keys.push(BlockKey {
            hash: h.finish(),
            parent,
            ids: chunk.to_vec(),
            salts,
        });
    }
    keys
}

struct Entry<V> {
    key: BlockKey,
    value: V,
    tick: u64,
    depth: usize,
}

/// Counters of the cache's work since it was made (the server turns them into metrics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PrefixStats {
    pub lookups: u64,
    /// Lookups that reused at least one block.
    pub hits: u64,
    pub reused_tokens: u64,
    pub evicted_blocks: u64,
}

/// Cached blocks, `V` each (a block's keys and values per layer, in the model).
pub struct PrefixCache<V> {
    block: usize,
    capacity_tokens: usize,
    version: u64,
    entries: HashMap<u64, Entry<V>>,
    /// (tick, deeper first, hash): the eviction order.
    lru: BTreeSet<(u64, Reverse<usize>, u64)>,
    tick: u64,
    stats: PrefixStats,
}

impl<V: Clone> PrefixCache<V> {
    /// An empty cache of `block`-token blocks holding at most `capacity_tokens` tokens.
    pub fn new(block: usize, capacity_tokens: usize) -> PrefixCache<V> {
        PrefixCache {
            block: block.max(1),
            capacity_tokens,
            version: 0,
            entries: HashMap::new(),
            lru: BTreeSet::new(),
            tick: 0,
            stats: PrefixStats::default(),
        }
    }

    pub fn block(&self) -> usize {
        self.block
    }

    /// Tokens cached now.
    pub fn cached_tokens(&self) -> usize {
        self.entries.len() * self.block
    }

    pub fn stats(&self) -> PrefixStats {
        self.stats
    }

    /// Serves `version`'s weights from now on: a different version empties the cache.
    pub fn set_version(&mut self, version: u64) {
        if version != self.version {
            self.clear();
            self.version = version;
        }
    }

    /// Drops every entry (the weights changed).
    pub fn clear(&mut self) {
        self.entries.clear();
        self.lru.clear();
    }

    /// Caps the cache at `tokens`, evicting the least recently used blocks beyond it.
    pub fn set_capacity(&mut self, tokens: usize) {
        self.capacity_tokens = tokens;
        self.evict_to(tokens);
    }

    /// The longest cached chain of `keys`, at most `max_blocks` blocks, in order; the chain's
    /// entries become the most recently used.
    pub fn lookup(&mut self, keys: &[BlockKey], max_blocks: usize) -> Vec<V> {
        self.stats.lookups += 1;
        let mut found = Vec::new();
        for key in keys.iter().take(max_blocks) {
            match self.entries.get(&key.hash) {
                Some(e) if e.key == *key => found.push(e.value.clone()),
                _ => break,
            }
        }
        self.touch(&keys[..found.len()]);
        if !found.is_empty() {
            self.stats.hits += 1;
            self.stats.reused_tokens += (found.len() * self.block) as u64;
        }
        found
    }

    /// Caches blocks `first..first + values.len()` of `keys` (those not cached yet), whose
    /// parents must be cached or among them; then evicts down to the capacity.
    pub fn insert(&mut self, keys: &[BlockKey], first: usize, values: Vec<V>) {
        if first > 0 && !keys.get(first - 1).is_some_and(|k| self.holds(k)) {
            return; // the parent was evicted meanwhile: the chain could not be reached
        }
        let tick = self.next_tick();
        self.stamp(&keys[..first.min(keys.len())], tick);
        for (depth, value) in (first..keys.len()).zip(values) {
            let key = &keys[depth];
            if self.holds(key) {
                self.stamp(std::slice::from_ref(key), tick);
                continue;
            }
            if self.entries.contains_key(&key.hash) {
                break; // another block with this hash: the rest of the chain stays uncached
            }
            self.lru.insert((tick, Reverse(depth), key.hash));
            let entry = Entry {
                key: key.clone(),
                value,
                tick,
                depth,
            };
            self.entries.insert(key.hash, entry);
        }
        self.evict_to(self.capacity_tokens);
    }

    fn holds(&self, key: &BlockKey) -> bool {
        self.entries.get(&key.hash).is_some_and(|e| e.key == *key)
    }

    fn next_tick(&mut self) -> u64 {
        self.tick += 1;
        self.tick
    }

    /// Stamps the cached entries of `path` (a chain from block 0) with one new tick.
    fn touch(&mut self, path: &[BlockKey]) {
        let tick = self.next_tick();
        self.stamp(path, tick);
    }

    fn stamp(&mut self, path: &[BlockKey], tick: u64) {
        for key in path {
            if let Some(e) = self.entries.get_mut(&key.hash) {
                self.lru.remove(&(e.tick, Reverse(e.depth), key.hash));
                e.tick = tick;
                self.lru.insert((tick, Reverse(e.depth), key.hash));
            }
        }
    }

    fn evict_to(&mut self, tokens: usize) {
        while self.cached_tokens() > tokens {
            let Some((_, _, hash)) = self.lru.pop_first() else {
                break;
            };
            self.entries.remove(&hash);
            self.stats.evicted_blocks += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const B: usize = 4;

    fn keys(ids: &[u32]) -> Vec<BlockKey> {
        block_keys(ids, &[], B)
    }

    /// Caches every full block of `ids`, each block's value its index.
    fn fill(cache: &mut PrefixCache<usize>, ids: &[u32]) {
        let k = keys(ids);
        let have = cache.lookup(&k, usize::MAX).len();
        cache.insert(&k, have, (have..k.len()).collect());
    }

    #[test]
    fn a_shared_prefix_is_found_up_to_where_the_prompts_differ() {
        let mut cache = PrefixCache::new(B, 1000);
        let a: Vec<u32> = (0..14).collect();
        fill(&mut cache, &a);
        assert_eq!(cache.cached_tokens(), 12);
        let mut b = a.clone();
        b[9] = 99; // in block 2
        assert_eq!(cache.lookup(&keys(&b), usize::MAX), vec![0, 1]);
        // The limit of the caller (at least one token left to compute) is kept.
        assert_eq!(cache.lookup(&keys(&a), 1), vec![0]);
        // A change in the first block hides every later one: keys chain.
        let mut c = a.clone();
        c[0] = 7;
        assert!(cache.lookup(&keys(&c), usize::MAX).is_empty());
        let s = cache.stats();
        assert_eq!((s.lookups, s.hits, s.reused_tokens), (4, 2, 12));
    }

    #[test]
    fn image_salts_tell_screenshots_with_the_same_placeholders_apart() {
        let ids = [1, 2, 3, 4, 9, 9, 9, 9, 9, 9, 3, 4];
        let shot = |v: f32| {
            vec![Salt {
                index: 4,
                value: image_salt(&[1, 2, 2], &[v; 8]),
            }]
        };
        let (a, b) = (
            block_keys(&ids, &shot(0.5), B),
            block_keys(&ids, &shot(0.25), B),
        );
        assert_eq!(a[0], b[0]); // the block before the image is shared
        assert_ne!(a[1].hash, b[1].hash);
        let mut cache = PrefixCache::new(B, 1000);
        assert_eq!(a[2].ids, b[2].ids);
        assert_ne!(a[2].hash, b[2].hash, "the salt chains into later blocks");
        cache.insert(&a, 0, vec![0, 1, 2]);
        assert_eq!(cache.lookup(&b, usize::MAX), vec![0]);
        assert_eq!(cache.lookup(&a, usize::MAX), vec![0, 1, 2]);
        // The grid is part of the image's hash too.
        assert_ne!(
            image_salt(&[1, 2, 4], &[0.5; 8]),
            image_salt(&[1, 4, 2], &[0.5; 8])
        );
    }

    #[test]
    fn eviction_takes_the_least_recently_used_leaves_first() {
        let mut cache = PrefixCache::new(B, 16);
        let a: Vec<u32> = (0..12).collect(); // 3 blocks
        let b: Vec<u32> = (100..108).collect(); // 2 blocks, another chain
        fill(&mut cache, &a);
        fill(&mut cache, &b); // 20 tokens > 16: a's leaf (the oldest, deepest) goes
        assert_eq!(cache.cached_tokens(), 16);
        assert_eq!(cache.stats().evicted_blocks, 1);
        assert_eq!(cache.lookup(&keys(&a), usize::MAX), vec![0, 1]);
        // a was just used: b's blocks are now the oldest, its leaf first.
        cache.set_capacity(12);
        assert_eq!(cache.lookup(&keys(&b), usize::MAX), vec![0]);
        assert_eq!(cache.lookup(&keys(&a), usize::MAX), vec![0, 1]);
        cache.set_capacity(0);
        assert_eq!(cache.cached_tokens(), 0);
        assert!(cache.lookup(&keys(&a), usize::MAX).is_empty());
    }

    #[test]
    fn a_block_whose_parent_was_evicted_is_not_inserted() {
        let mut cache = PrefixCache::new(B, 100);
        let a: Vec<u32> = (0..12).collect();
        let k = keys(&a);
        cache.insert(&k, 1, vec![1, 2]);
        assert_eq!(cache.cached_tokens(), 0);
    }

    #[test]
    fn a_new_weights_version_empties_the_cache() {
        let mut cache = PrefixCache::new(B, 100);
        let a: Vec<u32> = (0..8).collect();
        fill(&mut cache, &a);
        cache.set_version(0);
        assert_eq!(cache.lookup(&keys(&a), usize::MAX).len(), 2);
        cache.set_version(1);
        assert!(cache.lookup(&keys(&a), usize::MAX).is_empty());
    }

    proptest::proptest! {
        /// Whatever the sequence of prompts and capacities: the cache stays within its
        /// capacity, and every cached block is reachable from block 0 (no orphans).
        #[test]
        fn within_capacity_and_no_orphans(
            prompts in proptest::collection::vec(proptest::collection::vec(0u32..3, 0..20), 1..30),
            caps in proptest::collection::vec(0usize..40, 1..30),
        ) {
            let mut cache = PrefixCache::new(B, 24);
            for (p, cap) in prompts.iter().zip(caps.iter().cycle()) {
                cache.set_capacity(*cap);
                fill(&mut cache, p);
                proptest::prop_assert!(cache.cached_tokens() <= *cap);
                for e in cache.entries.values() {
                    if let Some(parent) = e.key.parent {
                        proptest::prop_assert!(cache.entries.contains_key(&parent));
                    }
                }
            }
        }
    }
}
