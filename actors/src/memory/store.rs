//! The durable log of one memory tier: entries as JSONL and their vectors in a binary file,
//! both append-only.
//!
//! An append writes the vector records first and the JSONL lines second, then fsyncs both: a
//! JSONL line is the commit mark of its entry. A process killed mid-append leaves at most a
//! torn vector record, a vector without its line, or a torn last line — all three are
//! discarded (and the files truncated back) on the next open, so a torn write loses at most
//! the entries of the append in flight. Damage anywhere else (a bad checksum in the middle of
//! the vector file, an unparsable line that is not the last) is corruption: the store refuses
//! to open rather than silently drop what it holds.
//!
//! Vector file: the header `SEGAMEM1`, `dim: u32`, 4 reserved bytes; then per entry
//! `id: u64`, `crc32(id ‖ vector): u32`, `dim × f32`, all little-endian.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::memory::encoders::MemoryError;

const MAGIC: &[u8; 8] = b"SEGAMEM1";
const HEADER_LEN: u64 = 16;

/// An entry of a tier: its id is its position in the log.
pub trait Entry: Serialize + DeserializeOwned {
    fn id(&self) -> u64;
}

/// What [`TierLog::open`] found.
pub struct Opened<E> {
    pub log: TierLog<E>,
    /// Entries in id order.
    pub entries: Vec<E>,
    /// Their vectors, row-major, `dim` per entry.
    pub vectors: Vec<f32>,
    /// Torn or uncommitted records discarded from the tails.
    pub discarded: usize,
}

/// Appends entries and vectors of one tier.
pub struct TierLog<E> {
    jsonl_path: PathBuf,
    vec_path: PathBuf,
    jsonl: File,
    vectors: File,
    dim: usize,
    len: u64,
    _entry: PhantomData<fn(E)>,
}

fn io_err(op: &'static str, path: &Path, source: std::io::Error) -> MemoryError {
    MemoryError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

fn corrupt(path: &Path, detail: impl Into<String>) -> MemoryError {
    MemoryError::Corrupt {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

fn checksum(id: u64, bytes: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&id.to_le_bytes());
    h.update(bytes);
    h.finalize()
}

impl<E: Entry> TierLog<E> {
    /// Opens (or creates) `<dir>/<name>.jsonl` and `<dir>/<name>.vec` for `dim`-dimensional
    /// vectors, reading back everything committed.
    pub fn open(dir: &Path, name: &str, dim: usize) -> Result<Opened<E>, MemoryError> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(OPEN, dir, e))?;
        let jsonl_path = dir.join(format!("{name}.jsonl"));
        let vec_path = dir.join(format!("{name}.vec"));
        let (ids, mut vectors, vec_valid) = read_vectors(&vec_path, dim)?;
        let (mut entries, jsonl_valid, torn_line) = read_entries::<E>(&jsonl_path)?;

        check_committed(&entries, &ids, &jsonl_path, &vec_path)?;
        let uncommitted = ids.len() - entries.len();
        let discarded = uncommitted + usize::from(torn_line);
        vectors.truncate(entries.len() * dim);
        entries.shrink_to_fit();

        let vec_len = HEADER_LEN + entries.len() as u64 * record_len(dim);
        debug_assert!(vec_len <= vec_valid.max(HEADER_LEN));
        let mut vectors_file = open_rw(&vec_path)?;
        let mut jsonl = open_rw(&jsonl_path)?;
        if discarded > 0 {
            tracing::warn!(
                "{}: discarded {discarded} torn or uncommitted record(s) at the tail (a write was cut off)",
                dir.join(name).display()
            );
        }
        settle_vectors(&mut vectors_file, &vec_path, dim, vec_len)?;
        if torn_line {
            jsonl
                .set_len(jsonl_valid)
                .map_err(|e| io_err(OPEN, &jsonl_path, e))?;
        }
        to_end_synced(&mut vectors_file, &vec_path)?;
        to_end_synced(&mut jsonl, &jsonl_path)?;
        let len = entries.len() as u64;
        Ok(Opened {
            log: TierLog {
                jsonl_path,
                vec_path,
                jsonl,
                vectors: vectors_file,
                dim,
                len,
                _entry: PhantomData,
            },
            entries,
            vectors,
            discarded,
        })
    }

    /// Entries committed.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The id the next appended entry must carry.
    pub fn next_id(&self) -> u64 {
        self.len
    }

    /// Appends entries (ids `next_id()..`) with their vectors and fsyncs once.
    pub fn append(&mut self, batch: &[(&E, &[f32])]) -> Result<(), MemoryError> {
        const OP: &str = "appending to the memory log";
        let mut vec_bytes = Vec::with_capacity(batch.len() * record_len(self.dim) as usize);
        let mut lines = Vec::new();
        for (k, (entry, vector)) in batch.iter().enumerate() {
            let expected = self.len + k as u64;
            if entry.id() != expected {
                return Err(corrupt(
                    &self.jsonl_path,
                    format!("append of id {} where {expected} was next", entry.id()),
                ));
            }
            if vector.len() != self.dim {
                return Err(corrupt(
                    &self.vec_path,
                    format!(
                        "append of a {}-dimensional vector to a {}-dimensional log",
                        vector.len(),
                        self.dim
                    ),
                ));
            }
            let floats: Vec<u8> = vector.iter().flat_map(|f| f.to_le_bytes()).collect();
            vec_bytes.extend_from_slice(&expected.to_le_bytes());
            vec_bytes.extend_from_slice(&checksum(expected, &floats).to_le_bytes());
            vec_bytes.extend_from_slice(&floats);
            serde_json::to_writer(&mut lines, entry).map_err(|e| {
                corrupt(&self.jsonl_path, format!("cannot serialise an entry: {e}"))
            })?;
            lines.push(b'\n');
        }
        self.vectors
            .write_all(&vec_bytes)
            .and_then(|_| self.vectors.sync_data())
            .map_err(|e| io_err(OP, &self.vec_path, e))?;
        self.jsonl
            .write_all(&lines)
            .and_then(|_| self.jsonl.sync_data())
            .map_err(|e| io_err(OP, &self.jsonl_path, e))?;
        self.len += batch.len() as u64;
        Ok(())
    }
}

fn record_len(dim: usize) -> u64 {
    8 + 4 + 4 * dim as u64
}

/// Reads the vector file: ids, vectors, and the byte length of its valid prefix. A torn last
/// record is dropped; a bad record before the last is corruption.
fn read_vectors(path: &Path, dim: usize) -> Result<(Vec<u64>, Vec<f32>, u64), MemoryError> {
    const OP: &str = "reading memory vectors";
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok((Vec::new(), Vec::new(), 0))
        }
        Err(e) => return Err(io_err(OP, path, e)),
    };
    let total = file.metadata().map_err(|e| io_err(OP, path, e))?.len();
    if total < HEADER_LEN {
        // A header cut off before it was complete: nothing was ever committed.
        return Ok((Vec::new(), Vec::new(), 0));
    }
    let mut r = BufReader::with_capacity(1 << 20, file);
    let mut header = [0u8; HEADER_LEN as usize];
    r.read_exact(&mut header).map_err(|e| io_err(OP, path, e))?;
    if &header[..8] != MAGIC {
        return Err(corrupt(
            path,
            "not a segactl memory vector file (bad magic)",
        ));
    }
    let file_dim = u32::from_le_bytes(header[8..12].try_into().expect("4 bytes")) as usize;
    if file_dim != dim {
        return Err(corrupt(
            path,
            format!("holds {file_dim}-dimensional vectors, the encoders give {dim}"),
        ));
    }
    let rec = record_len(dim);
    let full = (total - HEADER_LEN) / rec;
    let mut ids = Vec::with_capacity(full as usize);
    let mut vectors = Vec::with_capacity(full as usize * dim);
    let mut buf = vec![0u8; rec as usize];
    for i in 0..full {
        r.read_exact(&mut buf).map_err(|e| io_err(OP, path, e))?;
        let id = u64::from_le_bytes(buf[..8].try_into().expect("8 bytes"));
        let crc = u32::from_le_bytes(buf[8..12].try_into().expect("4 bytes"));
        if checksum(id, &buf[12..]) != crc {
            if i + 1 == full {
                // The last record's bytes were not all written before the crash.
                break;
            }
            return Err(corrupt(
                path,
                format!(
                    "record {i} (offset {}) fails its checksum",
                    HEADER_LEN + i * rec
                ),
            ));
        }
        ids.push(id);
        vectors.extend(
            buf[12..]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))),
        );
    }
    let valid = HEADER_LEN + ids.len() as u64 * rec;
    Ok((ids, vectors, valid))
}

/// Reads the JSONL file: entries, the byte length of the valid prefix, and whether a torn last
/// line was dropped.
fn read_entries<E: DeserializeOwned>(path: &Path) -> Result<(Vec<E>, u64, bool), MemoryError> {
    const OP: &str = "reading memory entries";
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((Vec::new(), 0, false)),
        Err(e) => return Err(io_err(OP, path, e)),
    };
    let mut r = BufReader::new(file);
    let mut entries = Vec::new();
    let mut valid = 0u64;
    let mut line = Vec::new();
    let mut number = 0usize;
    loop {
        line.clear();
        let n = r
            .read_until(b'\n', &mut line)
            .map_err(|e| io_err(OP, path, e))?;
        if n == 0 {
            return Ok((entries, valid, false));
        }
        number += 1;
        let complete = line.last() == Some(&b'\n');
        match serde_json::from_slice::<E>(&line) {
            Ok(e) if complete => {
                entries.push(e);
                valid += n as u64;
            }
            result => {
                // Torn only if nothing follows it.
                let mut rest = Vec::new();
                r.read_to_end(&mut rest).map_err(|e| io_err(OP, path, e))?;
                if rest.iter().all(u8::is_ascii_whitespace) {
                    return Ok((entries, valid, true));
                }
                let why = match result {
                    Err(e) => e.to_string(),
                    Ok(_) => "line without its newline".into(),
                };
                return Err(corrupt(path, format!("line {number}: {why}")));
            }
        }
    }
}

/// Writes entries and vectors to a fresh log in `dir` (for `memory import` and tests).
pub fn write_all<E: Entry>(
    dir: &Path,
    name: &str,
    dim: usize,
    entries: &[E],
    vectors: &[f32],
) -> Result<(), MemoryError> {
    let mut opened = TierLog::<E>::open(dir, name, dim)?;
    let batch: Vec<(&E, &[f32])> = entries.iter().zip(vectors.chunks_exact(dim)).collect();
    for chunk in batch.chunks(4096) {
        opened.log.append(chunk)?;
    }
    Ok(())
}

/// Buffered JSONL writer for exports.
pub fn export_jsonl<T: Serialize>(
    out: &mut dyn Write,
    rows: impl Iterator<Item = T>,
) -> std::io::Result<usize> {
    let mut w = BufWriter::new(out);
    let mut n = 0;
    for row in rows {
        serde_json::to_writer(&mut w, &row)?;
        w.write_all(b"\n")?;
        n += 1;
    }
    w.flush()?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    struct Rule {
        id: u64,
        text: String,
    }

    impl Entry for Rule {
        fn id(&self) -> u64 {
            self.id
        }
    }

    fn rule(id: u64) -> Rule {
        Rule {
            id,
            text: format!("rule {id}"),
        }
    }

    fn vector(id: u64) -> Vec<f32> {
        (0..4).map(|k| id as f32 + k as f32 * 0.25).collect()
    }

    fn fill(dir: &Path, n: u64) {
        let mut o = TierLog::<Rule>::open(dir, "t", 4).unwrap();
        for id in 0..n {
            let (r, v) = (rule(id), vector(id));
            o.log.append(&[(&r, &v)]).unwrap();
        }
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("sega-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn entries_and_vectors_round_trip() {
        let d = tmp("roundtrip");
        fill(&d, 5);
        let o = TierLog::<Rule>::open(&d, "t", 4).unwrap();
        assert_eq!(o.entries, (0..5).map(rule).collect::<Vec<_>>());
        assert_eq!(o.vectors, (0..5).flat_map(vector).collect::<Vec<_>>());
        assert_eq!(o.discarded, 0);
        assert_eq!(o.log.next_id(), 5);
    }

    #[test]
    fn a_torn_vector_record_loses_only_that_entry() {
        let d = tmp("torn-vec");
        fill(&d, 3);
        // A fourth append cut off inside its vector record, before its line.
        let mut f = OpenOptions::new()
            .append(true)
            .open(d.join("t.vec"))
            .unwrap();
        f.write_all(&[3, 0, 0, 0, 0, 0, 0, 0, 9, 9]).unwrap();
        let o = TierLog::<Rule>::open(&d, "t", 4).unwrap();
        assert_eq!(o.entries.len(), 3);
        assert_eq!(o.discarded, 0, "a partial record is not even a record");
        // and the log appends cleanly after the repair
        let mut log = o.log;
        log.append(&[(&rule(3), &vector(3))]).unwrap();
        let o = TierLog::<Rule>::open(&d, "t", 4).unwrap();
        assert_eq!(o.entries.len(), 4);
        assert_eq!(&o.vectors[12..], &vector(3)[..]);
    }

    #[test]
    fn a_vector_without_its_line_is_uncommitted() {
        let d = tmp("uncommitted");
        fill(&d, 2);
        let jsonl = d.join("t.jsonl");
        let text = std::fs::read_to_string(&jsonl).unwrap();
        let first = text.lines().next().unwrap().len() + 1;
        // Cut the second line in half: torn line, and its vector uncommitted.
        std::fs::write(&jsonl, &text[..first + 5]).unwrap();
        let o = TierLog::<Rule>::open(&d, "t", 4).unwrap();
        assert_eq!(o.entries, vec![rule(0)]);
        assert_eq!(o.discarded, 2, "one uncommitted vector, one torn line");
        drop(o);
        let o = TierLog::<Rule>::open(&d, "t", 4).unwrap();
        assert_eq!(o.discarded, 0, "the repair was written back");
    }

    #[test]
    fn damage_before_the_tail_is_refused() {
        let d = tmp("corrupt");
        fill(&d, 4);
        let vec_path = d.join("t.vec");
        let mut bytes = std::fs::read(&vec_path).unwrap();
        bytes[HEADER_LEN as usize + 14] ^= 0xff; // inside record 0's floats
        std::fs::write(&vec_path, &bytes).unwrap();
        let err = TierLog::<Rule>::open(&d, "t", 4).err().unwrap();
        assert!(err.to_string().contains("record 0"), "{err}");

        let d = tmp("corrupt-line");
        fill(&d, 3);
        let jsonl = d.join("t.jsonl");
        let text = std::fs::read_to_string(&jsonl).unwrap();
        std::fs::write(&jsonl, text.replacen("rule 1", "rule 1\"}{", 1)).unwrap();
        let err = TierLog::<Rule>::open(&d, "t", 4).err().unwrap();
        assert!(err.to_string().contains("line 2"), "{err}");
    }

    #[test]
    fn a_dimension_change_is_refused() {
        let d = tmp("dim");
        fill(&d, 1);
        let err = TierLog::<Rule>::open(&d, "t", 8).err().unwrap();
        assert!(err.to_string().contains("4-dimensional"), "{err}");
    }
}

const OPEN: &str = "opening the memory log";

/// Lines are the commit marks: every line needs its vector, in order.
fn check_committed<E: Entry>(
    entries: &[E],
    ids: &[u64],
    jsonl_path: &Path,
    vec_path: &Path,
) -> Result<(), MemoryError> {
    for (i, e) in entries.iter().enumerate() {
        if e.id() != i as u64 {
            return Err(corrupt(
                jsonl_path,
                format!("line {} holds entry id {}, expected {i}", i + 1, e.id()),
            ));
        }
    }
    if entries.len() > ids.len() {
        // Only possible if the vector file lost records that were fsynced before their
        // lines: not a torn write.
        return Err(corrupt(
            vec_path,
            format!(
                "{} entries in {} but only {} vectors",
                entries.len(),
                jsonl_path.display(),
                ids.len()
            ),
        ));
    }
    for (i, id) in ids.iter().take(entries.len()).enumerate() {
        if *id != i as u64 {
            return Err(corrupt(
                vec_path,
                format!("record {i} holds id {id}, expected {i}"),
            ));
        }
    }
    Ok(())
}

fn open_rw(path: &Path) -> Result<File, MemoryError> {
    OpenOptions::new()
        .create(true)
        .read(true)
        .write(true)
        .truncate(false)
        .open(path)
        .map_err(|e| io_err(OPEN, path, e))
}

/// A fresh vector file gets its header; one with an uncommitted tail is cut to `len`.
fn settle_vectors(file: &mut File, path: &Path, dim: usize, len: u64) -> Result<(), MemoryError> {
    let io = |e| io_err(OPEN, path, e);
    let current = file.metadata().map_err(io)?.len();
    if current < HEADER_LEN {
        file.set_len(0).map_err(io)?;
        let mut header = Vec::with_capacity(HEADER_LEN as usize);
        header.extend_from_slice(MAGIC);
        header.extend_from_slice(&(dim as u32).to_le_bytes());
        header.extend_from_slice(&[0; 4]);
        file.write_all(&header).map_err(io)?;
    } else if current != len {
        file.set_len(len).map_err(io)?;
    }
    Ok(())
}

/// Positions `file` for appends and makes its repairs durable.
fn to_end_synced(file: &mut File, path: &Path) -> Result<(), MemoryError> {
    file.seek(SeekFrom::End(0))
        .map_err(|e| io_err(OPEN, path, e))?;
    file.sync_all().map_err(|e| io_err(OPEN, path, e))
}

/// Index dumps: `<dir>/index/<name>/` holds a [`TieredIndex::dump`] and `covers.json`, the
/// number of tier entries it was taken over. They are a cache of what the logs hold: a missing,
/// stale or corrupt dump is rebuilt from the vectors (with a log line), never trusted.
pub mod dumps {
    use std::path::{Path, PathBuf};

    use serde::{Deserialize, Serialize};

    use crate::memory::encoders::MemoryError;
    use crate::memory::index::{IndexConfig, IndexError, TieredIndex};

    /// Why a dump is not used (it is rebuilt instead): logged with its source chain.
    #[derive(Debug, thiserror::Error)]
    enum Unusable {
        #[error("covers.json cannot be read")]
        Read(#[source] std::io::Error),
        #[error("covers.json is not valid")]
        Json(#[source] serde_json::Error),
        #[error("it covers {covers} entries but the log holds {entries}")]
        Ahead { covers: u64, entries: u64 },
        #[error("the index does not load")]
        Index(#[source] IndexError),
        #[error("{len} vectors where {dumped} were dumped")]
        Short { len: usize, dumped: usize },
    }

    /// `e` and its sources, `: `-separated.
    fn chain(e: &dyn std::error::Error) -> String {
        let mut out = e.to_string();
        let mut next = e.source();
        while let Some(s) = next {
            out.push_str(&format!(": {s}"));
            next = s.source();
        }
        out
    }

    #[derive(Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Covers {
        /// Entries of the tier (ids `0..covers`) the dump was taken after.
        covers: u64,
        /// Vectors in the dumped index.
        len: usize,
    }

    fn path(dir: &Path, name: &str) -> PathBuf {
        dir.join("index").join(name)
    }

    /// Loads `<dir>/index/<name>` if it is usable for a tier of `entries` entries; returns the
    /// index and the entries it covers (the caller inserts the rest).
    pub fn load(
        dir: &Path,
        name: &str,
        cfg: &IndexConfig,
        entries: u64,
    ) -> Option<(TieredIndex, u64)> {
        let at = path(dir, name);
        if !at.exists() {
            return None;
        }
        let attempt = || -> Result<(TieredIndex, u64), Unusable> {
            let bytes = std::fs::read(at.join("covers.json")).map_err(Unusable::Read)?;
            let c: Covers = serde_json::from_slice(&bytes).map_err(Unusable::Json)?;
            if c.covers > entries {
                return Err(Unusable::Ahead {
                    covers: c.covers,
                    entries,
                });
            }
            let index = TieredIndex::load(&at, cfg.clone()).map_err(Unusable::Index)?;
            let len = index.stats().len;
            if len != c.len {
                return Err(Unusable::Short { len, dumped: c.len });
            }
            Ok((index, c.covers))
        };
        match attempt() {
            Ok(found) => Some(found),
            Err(why) => {
                tracing::warn!(
                    "memory index {} is unusable ({}); rebuilding it from the stored vectors",
                    at.display(),
                    chain(&why)
                );
                None
            }
        }
    }

    /// Dumps `index` as covering the first `covers` entries: written beside the old dump and
    /// swapped in, so a crash mid-dump leaves the old one or none.
    pub fn save(
        dir: &Path,
        name: &str,
        index: &TieredIndex,
        covers: u64,
    ) -> Result<(), MemoryError> {
        let at = path(dir, name);
        let tmp = at.with_extension("tmp");
        let io = |op: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| MemoryError::Io {
                op,
                path: p,
                source,
            }
        };
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io("clearing a stale index dump", &tmp))?;
        }
        index.dump(&tmp)?;
        let c = Covers {
            covers,
            len: index.stats().len,
        };
        std::fs::write(
            tmp.join("covers.json"),
            serde_json::to_vec(&c).expect("covers serialise"),
        )
        .map_err(io("writing an index dump", &tmp))?;
        if at.exists() {
            std::fs::remove_dir_all(&at).map_err(io("replacing an index dump", &at))?;
        }
        std::fs::rename(&tmp, &at).map_err(io("replacing an index dump", &at))?;
        Ok(())
    }
}
