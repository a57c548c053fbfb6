//! Task templates: system settings (toggles, a slider, a single-choice dialog, a verify
//! variant, information retrieval, and clearing a permission prompt).

use rand::seq::IndexedRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::settings::timeout_label;
use crate::emulator::sim::apps::App;
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, PlanStep, Sel};
use crate::emulator::sim::state::{PhoneData, Settings, SCREEN_TIMEOUTS};
use crate::emulator::sim::tasks::{
    answer_check, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "settings.wifi",
        family: "settings",
        kinds: &[TaskKind::Toggle],
        build: wifi,
    },
    Template {
        name: "settings.bluetooth",
        family: "settings",
        kinds: &[TaskKind::Toggle],
        build: bluetooth,
    },
    Template {
        name: "settings.airplane",
        family: "settings",
        kinds: &[TaskKind::Toggle],
        build: airplane,
    },
    Template {
        name: "settings.dark_theme",
        family: "settings",
        kinds: &[TaskKind::Toggle],
        build: dark_theme,
    },
    Template {
        name: "settings.dnd",
        family: "settings",
        kinds: &[TaskKind::Toggle],
        build: dnd,
    },
    Template {
        name: "settings.brightness",
        family: "settings",
        kinds: &[TaskKind::Toggle],
        build: brightness,
    },
    Template {
        name: "settings.screen_timeout",
        family: "settings",
        kinds: &[TaskKind::DataEntry],
        build: screen_timeout,
    },
    Template {
        name: "settings.verify_wifi",
        family: "settings",
        kinds: &[TaskKind::Verification],
        build: verify_wifi,
    },
    Template {
        name: "settings.phone_model",
        family: "settings",
        kinds: &[TaskKind::Retrieval],
        build: phone_model,
    },
    Template {
        name: "settings.grant_permission",
        family: "settings",
        kinds: &[TaskKind::Navigation],
        build: grant_permission,
    },
];

/// Everything but `field` unchanged.
fn only_changed(
    before: &Settings,
    after: &Settings,
    restore: impl Fn(&mut Settings, &Settings),
) -> bool {
    let mut a = after.clone();
    restore(&mut a, before);
    a == *before
}

/// One boolean switch set to a target value, with the rest of the settings untouched.
#[allow(clippy::too_many_arguments)]
fn switch_task(
    rng: &mut ChaCha8Rng,
    data: &mut PhoneData,
    label: &'static str,
    page_row: &'static str,
    page_key: &'static str,
    switch_id: &'static str,
    get: fn(&Settings) -> bool,
    set: fn(&mut Settings, bool),
) -> SimTask {
    let target = rng.random_bool(0.5);
    set(&mut data.settings, !target);
    let word = if target { "on" } else { "off" };
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part(switch_id, get(&a.device.settings) == target),
            part(
                "nothing else changed",
                only_changed(&b.device.settings, &a.device.settings, |s, o| {
                    set(s, get(o))
                }),
            ),
        ])
    };
    SimTask {
        instruction: format!("Turn {label} {word}."),
        complexity: 1,
        params: params(&[("setting", j(switch_id)), ("value", j(target))]),
        apps: vec![App::Settings],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("settings_open", "Open the Settings app.", |_, a| {
                in_app(a, App::Settings)
            }),
            SubGoal::new(
                "page_open",
                format!("Open the {page_row} settings."),
                move |_, a| on_screen(a, page_key),
            ),
            SubGoal::new(
                &format!("{switch_id}_{word}"),
                format!("Turn {label} {word}."),
                move |_, a| get(&a.device.settings) == target,
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Settings),
            tap_row("row", page_row),
            tap(switch_id),
            complete(),
        ],
    }
}

fn wifi(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    data.settings.airplane = false;
    switch_task(
        rng,
        data,
        "Wi-Fi",
        "Network & internet",
        "settings/Network",
        "wifi",
        |s| s.wifi,
        |s, v| s.wifi = v,
    )
}

fn bluetooth(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    switch_task(
        rng,
        data,
        "Bluetooth",
        "Connected devices",
        "settings/Connected",
        "bluetooth",
        |s| s.bluetooth,
        |s, v| s.bluetooth = v,
    )
}

fn airplane(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    switch_task(
        rng,
        data,
        "airplane mode",
        "Network & internet",
        "settings/Network",
        "airplane",
        |s| s.airplane,
        |s, v| s.airplane = v,
    )
}

fn dark_theme(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    switch_task(
        rng,
        data,
        "the dark theme",
        "Display",
        "settings/Display",
        "dark_theme",
        |s| s.dark_theme,
        |s, v| s.dark_theme = v,
    )
}

fn dnd(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    switch_task(
        rng,
        data,
        "Do Not Disturb",
        "Sound & vibration",
        "settings/Sound",
        "dnd",
        |s| s.do_not_disturb,
        |s, v| s.do_not_disturb = v,
    )
}

fn brightness(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let max = rng.random_bool(0.5);
    let (word, value) = if max {
        ("maximum", 100u8)
    } else {
        ("minimum", 0u8)
    };
    data.settings.brightness = rng.random_range(20..=80);
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part("brightness", a.device.settings.brightness == value),
            part(
                "nothing else changed",
                only_changed(&b.device.settings, &a.device.settings, |s, o| {
                    s.brightness = o.brightness
                }),
            ),
        ])
    };
    SimTask {
        instruction: format!("Set the screen brightness to {word}."),
        complexity: 1,
        params: params(&[("level", j(word))]),
        apps: vec![App::Settings],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("settings_open", "Open the Settings app.", |_, a| {
                in_app(a, App::Settings)
            }),
            SubGoal::new("display_open", "Open the Display settings.", |_, a| {
                on_screen(a, "settings/Display")
            }),
            SubGoal::new(
                "brightness_set",
                format!("Set the screen brightness to {word}."),
                move |_, a| a.device.settings.brightness == value,
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Settings),
            tap_row("row", "Display"),
            PlanStep::Slide(Sel::id("brightness"), value),
            complete(),
        ],
    }
}

fn screen_timeout(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let target = *SCREEN_TIMEOUTS.choose(rng).unwrap_or(&60);
    while data.settings.screen_timeout_s == target {
        data.settings.screen_timeout_s = *SCREEN_TIMEOUTS.choose(rng).unwrap_or(&30);
    }
    let label = timeout_label(target);
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part("timeout", a.device.settings.screen_timeout_s == target),
            part(
                "nothing else changed",
                only_changed(&b.device.settings, &a.device.settings, |s, o| {
                    s.screen_timeout_s = o.screen_timeout_s
                }),
            ),
        ])
    };
    SimTask {
        instruction: format!("Set the screen timeout to {label}."),
        complexity: 1,
        params: params(&[("seconds", j(target))]),
        apps: vec![App::Settings],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("display_open", "Open the Display settings.", |_, a| {
                on_screen(a, "settings/Display")
            }),
            SubGoal::new(
                "timeout_set",
                format!("Set the screen timeout to {label}."),
                move |_, a| a.device.settings.screen_timeout_s == target,
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Settings),
            tap_row("row", "Display"),
            tap("screen_timeout"),
            PlanStep::Tap(Sel::row("text1", &label)),
            complete(),
        ],
    }
}

fn verify_wifi(_rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    // The verify variant: the target already holds; the right move is to look, then finish.
    data.settings.wifi = true;
    data.settings.airplane = false;
    let check = |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part("wifi on", a.device.settings.wifi),
            part(
                "checked on the Network page",
                on_screen(a, "settings/Network"),
            ),
            part("nothing changed", a.device.settings == b.device.settings),
        ])
    };
    SimTask {
        instruction: "Make sure Wi-Fi is turned on, and leave its settings page open.".into(),
        complexity: 1,
        params: params(&[]),
        apps: vec![App::Settings],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("settings_open", "Open the Settings app.", |_, a| {
                in_app(a, App::Settings)
            }),
            SubGoal::new(
                "network_open",
                "Open the Network & internet settings.",
                |_, a| on_screen(a, "settings/Network"),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Settings),
            tap_row("row", "Network & internet"),
            complete(),
        ],
    }
}

fn phone_model(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let ask_version = rng.random_bool(0.3);
    let (question, value) = if ask_version {
        (
            "Which Android version is this phone running? Answer with the version number.",
            data.settings.android_version.clone(),
        )
    } else {
        (
            "What is the model name of this phone?",
            data.settings.model.clone(),
        )
    };
    SimTask {
        instruction: question.into(),
        complexity: 2,
        params: params(&[(
            "asked",
            j(if ask_version {
                "android_version"
            } else {
                "model"
            }),
        )]),
        apps: vec![App::Settings],
        answer: Some(value.clone()),
        check: answer_check(value.clone()),
        subgoals: vec![
            SubGoal::new("settings_open", "Open the Settings app.", |_, a| {
                in_app(a, App::Settings)
            }),
            SubGoal::new(
                "about_open",
                "Open the About phone page in Settings.",
                |_, a| on_screen(a, "settings/About"),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Settings),
            tap_row("row", "About phone"),
            answer(&value),
        ],
    }
}

fn grant_permission(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let apps: Vec<App> = App::ALL
        .into_iter()
        .filter(|a| a.permission().is_some())
        .collect();
    let app = *apps.choose(rng).unwrap_or(&App::Contacts);
    data.permissions.insert(app.package().to_string(), false);
    let pkg = app.package();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut others = a.device.permissions.clone();
        others.insert(pkg.to_string(), false);
        Verdict::from_parts(vec![
            part(
                "permission granted",
                a.device.permissions.get(pkg) == Some(&true),
            ),
            part("app in the foreground", in_app(a, app)),
            part(
                "other permissions unchanged",
                others == b.device.permissions,
            ),
        ])
    };
    SimTask {
        instruction: format!(
            "Open the {} app and allow the permission it asks for.",
            app.name()
        ),
        complexity: 1,
        params: params(&[("app", j(app.name()))]),
        apps: vec![app],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new(
                "app_open",
                format!("Open the {} app.", app.name()),
                move |_, a| in_app(a, app),
            ),
            SubGoal::new(
                "permission_granted",
                format!("Allow {} the permission it asks for.", app.name()),
                move |_, a| a.device.permissions.get(pkg) == Some(&true),
            ),
        ],
        plan: vec![PlanStep::Open(app), complete()],
    }
}
