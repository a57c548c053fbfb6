//! Dumping and loading an index: checksummed vector files, hnsw_rs graph dumps, a manifest.

use std::fs;
use std::io::{self, BufWriter, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hnsw_rs::prelude::{AnnT, DistL2, HnswIo};
use serde::{Deserialize, Serialize};
use tracing::warn;

use super::builder::lock;
use super::segment::Graph;
use super::segment::{Rows, Segment, SegmentData};
use super::{IndexConfig, IndexError, TieredIndex};

const VECTOR_MAGIC: &[u8; 8] = b"SEGAVEC1";
const VECTOR_VERSION: u32 = 1;
const VECTOR_HEADER_LEN: usize = 8 + 4 + 4 + 8;
const MANIFEST: &str = "index.json";
const MANIFEST_VERSION: u32 = 1;

impl TieredIndex {
    /// Writes the index to `dir`: `index.json`, one `segment-<n>.vec` per sealed segment (and
    /// `hot.vec`), and `segment-<n>.hnsw.{graph,data}` for every graph built so far.
    pub fn dump(&self, dir: &Path) -> Result<(), IndexError> {
        let io = |op: &'static str, path: &Path| {
            let path = path.to_path_buf();
            move |source| IndexError::Io { op, path, source }
        };
        fs::create_dir_all(dir).map_err(io("creating the index directory", dir))?;
        let dim = self.shared.cfg.dim;
        // The builder waits meanwhile, so each graph written holds exactly its `in_graph` rows.
        let _paused = lock(&self.shared.graph_writes);
        let view = self.shared.view();
        let (hot, snapshot) = (&view.hot, &view.sealed);
        let mut manifest = Manifest {
            version: MANIFEST_VERSION,
            dim,
            hot: "hot.vec".into(),
            segments: Vec::new(),
        };
        write_vectors(&dir.join(&manifest.hot), dim, hot)?;
        for seg in snapshot.iter() {
            let vectors = format!("segment-{}.vec", seg.seq);
            write_vectors(&dir.join(&vectors), dim, &seg.rows)?;
            let graph = match &seg.graph {
                Some(g) if seg.in_graph > 0 => {
                    let basename =
                        g.file_dump(dir, &format!("segment-{}", seg.seq))
                            .map_err(|e| IndexError::Io {
                                op: "dumping a segment graph",
                                path: dir.join(format!("segment-{}.hnsw.graph", seg.seq)),
                                source: io::Error::other(format!("{e:#}")),
                            })?;
                    let checksum = graph_checksum(dir, &basename)?;
                    Some(GraphEntry { basename, checksum })
                }
                _ => None,
            };
            manifest.segments.push(SegmentEntry {
                seq: seg.seq,
                vectors,
                graph,
            });
        }
        let path = dir.join(MANIFEST);
        let tmp = dir.join(format!("{MANIFEST}.tmp"));
        let json = serde_json::to_vec_pretty(&manifest).map_err(|e| IndexError::Io {
            op: "encoding the index manifest",
            path: path.clone(),
            source: io::Error::other(e),
        })?;
        fs::write(&tmp, json).map_err(io("writing the index manifest", &tmp))?;
        fs::rename(&tmp, &path).map_err(io("writing the index manifest", &path))?;
        Ok(())
    }

    /// Reads an index written by [`dump`](Self::dump). A missing or corrupt vector file is an
    /// error; a missing or corrupt graph is rebuilt in the background (with a warning) and its
    /// segment is scanned exactly until then.
    pub fn load(dir: &Path, cfg: IndexConfig) -> Result<Self, IndexError> {
        cfg.validate()?;
        let path = dir.join(MANIFEST);
        let bytes = fs::read(&path).map_err(|source| IndexError::Io {
            op: "reading the index manifest",
            path: path.clone(),
            source,
        })?;
        let manifest: Manifest =
            serde_json::from_slice(&bytes).map_err(|e| IndexError::Corrupt {
                path: path.clone(),
                detail: e.to_string(),
            })?;
        if manifest.version != MANIFEST_VERSION || manifest.dim != cfg.dim {
            return Err(IndexError::Corrupt {
                path,
                detail: format!(
                    "manifest version {} dim {}, expected version {MANIFEST_VERSION} dim {}",
                    manifest.version, manifest.dim, cfg.dim
                ),
            });
        }
        let hot = read_vectors(&dir.join(&manifest.hot), cfg.dim)?;
        let mut segments = Vec::with_capacity(manifest.segments.len());
        for entry in &manifest.segments {
            let rows = Rows::new(Arc::new(read_vectors(&dir.join(&entry.vectors), cfg.dim)?));
            let graph = match &entry.graph {
                None => {
                    warn!(
                        segment = entry.seq,
                        "index load: no graph was dumped for this segment; rebuilding it in the background"
                    );
                    None
                }
                Some(g) => match load_graph(dir, g, rows.len()) {
                    Ok(graph) => Some(graph),
                    Err(reason) => {
                        warn!(
                            segment = entry.seq,
                            graph = %dir.join(format!("{}.hnsw.graph", g.basename)).display(),
                            %reason,
                            "index load: segment graph unusable; rebuilding it in the background"
                        );
                        None
                    }
                },
            };
            // A graph dumped part-filled answers for its first rows; the builder adds the rest.
            let in_graph = graph.as_ref().map_or(0, |g| g.get_nb_point());
            segments.push(Segment {
                seq: entry.seq,
                rows,
                graph: graph.map(Arc::new),
                in_graph,
            });
        }
        Self::with_segments(cfg, hot, segments)
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    version: u32,
    dim: usize,
    hot: String,
    segments: Vec<SegmentEntry>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SegmentEntry {
    seq: u64,
    vectors: String,
    graph: Option<GraphEntry>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GraphEntry {
    basename: String,
    checksum: u64,
}

/// A fast non-cryptographic checksum (FNV-style over 64-bit words) to detect corruption.
pub(super) struct Checksum {
    h: u64,
    buf: [u8; 8],
    n: usize,
}

impl Checksum {
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    pub(super) fn new() -> Self {
        Checksum {
            h: 0xcbf2_9ce4_8422_2325,
            buf: [0; 8],
            n: 0,
        }
    }

    fn word(&mut self, w: u64) {
        self.h = (self.h ^ w).wrapping_mul(Self::PRIME);
        self.h ^= self.h >> 29;
    }

    pub(super) fn update(&mut self, mut bytes: &[u8]) {
        while self.n > 0 && !bytes.is_empty() {
            self.buf[self.n] = bytes[0];
            self.n = (self.n + 1) % 8;
            bytes = &bytes[1..];
            if self.n == 0 {
                self.word(u64::from_le_bytes(self.buf));
            }
        }
        let words = bytes.chunks_exact(8);
        let rest = words.remainder();
        for w in words {
            self.word(u64::from_le_bytes(w.try_into().expect("chunks of 8")));
        }
        for b in rest {
            self.buf[self.n] = *b;
            self.n += 1;
        }
    }

    pub(super) fn finish(mut self) -> u64 {
        let n = self.n as u64;
        if self.n > 0 {
            self.buf[self.n..].fill(0);
            self.word(u64::from_le_bytes(self.buf));
        }
        self.word(n);
        self.h
    }
}

/// `MAGIC | version u32 | dim u32 | count u64 | ids u64 x count | f32 x count*dim | checksum`,
/// little-endian, written to a temporary file then renamed.
fn write_vectors(path: &Path, dim: usize, data: &Rows) -> Result<(), IndexError> {
    let err = |source| IndexError::Io {
        op: "writing index vectors",
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("vec.tmp");
    let file = fs::File::create(&tmp).map_err(err)?;
    let mut out = BufWriter::new(file);
    let mut sum = Checksum::new();
    let mut put = |bytes: &[u8]| -> io::Result<()> {
        sum.update(bytes);
        out.write_all(bytes)
    };
    put(VECTOR_MAGIC).map_err(err)?;
    put(&VECTOR_VERSION.to_le_bytes()).map_err(err)?;
    put(&(dim as u32).to_le_bytes()).map_err(err)?;
    put(&(data.len() as u64).to_le_bytes()).map_err(err)?;
    let mut buf = Vec::with_capacity(1 << 16);
    for chunk in data.blocks().iter().flat_map(|b| b.ids.chunks(8192)) {
        buf.clear();
        chunk.iter().for_each(|id| buf.extend(id.to_le_bytes()));
        put(&buf).map_err(err)?;
    }
    for chunk in data.blocks().iter().flat_map(|b| b.vecs.chunks(16384)) {
        buf.clear();
        chunk.iter().for_each(|x| buf.extend(x.to_le_bytes()));
        put(&buf).map_err(err)?;
    }
    let sum = sum.finish();
    out.write_all(&sum.to_le_bytes()).map_err(err)?;
    let file = out.into_inner().map_err(|e| err(e.into_error()))?;
    file.sync_all().map_err(err)?;
    fs::rename(&tmp, path).map_err(err)?;
    Ok(())
}

fn read_vectors(path: &Path, dim: usize) -> Result<SegmentData, IndexError> {
    let bytes = fs::read(path).map_err(|source| IndexError::Io {
        op: "reading index vectors",
        path: path.to_path_buf(),
        source,
    })?;
    let corrupt = |detail: String| IndexError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    if bytes.len() < VECTOR_HEADER_LEN + 8 || &bytes[..8] != VECTOR_MAGIC {
        return Err(corrupt("not an index vector file".into()));
    }
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
    let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().expect("8 bytes"));
    let (version, file_dim, count) = (u32_at(8), u32_at(12) as usize, u64_at(16) as usize);
    if version != VECTOR_VERSION || file_dim != dim {
        return Err(corrupt(format!(
            "version {version} dim {file_dim}, expected version {VECTOR_VERSION} dim {dim}"
        )));
    }
    let body = count
        .checked_mul(8 + 4 * dim)
        .and_then(|b| b.checked_add(VECTOR_HEADER_LEN + 8));
    if body != Some(bytes.len()) {
        return Err(corrupt(format!(
            "{} bytes for {count} vectors of dim {dim}",
            bytes.len()
        )));
    }
    let end = bytes.len() - 8;
    let mut sum = Checksum::new();
    sum.update(&bytes[..end]);
    if sum.finish() != u64_at(end) {
        return Err(corrupt("checksum mismatch".into()));
    }
    let ids_end = VECTOR_HEADER_LEN + 8 * count;
    let ids = bytes[VECTOR_HEADER_LEN..ids_end]
        .chunks_exact(8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    let vecs = bytes[ids_end..end]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect();
    Ok(SegmentData { ids, vecs })
}

fn graph_files(dir: &Path, basename: &str) -> [PathBuf; 2] {
    [
        dir.join(format!("{basename}.hnsw.graph")),
        dir.join(format!("{basename}.hnsw.data")),
    ]
}

fn graph_checksum(dir: &Path, basename: &str) -> Result<u64, IndexError> {
    let mut sum = Checksum::new();
    for path in graph_files(dir, basename) {
        let bytes = fs::read(&path).map_err(|source| IndexError::Io {
            op: "reading a segment graph",
            path: path.clone(),
            source,
        })?;
        sum.update(&(bytes.len() as u64).to_le_bytes());
        sum.update(&bytes);
    }
    Ok(sum.finish())
}

fn load_graph(dir: &Path, entry: &GraphEntry, len: usize) -> Result<Graph, String> {
    let sum = graph_checksum(dir, &entry.basename).map_err(|e| e.to_string())?;
    if sum != entry.checksum {
        return Err("checksum mismatch".into());
    }
    let dir = dir.to_path_buf();
    let basename = entry.basename.clone();
    // hnsw_rs may panic on inputs it does not expect; a panic here only costs a rebuild.
    let loaded = catch_unwind(AssertUnwindSafe(move || {
        // A reloaded graph borrows its loader; the loader is small and lives as long as the
        // graph, so it is leaked (once per loaded segment).
        let loader: &'static mut HnswIo = Box::leak(Box::new(HnswIo::new(&dir, &basename)));
        loader.load_hnsw::<f32, DistL2>()
    }))
    .map_err(|_| "hnsw_rs panicked while loading it".to_string())?
    .map_err(|e| format!("{e:#}"))?;
    if loaded.get_nb_point() > len || loaded.get_nb_point() == 0 {
        return Err(format!(
            "{} points in the graph, {len} rows in the segment",
            loaded.get_nb_point()
        ));
    }
    let mut graph = loaded;
    graph.set_searching_mode(true);
    Ok(graph)
}
