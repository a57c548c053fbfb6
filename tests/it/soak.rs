//! The CI-sized soak: `segactl bench soak --check` runs a real `segactl rollout` under chaos
//! (every environment fault and Memory-thread panics) with the memory on, and fails on a panic
//! chaos did not inject, an episode lost or recorded twice, or resident growth past its bound.

use crate::common::{scratch, segactl, text};

#[test]
#[ignore = "long soak run: cargo test --workspace -- --ignored"]
fn a_short_soak_under_chaos_passes_its_checks() {
    let out = scratch("soak", "ci");
    let plot = out.join("rss.png");
    let o = segactl(&[
        "bench",
        "soak",
        "--check",
        "--out",
        out.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
        "--sample-secs",
        "0.5",
        // A short run's growth is mostly the allocator and thread pools warming up: see the
        // README's reliability section for why this bound, and the 10,000-episode figure.
        "--max-growth-pct",
        "15",
        "--",
        "--policy",
        "oracle",
        "--workers",
        "4",
        "--per-template",
        "3",
        "--width",
        "360",
        "--height",
        "800",
        "--chaos",
        "panic=0.05,hang=0.02,error=0.05,slow=0.02,memory=0.02,seed=3",
        "--step-timeout-ms",
        "3000",
        "--chaos-hang-ms",
        "4000",
        "--no-screenshots",
        // Other tests' rollouts run at the same time: no shared metrics port.
        "--metrics-addr",
        "off",
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("PASS"), "{t}");
    assert!(t.contains("0 lost, 0 recorded twice"), "{t}");
    assert!(t.contains("injected by chaos, 0 not"), "{t}");
    // Memory panics were injected and the Memory actor came back each time.
    assert!(t.contains("memory/panic"), "the memory was restarted: {t}");
    let png = std::fs::read(&plot).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let _ = std::fs::remove_dir_all(&out);
}
