//! `segactl`: parse the command line, set up logging, dispatch to a command.

mod cli;
mod commands;
mod plot;

use clap::Parser;

fn main() {
    cap_malloc_arenas();
    // candle's CPU thread count, fixed while no other thread can read the environment.
    sega_actors::inference::model::device::fix_cpu_threads();
    let cli = cli::Cli::parse();
    let training = matches!(cli.command, cli::Command::Train { .. });
    if training {
        keep_freed_heap();
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("SEGACTL_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // A panicking actor is restarted by its supervisor: log one line, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        let thread = std::thread::current();
        tracing::error!("panic in {}: {info}", thread.name().unwrap_or("a thread"));
    }));
    let _trimmer = (!training).then(heap_trimmer).flatten();
    if let Err(err) = commands::dispatch(cli) {
        if broken_pipe(&err) {
            // The reader of our output went away (`| head`): what it wanted it got. Exit
            // quietly and successfully, as ripgrep and the Unix tools killed by SIGPIPE do.
            std::process::exit(0);
        }
        eprintln!("error: {}", chain(&err));
        std::process::exit(1);
    }
}

/// glibc gives threads that allocate arenas of their own, up to 8 per core. A long run's RSS
/// then grows with the arenas' free but unreturned pages, not with its live data: the
/// 10,000-episode soak grew by 36% beyond what the memory's entries account for, and by 17%
/// with `MALLOC_ARENA_MAX=2` (README, "Long runs"). Two arenas, unless the environment's
/// `MALLOC_ARENA_MAX` says otherwise; set first, before any thread exists.
fn cap_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: mallopt only sets an allocator parameter; no other thread runs yet.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 2);
        }
    }
}

/// Training frees and allocates the same tens of megabytes of activations and gradients many
/// times a step. With glibc's defaults each free above the heap's top gives the pages back to
/// the kernel and the next allocation faults them in again, zeroed: a third of the trainer's CPU
/// time was the kernel's (README, "Training speed"). A fixed mmap threshold at glibc's ceiling
/// (32 MiB) keeps those buffers in the heap, and a trim threshold of 1 GiB and 64 MiB of top
/// pad keep its pages mapped; the price is a resident set that stays at its peak.
/// `SEGACTL_MALLOC_TUNING=0` (or any `MALLOC_*_` setting of these) leaves glibc's defaults.
fn keep_freed_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set = |var: &str| std::env::var_os(var).is_some();
        let off = std::env::var("SEGACTL_MALLOC_TUNING").is_ok_and(|v| v == "0");
        if off
            || set("MALLOC_MMAP_THRESHOLD_")
            || set("MALLOC_TRIM_THRESHOLD_")
            || set("MALLOC_TOP_PAD_")
        {
            return;
        }
        // SAFETY: mallopt only sets allocator parameters; no other thread runs yet.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_TOP_PAD, 64 << 20);
        }
    }
}

/// The thread that gives the heaps' free pages back every few seconds (`sega_actors::heap`):
/// without it a 10,000-episode rollout's RSS grew 3-18% past what its live data accounts for,
/// in six runs (README, "Long runs"). `SEGACTL_HEAP_TRIM_SECS` sets the interval, 0 turns it
/// off. Training keeps its freed heap on purpose ([`keep_freed_heap`]) and runs without it.
fn heap_trimmer() -> Option<sega_actors::heap::Trimmer> {
    let secs = match std::env::var("SEGACTL_HEAP_TRIM_SECS") {
        Ok(v) => match v.parse::<f64>() {
            Ok(s) if s >= 0.0 && s.is_finite() => s,
            _ => {
                eprintln!("error: SEGACTL_HEAP_TRIM_SECS={v:?} is not a number of seconds >= 0");
                std::process::exit(2);
            }
        },
        Err(_) => 5.0,
    };
    if secs == 0.0 {
        return None;
    }
    let every = std::time::Duration::from_secs_f64(secs);
    match sega_actors::heap::Trimmer::spawn(every, Default::default()) {
        Ok(t) => Some(t),
        Err(err) => {
            tracing::warn!("heap trimmer not started: {err}");
            None
        }
    }
}

fn broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// The error and its causes joined by ": ", each said once: many library errors already
/// quote their source in their own message, which `{:#}` would then repeat.
fn chain(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}
