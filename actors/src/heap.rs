//! Giving the allocator's free pages back to the kernel in a long run.
//!
//! glibc returns memory to the kernel only from the top of a heap. A long rollout allocates
//! and frees the same kinds of objects for hours (screens, probes, records, index vectors that
//! grow by doubling) on many threads, and the free chunks they leave in the middle of the
//! heaps stay resident: in the 10,000-episode soak, `malloc_info` at the end showed 162 MB free
//! inside 558 MB of heap, and one `malloc_trim(0)` took the process from 594 MB to 445 MB
//! (README, "Long runs"). [`Trimmer`] does that on a thread of its own, every few seconds,
//! whenever the heaps hold more free bytes than [`TrimPolicy`] allows: `malloc_trim` walks the
//! free chunks and `madvise`s their whole pages away, so the chunks stay free and their pages
//! are faulted in again (zeroed) only if they are used.
//!
//! The decision is plain logic ([`TrimPolicy::should_trim`]); the glibc calls are behind
//! [`Heap::read`] and [`trim`], which do nothing on other allocators. [`ProcSample`] reads a
//! process's resident set, threads and open files from `/proc` (the trimmer's own, and the
//! soak bench's child).

use std::sync::mpsc::{self, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::telemetry;

/// What glibc's arenas hold now, from `mallinfo2`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Heap {
    /// Bytes the arenas took from the kernel (`arena`: sbrk'd and the other arenas' heaps).
    pub arena: u64,
    /// Of those, bytes in free chunks (`fordblks`).
    pub free: u64,
}

impl Heap {
    /// The arenas now, or `None` where the allocator is not glibc's.
    pub fn read() -> Option<Heap> {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        {
            // SAFETY: mallinfo2 only reads the allocator's statistics (it locks each arena).
            let m = unsafe { libc::mallinfo2() };
            Some(Heap {
                arena: m.arena as u64,
                free: m.fordblks as u64,
            })
        }
        #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
        None
    }
}

/// When the free bytes inside the heaps are worth a trim.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrimPolicy {
    /// Free bytes below which nothing is done, whatever their share.
    pub min_free: u64,
    /// Share of the arenas' bytes that must be free.
    pub min_share: f64,
}

impl Default for TrimPolicy {
    /// 32 MiB and an eighth of the heap: below that the pages a trim gives back are soon
    /// faulted in again, for little resident memory saved.
    fn default() -> TrimPolicy {
        TrimPolicy {
            min_free: 32 << 20,
            min_share: 0.125,
        }
    }
}

impl TrimPolicy {
    pub fn should_trim(&self, heap: Heap) -> bool {
        heap.free >= self.min_free && heap.free as f64 >= self.min_share * heap.arena as f64
    }
}

/// Gives every arena's free whole pages back to the kernel (`malloc_trim(0)`); returns whether
/// any memory was released. Does nothing where the allocator is not glibc's.
pub fn trim() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: malloc_trim only releases free pages; it locks each arena while it walks it.
        unsafe { libc::malloc_trim(0) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

/// What /proc says of a process.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProcSample {
    pub rss_kb: u64,
    pub threads: u64,
    pub fds: u64,
}

impl ProcSample {
    /// `None` once the process is gone.
    pub fn read(pid: u32) -> Option<ProcSample> {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let field = |name: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(name))
                .and_then(|v| v.split_whitespace().next())
                .and_then(|v| v.parse::<u64>().ok())
        };
        let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
        Some(ProcSample {
            rss_kb: field("VmRSS:")?,
            threads: field("Threads:")?,
            fds,
        })
    }
}

/// One look at the heaps: the gauges, and a trim when `policy` says so. Returns the resident
/// bytes the trim gave back, if it ran.
pub fn tend(policy: TrimPolicy) -> Option<u64> {
    let heap = Heap::read()?;
    metrics::gauge!(telemetry::HEAP_ARENA).set(heap.arena as f64);
    metrics::gauge!(telemetry::HEAP_FREE).set(heap.free as f64);
    if !policy.should_trim(heap) {
        return None;
    }
    let resident = || ProcSample::read(std::process::id()).map(|s| s.rss_kb * 1024);
    let (before, t) = (resident(), Instant::now());
    trim();
    let released = before
        .zip(resident())
        .map_or(0, |(b, a)| b.saturating_sub(a));
    metrics::counter!(telemetry::HEAP_TRIMS).increment(1);
    metrics::counter!(telemetry::HEAP_RELEASED).increment(released);
    let secs = t.elapsed().as_secs_f64();
    metrics::histogram!(telemetry::HEAP_TRIM_LATENCY).record(secs);
    tracing::debug!(
        free = heap.free,
        arena = heap.arena,
        released,
        secs,
        "trimmed the heaps"
    );
    Some(released)
}

/// A thread that [`tend`]s the heaps every `every` until dropped.
pub struct Trimmer {
    stop: Option<mpsc::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Trimmer {
    pub fn spawn(every: Duration, policy: TrimPolicy) -> std::io::Result<Trimmer> {
        let (stop, stopped) = mpsc::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("heap-trimmer".into())
            .spawn(move || loop {
                match stopped.recv_timeout(every) {
                    Err(RecvTimeoutError::Timeout) => {
                        tend(policy);
                    }
                    Ok(()) | Err(RecvTimeoutError::Disconnected) => return,
                }
            })?;
        Ok(Trimmer {
            stop: Some(stop),
            thread: Some(thread),
        })
    }
}

impl Drop for Trimmer {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trim_needs_both_enough_free_bytes_and_a_large_enough_share() {
        let p = TrimPolicy {
            min_free: 100,
            min_share: 0.25,
        };
        let heap = |arena, free| Heap { arena, free };
        assert!(p.should_trim(heap(400, 100)));
        assert!(p.should_trim(heap(1000, 900)));
        assert!(!p.should_trim(heap(1000, 99)), "too few bytes");
        assert!(!p.should_trim(heap(1000, 200)), "too small a share");
        assert!(!p.should_trim(heap(0, 0)));
    }

    /// Pages of `blocks` (their whole pages, past each block's first) resident now, as a share.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn resident_share(blocks: &[(usize, usize)]) -> f64 {
        // SAFETY: sysconf only reads a system constant.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize;
        let (mut resident, mut total) = (0usize, 0usize);
        for &(start, len) in blocks {
            let from = (start + page).next_multiple_of(page);
            let to = (start + len) / page * page;
            if to <= from {
                continue;
            }
            let mut vec = vec![0u8; (to - from) / page];
            // SAFETY: mincore only reports residency of the pages of a mapped range; the range
            // lies inside the heap, which stays mapped.
            let rc =
                unsafe { libc::mincore(from as *mut libc::c_void, to - from, vec.as_mut_ptr()) };
            assert_eq!(rc, 0, "mincore: {}", std::io::Error::last_os_error());
            resident += vec.iter().filter(|&&b| b & 1 == 1).count();
            total += vec.len();
        }
        resident as f64 / total.max(1) as f64
    }

    /// Freed blocks between live ones stay resident under glibc (only a heap's top goes back
    /// on free); a trim gives their pages back. Residency is read per page (`mincore`), so the
    /// tests running beside this one do not blur it.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn a_trim_gives_back_the_pages_of_chunks_freed_between_live_ones() {
        const BLOCK: usize = 64 << 10;
        let (mut blocks, mut pins) = (Vec::new(), Vec::new());
        for i in 0..1024 {
            blocks.push(vec![i as u8 | 1; BLOCK]);
            pins.push(vec![1u8; 512]);
        }
        let tail = vec![1u8; BLOCK];
        let spans: Vec<(usize, usize)> = blocks
            .iter()
            .map(|b| (b.as_ptr() as usize, b.len()))
            .collect();
        drop(blocks);
        let before = resident_share(&spans);
        assert!(
            before > 0.9,
            "freed chunks in the middle of a heap stay resident: {before:.2}"
        );
        let policy = TrimPolicy {
            min_free: 16 << 20,
            min_share: 0.0,
        };
        assert!(tend(policy).is_some(), "64 MiB free is past the policy");
        let after = resident_share(&spans);
        assert!(
            after < 0.25,
            "a trim left {after:.2} of the freed pages resident"
        );
        std::hint::black_box((pins, tail));
    }

    #[test]
    fn the_trimmer_stops_when_dropped() {
        let trimmer = Trimmer::spawn(Duration::from_secs(3600), TrimPolicy::default()).unwrap();
        let t = Instant::now();
        drop(trimmer);
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "drop waited out the interval"
        );
    }
}
