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
