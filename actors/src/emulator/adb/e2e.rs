//! The adb environment against the simulated device over adb_client's direct TCP transport
//! (no `adb` binary needed): the same episodes as the direct SimWorld backend, frame for
//! frame; hostile text typed literally; both screenshot paths equal.

use std::net::SocketAddr;
use std::time::Duration;

use crate::action::Action;
use crate::emulator::adb::{AdbConfig, AdbEnv, Capture, ResetMode, Transport};
use crate::emulator::env::{Env, TaskJudge};
use crate::emulator::sim::{tasks, SimConfig, SimWorld};
use crate::emulator::simdevice::{DropPlan, SimDevice, SimDeviceConfig};
use crate::inference::policy::{OraclePolicy, Policy};
use crate::task::TaskInstance;

fn device() -> SimDevice {
    SimDevice::start(SimDeviceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        ..SimDeviceConfig::default()
    })
    .unwrap()
}

fn direct(addr: SocketAddr) -> AdbConfig {
    AdbConfig::new(Transport::Direct { addr })
}

fn task(template: &str, index: usize) -> TaskInstance {
    tasks::suite(7, index as u32 + 1, &[template.to_string()])
        .into_iter()
        .nth(index)
        .unwrap()
}

/// Plays `task` with the oracle on both backends in lockstep and asserts every observation
/// (pixels, tree, foreground) and the verdict agree.
fn lockstep(adb: &mut AdbEnv, task: &TaskInstance) -> bool {
    let mut sim = SimWorld::new(SimConfig::default());
    let (mut a, mut s) = (adb.reset(task).unwrap(), sim.reset(task).unwrap());
    let (a0, s0) = (adb.probe().unwrap(), sim.probe().unwrap());
    let mut policy = OraclePolicy::new();
    policy.begin(task).unwrap();
    let mut last = None;
    let mut after = (a0.clone(), s0.clone());
    for i in 0..task.step_budget {
        assert!(
            *a.screenshot == *s.screenshot,
            "{}: frame {i} differs",
            task.template
        );
        assert_eq!(a.ui, s.ui, "{}: tree {i} differs", task.template);
        assert_eq!(
            a.foreground, s.foreground,
            "{}: foreground {i}",
            task.template
        );
        let action = policy.act(&s).unwrap();
        let (oa, os) = (adb.step(&action).unwrap(), sim.step(&action).unwrap());
        assert_eq!(oa.done, os.done);
        after = (adb.probe().unwrap(), sim.probe().unwrap());
        last = Some(action);
        if os.done {
            break;
        }
        a = adb.observe().unwrap();
        s = sim.observe().unwrap();
    }
    let answer = last.as_ref().and_then(Action::declared_answer);
    let judge = SimWorld::new(SimConfig::default());
    let va = judge.judge(task, &a0, &after.0, answer).unwrap();
    let vs = judge.judge(task, &s0, &after.1, answer).unwrap();
    assert_eq!(va, vs, "{}: verdicts differ", task.template);
    va.passed()
}

#[test]
fn direct_tcp_plays_like_simworld() {
    let dev = device();
    let mut adb = AdbEnv::connect(direct(dev.addr())).unwrap();
    assert_eq!(adb.screen_size(), (1080, 2400));
    for (template, index) in [
        ("settings.wifi", 0),
        ("settings.brightness", 1),
        ("files.delete", 0),
    ] {
        assert!(
            lockstep(&mut adb, &task(template, index)),
            "{template} failed over adb"
        );
    }
}

#[test]
fn framebuffer_and_screencap_give_the_same_pixels() {
    let dev = device();
    let mut adb = AdbEnv::connect(direct(dev.addr())).unwrap();
    let t = task("files.move", 0);
    adb.reset(&t).unwrap();
    let mut sim = SimWorld::new(SimConfig::default());
    sim.reset(&t).unwrap();
    let fb = adb.framebuffer().unwrap();
    let png = adb.screencap().unwrap();
    assert!(fb == png, "framebuffer and screencap -p differ");
    assert!(
        fb == sim.render().unwrap(),
        "the device shows another screen than SimWorld"
    );
    let mut only_png = AdbEnv::connect(AdbConfig {
        capture: Capture::Screencap,
        ..direct(dev.addr())
    })
    .unwrap();
    assert!(*only_png.observe().unwrap().screenshot == fb);
}

const HOSTILE: &[&str] = &[
    "it's \"quoted\"; reboot",
    "$(touch /sdcard/pwned)",
    "`id` && rm -rf /sdcard || true",
    "two\nlines; reboot",
    "naïve café 日本語 🙂 | sh",
    "100%s sure \\ '\\''",
];

/// Drives the oracle until it is about to type, then types hostile text instead on both
/// backends: the field holds exactly what SimWorld typed, and the device ran no command but
/// the typing ones.
#[test]
fn typed_text_arrives_literally_and_nothing_executes() {
    let dev = device();
    let mut adb = AdbEnv::connect(direct(dev.addr())).unwrap();
    let t = task("notes.create", 0);
    let mut sim = SimWorld::new(SimConfig::default());
    let mut obs = sim.reset(&t).unwrap();
    adb.reset(&t).unwrap();
    let mut policy = OraclePolicy::new();
    policy.begin(&t).unwrap();
    let mut typed = 0;
    for _ in 0..t.step_budget {
        let action = policy.act(&obs).unwrap();
        if let Action::InputText { .. } = action {
            let before = dev.command_log().len();
            for text in HOSTILE {
                let a = Action::InputText {
                    text: text.to_string(),
                };
                adb.step(&a).unwrap();
                sim.step(&a).unwrap();
            }
            let new: Vec<Vec<String>> = dev.command_log()[before..].to_vec();
            for argv in &new {
                assert!(
                    matches!(
                        argv[0].as_str(),
                        "input"
                            | "am"
                            | "echo"
                            | "uiautomator"
                            | "cat"
                            | "dumpsys"
                            | "grep"
                            | "settings"
                            | "getprop"
                            | "ls"
                    ),
                    "the device ran {argv:?}"
                );
            }
            let typing = new
                .iter()
                .filter(|a| a[0] == "input" || a[0] == "am")
                .count();
            assert_eq!(
                typing,
                HOSTILE.len(),
                "one typing command per action: {new:?}"
            );
            typed += 1;
            let (a, s) = (adb.observe().unwrap(), sim.observe().unwrap());
            assert_eq!(a.ui, s.ui, "the field differs from SimWorld's");
            let field =
                s.ui.as_ref()
                    .unwrap()
                    .iter()
                    .find(|e| e.editable && e.focused)
                    .map(|e| e.text.clone())
                    .unwrap();
            assert!(
                field.contains("$(touch /sdcard/pwned)") && field.contains("日本語 🙂"),
                "{field:?}"
            );
            break;
        }
        adb.step(&action).unwrap();
        sim.step(&action).unwrap();
        obs = sim.observe().unwrap();
    }
    assert_eq!(typed, 1, "the oracle never typed in notes.create");
}

/// A device that drops mid-episode: the call fails as unavailable (the worker's cue to
/// restart), and a fresh connection after the outage plays on.
#[test]
fn dropped_device_is_reported_and_reconnects() {
    let dev = device();
    let mut cfg = direct(dev.addr());
    cfg.reconnect_tries = 2;
    cfg.reconnect_backoff = Duration::from_millis(50);
    let mut adb = AdbEnv::connect(cfg.clone()).unwrap();
    let t = task("settings.wifi", 0);
    adb.reset(&t).unwrap();
    dev.plan_drop(DropPlan {
        after_actions: dev.actions() + 1,
        // Down until revived: reconnecting (slow when adb_client has to generate a key because
        // ~/.android/adbkey is missing) cannot outlast the outage.
        outage: Duration::from_secs(600),
    });
    let err = adb
        .step(&Action::NavigateHome)
        .and_then(|_| adb.probe())
        .unwrap_err();
    assert_eq!(err.kind(), "unavailable", "{err}");
    assert_eq!(dev.drops(), 1);
    assert!(AdbEnv::connect(cfg.clone()).is_err(), "the device is down");
    dev.revive();
    let mut again = AdbEnv::connect(cfg).unwrap();
    assert!(lockstep(&mut again, &t));
}

/// Plays `task` with the oracle over adb only and judges it on the adb probes (what the
/// rollout does); returns the verdict and the probe before the first action.
fn play(adb: &mut AdbEnv, task: &TaskInstance) -> (bool, crate::task::StateProbe) {
    let mut obs = adb.reset(task).unwrap();
    let before = adb.probe().unwrap();
    let mut policy = OraclePolicy::new();
    policy.begin(task).unwrap();
    let mut after = before.clone();
    let mut answer = None;
    for _ in 0..task.step_budget {
        let action = policy.act(&obs).unwrap();
        let done = adb.step(&action).unwrap().done;
        after = adb.probe().unwrap();
        if let Action::Complete { answer: a } = &action {
            answer = a.clone();
        }
        if done {
            break;
        }
        obs = adb.observe().unwrap();
    }
    let judge = super::AdbJudge::new(SimConfig::default());
    let v = judge
        .judge(task, &before, &after, answer.as_deref())
        .unwrap();
    (v.passed(), before)
}

/// `clear`: after an episode changed the settings, the reset (home, force-stop, pm clear,
/// settings written back) restores the task's start and the next episode succeeds again.
#[test]
fn clear_reset_restores_the_settings_a_task_changed() {
    let dev = device();
    let mut cfg = direct(dev.addr());
    cfg.reset = ResetMode::Clear;
    let mut adb = AdbEnv::connect(cfg).unwrap();
    for (template, index) in [("settings.wifi", 0), ("settings.brightness", 1)] {
        let t = task(template, index);
        let (ok, first) = play(&mut adb, &t);
        assert!(ok, "{template}: first episode");
        let changed = adb.probe().unwrap();
        assert_ne!(
            changed.device.settings, first.device.settings,
            "{template}: the episode changed nothing"
        );
        let (ok, second) = play(&mut adb, &t);
        assert!(ok, "{template}: the episode after the clear reset");
        assert_eq!(
            second.device.settings, first.device.settings,
            "{template}: the reset restored the settings"
        );
    }
    let log = dev.command_log();
    assert!(
        log.iter()
            .any(|c| c[..] == ["pm", "clear", "com.android.settings"])
            && log
                .iter()
                .any(|c| c[..] == ["am", "force-stop", "com.android.settings"]),
        "no pm clear / force-stop reached the device"
    );
    assert!(
        !log.iter().any(|c| c[0] == "simworld"),
        "the clear reset used the simulator's back door"
    );
}

/// `auto` resolves to `simworld` on the simulated device.
#[test]
fn auto_reset_picks_simworld_on_the_simdevice() {
    let dev = device();
    let adb = AdbEnv::connect(direct(dev.addr())).unwrap();
    assert_eq!(adb.reset_mode(), &ResetMode::SimWorld);
}

/// AUTH: a host whose key is in the device's adb_keys connects and plays; one whose key is
/// not stays unauthorized, and the error says so and what to do.
#[test]
fn auth_lets_a_known_key_in_and_keeps_an_unknown_one_out() {
    use crate::emulator::simdevice::auth::tests::key_pair;
    let dir = std::env::temp_dir().join(format!("segactl-auth-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (known_pem, known_pub, _) = key_pair();
    let (other_pem, _, _) = key_pair();
    std::fs::write(dir.join("adb_keys"), format!("{known_pub}\n")).unwrap();
    std::fs::write(dir.join("known"), known_pem).unwrap();
    std::fs::write(dir.join("other"), other_pem).unwrap();
    let dev = SimDevice::start(SimDeviceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        adb_keys: Some(dir.join("adb_keys")),
        ..SimDeviceConfig::default()
    })
    .unwrap();

    let mut cfg = direct(dev.addr());
    cfg.adb_key = Some(dir.join("known"));
    let mut adb = AdbEnv::connect(cfg).unwrap();
    assert!(lockstep(&mut adb, &task("settings.wifi", 0)));

    let mut cfg = direct(dev.addr());
    cfg.adb_key = Some(dir.join("other"));
    cfg.call_timeout = Duration::from_millis(1500);
    cfg.reconnect_tries = 1;
    let err = AdbEnv::connect(cfg)
        .err()
        .expect("an unknown key is refused");
    let msg = err.to_string();
    assert_eq!(err.kind(), "unavailable", "{msg}");
    assert!(
        msg.contains("unauthorized") && msg.contains("adb_keys"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
