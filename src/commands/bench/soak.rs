//! `segactl bench soak`: a long `segactl rollout` under chaos, watched from outside as an
//! operator would watch it. The rollout runs as a child process (the real binary, its real
//! flags); every few seconds its resident memory, threads and open files are sampled beside
//! the episodes recorded and the memory's entries. At the end it reports growth after the
//! warm-up net of what the memory's new entries account for (measured by loading them), the
//! restarts by actor and cause, whether every planned episode was recorded exactly once, and
//! every panic that chaos did not inject; it draws RSS over episodes as a PNG.

use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use sega_actors::heap::ProcSample;
use sega_actors::memory::bank::{self, MemoryBank, MemoryConfig};
use sega_actors::rollout::RolloutOutcome;
use sega_actors::trajectory::{read_episodes, Outcome, RunDir};

use crate::plot::{self, Chart, Series};

/// The soak of the README: 9,900 episodes (150 of each template), chaos on every kind.
const DEFAULT_ROLLOUT: &[&str] = &[
    "--policy",
    "oracle",
    "--workers",
    "8",
    "--per-template",
    "150",
    "--chaos",
    "panic=0.05,hang=0.05,slow=0.05,error=0.05,memory=0.0005",
    "--step-timeout-ms",
    "2000",
    "--chaos-hang-ms",
    "4000",
    "--no-screenshots",
];

#[derive(Debug, Args)]
pub struct BenchSoakArgs {
    /// Directory for the soak's run and memory (a run `soak-<time>` is made in it).
    #[arg(long, default_value = "runs/soak")]
    pub out: PathBuf,
    /// Seconds between two samples of the rollout process.
    #[arg(long, default_value_t = 2.0)]
    pub sample_secs: f64,
    /// Share of the planned episodes that is warm-up: growth is measured from there.
    #[arg(long, default_value_t = 0.2)]
    pub warmup: f64,
    /// Growth allowed beyond what the memory's new entries account for, % of RSS at warm-up.
    #[arg(long, default_value_t = 5.0)]
    pub max_growth_pct: f64,
    /// Exit non-zero when a check fails: a panic chaos did not inject, an episode lost or
    /// recorded twice, growth past the bound, or the rollout failing.
    #[arg(long)]
    pub check: bool,
    /// The PNG of RSS over episodes [default: <run>/soak-rss.png].
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// φ of the soak's memory, to load its entries for the accounting (as the rollout's).
    #[arg(long, env = "SEGA_TEXT_ENCODER")]
    pub text_encoder: Option<PathBuf>,
    /// `segactl rollout` flags, after `--` [default: the README's 9,900-episode soak].
    #[arg(last = true)]
    pub rollout: Vec<String>,
}

/// Counts the lines of a growing file without reading it again from the start.
#[derive(Debug)]
pub struct LineCounter {
    path: PathBuf,
    offset: u64,
    lines: u64,
}

impl LineCounter {
    pub fn new(path: PathBuf) -> LineCounter {
        LineCounter {
            path,
            offset: 0,
            lines: 0,
        }
    }

    /// Complete lines so far (a missing file has none).
    pub fn lines(&mut self) -> u64 {
        let Ok(mut f) = std::fs::File::open(&self.path) else {
            return self.lines;
        };
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return self.lines;
        }
        let mut buf = Vec::new();
        if f.read_to_end(&mut buf).is_ok() {
            self.offset += buf.len() as u64;
            self.lines += buf.iter().filter(|&&b| b == b'\n').count() as u64;
        }
        self.lines
    }
}

/// Panics the rollout logged, told apart by whether chaos injected them.
#[derive(Debug, Default)]
struct Panics {
    injected: u64,
    other: Vec<String>,
}

fn watch_stderr(child: &mut std::process::Child) -> Arc<Mutex<Panics>> {
    let panics = Arc::new(Mutex::new(Panics::default()));
    let stderr = child.stderr.take().expect("stderr is piped");
    let seen = Arc::clone(&panics);
    std::thread::spawn(move || {
        let mut lines = BufReader::new(stderr).lines().map_while(Result::ok);
        while let Some(line) = lines.next() {
            if !line.contains("panicked at") {
                if !line.contains("WARN") {
                    eprintln!("  rollout: {line}");
                }
                continue;
            }
            // The message follows the location, on the same line or the next.
            let message = if line.trim_end().ends_with(':') {
                lines.next().unwrap_or_default()
            } else {
                line.clone()
            };
            let mut p = seen.lock().unwrap_or_else(|e| e.into_inner());
            if is_injected(&message) {
                p.injected += 1;
            } else {
                eprintln!("  rollout: {line} {message}");
                p.other.push(format!("{line} {message}"));
            }
        }
    });
    panics
}

/// Whether a panic's message is one `--chaos` injects.
fn is_injected(message: &str) -> bool {
    message.contains("chaos: injected")
}

/// One sample: when, how far the run was, and the process.
#[derive(Clone, Copy, Debug)]
struct Sample {
    secs: f64,
    episodes: u64,
    entries: u64,
    proc: ProcSample,
}

fn memory_dir(out: &Path, rollout: &[String]) -> Option<PathBuf> {
    let given = rollout
        .iter()
        .position(|a| a == "--memory")
        .and_then(|i| rollout.get(i + 1));
    match given.map(String::as_str) {
        Some("off") => None,
        Some("auto") | None => Some(out.join("memory")),
        Some(dir) => Some(PathBuf::from(dir)),
    }
}

fn planned(run: &RunDir) -> Option<u64> {
    let bytes = std::fs::read(run.manifest()).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    v.get("episodes_planned")?.as_u64()
}

pub fn run(args: BenchSoakArgs) -> anyhow::Result<()> {
    let rollout: Vec<String> = if args.rollout.is_empty() {
        DEFAULT_ROLLOUT.iter().map(|s| s.to_string()).collect()
    } else {
        args.rollout.clone()
    };
    anyhow::ensure!(
        !rollout
            .iter()
            .any(|a| a == "--out" || a == "--run-id" || a == "--resume"),
        "the soak chooses the rollout's --out and --run-id itself (use the soak's --out)"
    );
    anyhow::ensure!(
        (0.0..1.0).contains(&args.warmup),
        "--warmup must be in [0, 1)"
    );
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let id = format!("soak-{stamp}");
    let run = RunDir::new(args.out.join(&id));
    outln!("soak: segactl rollout {}", rollout.join(" "))?;
    let exe = std::env::current_exe().context("finding the segactl binary")?;
    let mut child = Command::new(exe)
        .arg("rollout")
        .args(&rollout)
        .args(["--out".as_ref(), args.out.as_os_str()])
        .args(["--run-id", &id, "--quiet"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting segactl rollout")?;
    let panics = watch_stderr(&mut child);
    let mut stdout = child.stdout.take().expect("stdout is piped");
    let summary = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stdout.read_to_string(&mut s);
        s
    });
    let memdir = memory_dir(&args.out, &rollout);
    let samples = sample(&mut child, &run, memdir.as_deref(), args.sample_secs)?;
    let status = child.wait().context("waiting for segactl rollout")?;
    let summary = summary.join().unwrap_or_default();
    let report = Report::build(&args, &run, memdir.as_deref(), &samples, status.success())?;
    let panics = std::mem::take(&mut *panics.lock().unwrap_or_else(|e| e.into_inner()));
    report.print(&summary, &panics)?;
    let plot = args
        .plot
        .clone()
        .unwrap_or_else(|| run.root.join("soak-rss.png"));
    draw(&plot, &samples, &report)?;
    outln!("  plot -> {}", plot.display())?;
    let csv = run.root.join("soak-samples.csv");
    write_samples(&csv, &samples)?;
    outln!("  samples -> {}", csv.display())?;
    let failures = report.failures(&panics, args.max_growth_pct);
    if failures.is_empty() {
        outln!("PASS")?;
        return Ok(());
    }
    outln!("FAIL: {}", failures.join("; "))?;
    if args.check {
        anyhow::bail!("the soak failed its checks: {}", failures.join("; "));
    }
    Ok(())
}

fn sample(
    child: &mut std::process::Child,
    run: &RunDir,
    memdir: Option<&Path>,
    every: f64,
) -> anyhow::Result<Vec<Sample>> {
    let started = Instant::now();
    let mut episodes = LineCounter::new(run.episodes());
    let mut entries: Vec<LineCounter> = memdir
        .map(|d| {
            ["semantic.jsonl", "experiential.jsonl"]
                .map(|f| LineCounter::new(d.join(f)))
                .into()
        })
        .unwrap_or_default();
    let mut out = Vec::new();
    let pid = child.id();
    loop {
        if child
            .try_wait()
            .context("polling segactl rollout")?
            .is_some()
        {
            return Ok(out);
        }
        if let Some(proc) = ProcSample::read(pid) {
            out.push(Sample {
                secs: started.elapsed().as_secs_f64(),
                episodes: episodes.lines(),
                entries: entries.iter_mut().map(LineCounter::lines).sum(),
                proc,
            });
        }
        std::thread::sleep(Duration::from_secs_f64(every.max(0.05)));
    }
}

/// Share of the planned episodes over which RSS is read at warm-up and at the end.
const WINDOW: f64 = 0.05;

/// The samples taken while episodes `from..to` were being recorded, as one: the median of
/// their RSS and of their memory entries (RSS swings by tens of MB between two samples as
/// allocations come and go, so a single sample at either end can make or hide growth). The
/// sample nearest `from` when none falls inside.
fn settled(playing: &[&Sample], from: u64, to: u64) -> Option<Sample> {
    let inside: Vec<Sample> = playing
        .iter()
        .filter(|s| (from..to).contains(&s.episodes))
        .map(|s| **s)
        .collect();
    if inside.is_empty() {
        return playing
            .iter()
            .find(|s| s.episodes >= from)
            .or(playing.last())
            .map(|s| **s);
    }
    let median = |f: fn(&Sample) -> u64| {
        let mut v: Vec<u64> = inside.iter().map(f).collect();
        v.sort_unstable();
        v[v.len() / 2]
    };
    let mut out = inside[inside.len() / 2];
    out.proc.rss_kb = median(|s| s.proc.rss_kb);
    out.entries = median(|s| s.entries);
    Some(out)
}

/// Writes every sample as CSV, for plots and analyses of one's own.
fn write_samples(path: &Path, samples: &[Sample]) -> anyhow::Result<()> {
    let mut text = String::from("secs,episodes,entries,rss_kb,threads,fds\n");
    for s in samples {
        text.push_str(&format!(
            "{:.1},{},{},{},{},{}\n",
            s.secs, s.episodes, s.entries, s.proc.rss_kb, s.proc.threads, s.proc.fds
        ));
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// What the soak found.
#[derive(Debug)]
struct Report {
    planned: u64,
    lines: u64,
    distinct: u64,
    errors: u64,
    outcome: Option<RolloutOutcome>,
    rollout_ok: bool,
    /// The samples growth is measured between: at the warm-up and at the end.
    warm: Option<Sample>,
    end: Option<Sample>,
    /// Resident bytes per memory entry, measured by loading the memory.
    per_entry: f64,
}

impl Report {
    fn build(
        args: &BenchSoakArgs,
        run: &RunDir,
        memdir: Option<&Path>,
        samples: &[Sample],
        rollout_ok: bool,
    ) -> anyhow::Result<Report> {
        let log = read_episodes(&run.episodes())?;
        let ids: std::collections::BTreeSet<&str> =
            log.records.iter().map(|r| r.episode_id.as_str()).collect();
        let planned = planned(run).unwrap_or(0);
        let outcome = std::fs::read(run.outcome())
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        // The end is the last sample taken while episodes were still being played, so the
        // shutdown (final dumps, joins) does not count as growth.
        let playing: Vec<&Sample> = samples.iter().filter(|s| s.episodes < planned).collect();
        let warm_at = (planned as f64 * args.warmup) as u64;
        let span = ((planned as f64 * WINDOW) as u64).max(1);
        let warm = settled(&playing, warm_at, warm_at + span);
        let end = settled(&playing, planned.saturating_sub(span), planned);
        let per_entry = match memdir {
            Some(dir) if bank::is_memory_dir(dir) => {
                resident_per_entry(dir, args.text_encoder.as_deref())?
            }
            _ => 0.0,
        };
        Ok(Report {
            planned,
            lines: log.records.len() as u64,
            distinct: ids.len() as u64,
            errors: log
                .records
                .iter()
                .filter(|r| r.outcome == Outcome::Error)
                .count() as u64,
            outcome,
            rollout_ok,
            warm,
            end,
            per_entry,
        })
    }

    /// (growth, of which the memory's new entries account for, excess in % of RSS at warm-up).
    fn growth(&self) -> Option<(f64, f64, f64)> {
        let (w, e) = (self.warm?, self.end?);
        let growth = (e.proc.rss_kb as f64 - w.proc.rss_kb as f64) * 1024.0;
        let accounted = e.entries.saturating_sub(w.entries) as f64 * self.per_entry;
        let excess = 100.0 * (growth - accounted) / (w.proc.rss_kb as f64 * 1024.0).max(1.0);
        Some((growth, accounted, excess))
    }

    fn failures(&self, panics: &Panics, max_growth_pct: f64) -> Vec<String> {
        let mut f = Vec::new();
        if !self.rollout_ok {
            f.push("segactl rollout failed".to_string());
        }
        if !panics.other.is_empty() {
            f.push(format!(
                "{} panics not injected by chaos",
                panics.other.len()
            ));
        }
        if self.distinct < self.planned {
            f.push(format!("{} episodes lost", self.planned - self.distinct));
        }
        if self.lines > self.distinct {
            f.push(format!(
                "{} episodes recorded twice",
                self.lines - self.distinct
            ));
        }
        match self.growth() {
            Some((_, _, excess)) if excess > max_growth_pct => f.push(format!(
                "RSS grew {excess:.1}% beyond the memory's entries (bound {max_growth_pct}%)"
            )),
            Some(_) => {}
            None => f.push("too few samples after the warm-up to measure growth".into()),
        }
        f
    }

    fn print(&self, summary: &str, panics: &Panics) -> std::io::Result<()> {
        for line in summary.lines() {
            outln!("  | {line}")?;
        }
        outln!(
            "  episodes: {} planned, {} recorded, {} distinct ({} lost, {} recorded twice), {} error records",
            self.planned,
            self.lines,
            self.distinct,
            self.planned.saturating_sub(self.distinct),
            self.lines - self.distinct,
            self.errors
        )?;
        outln!(
            "  panics: {} injected by chaos, {} not",
            panics.injected,
            panics.other.len()
        )?;
        if let Some(o) = &self.outcome {
            let by: Vec<String> = o
                .restarts_by
                .iter()
                .map(|(a, c, n)| format!("{a}/{c} {n}"))
                .collect();
            outln!(
                "  restarts: {} ({}), {} workers retired",
                o.restarts,
                by.join(", "),
                o.retired_workers
            )?;
        }
        let mb = |kb: u64| kb as f64 / 1024.0;
        if let (Some(w), Some(e), Some((growth, accounted, excess))) =
            (self.warm, self.end, self.growth())
        {
            outln!(
                "  RSS (medians over {:.0}% of the episodes): {:.0} MB at warm-up (episode {}, {} memory entries), {:.0} MB at the end (episode {}, {} entries)",
                100.0 * WINDOW,
                mb(w.proc.rss_kb), w.episodes, w.entries, mb(e.proc.rss_kb), e.episodes, e.entries
            )?;
            outln!(
                "  growth {:.1} MB; the {} new memory entries account for {:.1} MB ({:.0} B each, measured by loading the memory); excess {excess:+.1}% of RSS at warm-up",
                growth / 1048576.0,
                e.entries.saturating_sub(w.entries),
                accounted / 1048576.0,
                self.per_entry
            )?;
            outln!(
                "  threads {} -> {}, open files {} -> {}; {:.0} s from warm-up to the end",
                w.proc.threads,
                e.proc.threads,
                w.proc.fds,
                e.proc.fds,
                e.secs - w.secs
            )?;
        }
        Ok(())
    }
}

/// Resident bytes a memory's entries take, per entry: this process's RSS before and after
/// opening the memory (logs read, indexes loaded or rebuilt, graphs built).
fn resident_per_entry(dir: &Path, text: Option<&Path>) -> anyhow::Result<f64> {
    let before = ProcSample::read(std::process::id()).map_or(0, |s| s.rss_kb);
    let cfg = MemoryConfig {
        dir: dir.to_path_buf(),
        ..MemoryConfig::default()
    };
    let bank = MemoryBank::open(
        cfg,
        crate::commands::memory::text_encoder(text)?,
        crate::commands::memory::image_encoder(),
    )
    .with_context(|| format!("opening the soak's memory {}", dir.display()))?;
    bank.wait_indexed();
    let after = ProcSample::read(std::process::id()).map_or(0, |s| s.rss_kb);
    let s = bank.stats();
    let entries = (s.semantic + s.experiential).max(1);
    Ok(after.saturating_sub(before) as f64 * 1024.0 / entries as f64)
}

fn draw(path: &Path, samples: &[Sample], report: &Report) -> anyhow::Result<()> {
    let mb = |kb: u64| kb as f64 / 1024.0;
    let mut series = vec![Series {
        label: "RSS of segactl rollout".into(),
        points: samples
            .iter()
            .map(|s| (s.episodes as f64, mb(s.proc.rss_kb)))
            .collect(),
        color: plotters::style::RED,
    }];
    if let Some(w) = report.warm {
        series.push(Series {
            label: "warm-up RSS + the memory's new entries".into(),
            points: samples
                .iter()
                .filter(|s| s.episodes >= w.episodes)
                .map(|s| {
                    let grown = s.entries.saturating_sub(w.entries) as f64 * report.per_entry;
                    (s.episodes as f64, mb(w.proc.rss_kb) + grown / 1048576.0)
                })
                .collect(),
            color: plotters::style::BLUE,
        });
    }
    plot::line_chart(
        path,
        &Chart {
            title: "segactl bench soak: resident memory over episodes",
            x_label: "episodes recorded",
            y_label: "MB",
            series,
            integer_x: false,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(episodes: u64, rss_kb: u64, entries: u64) -> Sample {
        Sample {
            secs: episodes as f64,
            episodes,
            entries,
            proc: ProcSample {
                rss_kb,
                threads: 1,
                fds: 1,
            },
        }
    }

    #[test]
    fn the_ends_are_medians_of_their_windows_not_single_samples() {
        let samples = [
            at(10, 100, 1),
            at(20, 300, 2),
            at(30, 120, 3),
            at(40, 110, 4),
            at(90, 200, 9),
            at(95, 210, 10),
            at(99, 150, 11),
        ];
        let playing: Vec<&Sample> = samples.iter().collect();
        let warm = settled(&playing, 20, 45).unwrap();
        assert_eq!((warm.proc.rss_kb, warm.entries), (120, 3));
        // The last sample dips; the median of the window does not.
        let end = settled(&playing, 90, 100).unwrap();
        assert_eq!((end.proc.rss_kb, end.entries), (200, 10));
        // A window with no sample falls back to the nearest one after it.
        assert_eq!(settled(&playing, 50, 60).unwrap().episodes, 90);
        assert_eq!(settled(&playing, 100, 110).unwrap().episodes, 99);
    }

    #[test]
    fn a_line_counter_counts_only_what_was_appended() {
        let path = std::env::temp_dir().join(format!("segactl-lines-{}", std::process::id()));
        std::fs::write(&path, "a\nb\nc").unwrap();
        let mut c = LineCounter::new(path.clone());
        assert_eq!(c.lines(), 2);
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        f.write_all(b"\nd\n").unwrap();
        assert_eq!(c.lines(), 4);
        assert_eq!(c.lines(), 4);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn this_process_has_a_resident_size_threads_and_files() {
        let s = ProcSample::read(std::process::id()).unwrap();
        assert!(s.rss_kb > 0 && s.threads >= 1 && s.fds >= 3, "{s:?}");
        assert_eq!(ProcSample::read(u32::MAX), None);
    }

    #[test]
    fn the_memory_directory_follows_the_rollout_flags() {
        let out = Path::new("o");
        let flags = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(memory_dir(out, &[]), Some(out.join("memory")));
        assert_eq!(memory_dir(out, &flags(&["--memory", "off"])), None);
        assert_eq!(
            memory_dir(out, &flags(&["--memory", "/m"])),
            Some(PathBuf::from("/m"))
        );
    }
}
