//! Task templates: clock (create, turn off, delete and edit alarms, read an alarm's time,
//! create a timer without starting it, start and pause the stopwatch).

use rand::seq::IndexedRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::clock::{alarm_form_key, duration_label};
use crate::emulator::sim::apps::App;
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, type_into, PlanStep, Sel};
use crate::emulator::sim::state::{Alarm, PhoneData, Stopwatch, Time, Timer, NOW_HOUR};
use crate::emulator::sim::tasks::{
    answer_check, field, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "clock.alarm_create",
        family: "clock",
        kinds: &[TaskKind::DataEntry],
        build: alarm_create,
    },
    Template {
        name: "clock.alarm_disable",
        family: "clock",
        kinds: &[TaskKind::Toggle],
        build: alarm_disable,
    },
    Template {
        name: "clock.alarm_delete",
        family: "clock",
        kinds: &[TaskKind::Deletion],
        build: alarm_delete,
    },
    Template {
        name: "clock.alarm_edit",
        family: "clock",
        kinds: &[TaskKind::Editing],
        build: alarm_edit,
    },
    Template {
        name: "clock.alarm_query",
        family: "clock",
        kinds: &[TaskKind::Retrieval],
        build: alarm_query,
    },
    Template {
        name: "clock.timer_create",
        family: "clock",
        kinds: &[TaskKind::DataEntry],
        build: timer_create,
    },
    Template {
        name: "clock.stopwatch_start",
        family: "clock",
        kinds: &[TaskKind::Toggle],
        build: stopwatch_start,
    },
    Template {
        name: "clock.stopwatch_pause",
        family: "clock",
        kinds: &[TaskKind::Toggle],
        build: stopwatch_pause,
    },
];

const LABELS: &[&str] = &[
    "Wake up",
    "Gym",
    "Meds",
    "Walk the dog",
    "School run",
    "Team meeting",
    "Power nap",
    "Laundry",
    "Call mom",
    "Pick up kids",
    "Bedtime",
    "Yoga",
    "Water plants",
    "Take out trash",
];

fn clock_open() -> SubGoal {
    SubGoal::new("clock_open", "Open the Clock app.", |_, a| {
        in_app(a, App::Clock)
    })
}

/// A random alarm time on a five-minute grid that no alarm has yet (and not the form's
/// default hour, so that the hour always has to be typed).
fn free_time(rng: &mut ChaCha8Rng, data: &PhoneData) -> Time {
    loop {
        let t = Time::new(rng.random_range(5..=23), 5 * rng.random_range(0..12u8));
        if t.hour != NOW_HOUR && !data.clock.alarms.iter().any(|a| a.time == t) {
            return t;
        }
    }
}

/// A label no alarm has yet.
fn free_label(rng: &mut ChaCha8Rng, data: &PhoneData) -> String {
    let free: Vec<&str> = LABELS
        .iter()
        .copied()
        .filter(|l| !data.clock.alarms.iter().any(|a| a.label == *l))
        .collect();
    free.choose(rng).copied().unwrap_or("Reminder").to_string()
}

fn add_alarm(data: &mut PhoneData, time: Time, label: &str, enabled: bool) -> u32 {
    let id = data.fresh_id();
    data.clock.alarms.push(Alarm {
        id,
        time,
        label: label.to_string(),
        enabled,
    });
    id
}

/// Noise alarms until the list holds `n` (some share labels with each other).
fn fill_alarms(rng: &mut ChaCha8Rng, data: &mut PhoneData, n: usize) {
    while data.clock.alarms.len() < n {
        let t = free_time(rng, data);
        let label = if rng.random_bool(0.7) {
            *LABELS.choose(rng).unwrap_or(&"Alarm")
        } else {
            ""
        };
        let on = rng.random_bool(0.6);
        add_alarm(data, t, label, on);
    }
}

fn sorted(alarms: &[Alarm]) -> Vec<Alarm> {
    let mut v = alarms.to_vec();
    v.sort_by_key(|a| a.id);
    v
}

/// The alarms other than `skip`, by id.
fn alarms_except(alarms: &[Alarm], skip: &[u32]) -> Vec<Alarm> {
    sorted(alarms)
        .into_iter()
        .filter(|a| !skip.contains(&a.id))
        .collect()
}

/// Alarms added since `before`.
fn added_alarms<'a>(b: &StateProbe, a: &'a StateProbe) -> Vec<&'a Alarm> {
    a.device
        .clock
        .alarms
        .iter()
        .filter(|x| !b.device.clock.alarms.iter().any(|y| y.id == x.id))
        .collect()
}

/// The alarm with this id, after.
fn alarm(p: &StateProbe, id: u32) -> Option<&Alarm> {
    p.device.clock.alarms.iter().find(|a| a.id == id)
}

fn timers_intact(b: &StateProbe, a: &StateProbe) -> bool {
    a.device.clock.timers == b.device.clock.timers
}

fn stopwatch_intact(b: &StateProbe, a: &StateProbe) -> bool {
    a.device.clock.stopwatch == b.device.clock.stopwatch
}

/// The hour and minute drafts of an alarm form read as this time.
fn form_time(p: &StateProbe, t: Time) -> bool {
    let num = |id: &str| field(p, id).trim().parse::<u32>().ok();
    num("hour") == Some(u32::from(t.hour)) && num("minute") == Some(u32::from(t.minute))
}

/// Plan steps that set the alarm form's time, skipping what the form already holds.
fn type_time(t: Time, hour_now: Option<u8>, minute_now: Option<u8>) -> Vec<PlanStep> {
    let mut steps = Vec::new();
    if hour_now != Some(t.hour) {
        steps.push(type_into("hour", &format!("{:02}", t.hour)));
    }
    if minute_now != Some(t.minute) {
        steps.push(type_into("minute", &format!("{:02}", t.minute)));
    }
    steps
}

fn alarm_create(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = rng.random_range(3..=8);
    fill_alarms(rng, data, n);
    let time = free_time(rng, data);
    let label = free_label(rng, data);
    // A distractor: an alarm with the same label at another time, turned off.
    if rng.random_bool(0.5) {
        let t = free_time(rng, data);
        add_alarm(data, t, &label, false);
    }
    let hhmm = time.hhmm();
    let l2 = label.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new = added_alarms(b, a);
        let one = (new.len() == 1).then(|| new[0]);
        Verdict::from_parts(vec![
            part("one alarm added", one.is_some()),
            part("time", one.is_some_and(|x| x.time == time)),
            part("label", one.is_some_and(|x| fuzzy_eq(&x.label, &l2))),
            part("alarm on", one.is_some_and(|x| x.enabled)),
            part(
                "other alarms intact",
                alarms_except(
                    &a.device.clock.alarms,
                    &new.iter().map(|x| x.id).collect::<Vec<_>>(),
                ) == sorted(&b.device.clock.alarms),
            ),
            part(
                "timers and stopwatch intact",
                timers_intact(b, a) && stopwatch_intact(b, a),
            ),
        ])
    };
    let l3 = label.clone();
    let l4 = label.clone();
    let mut plan = vec![PlanStep::Open(App::Clock), tap("add_alarm")];
    plan.extend(type_time(time, Some(NOW_HOUR), None));
    plan.extend([type_into("label", &label), tap("save"), complete()]);
    SimTask {
        instruction: format!("Create an alarm at {hhmm} with the label \"{label}\"."),
        complexity: 3,
        params: params(&[("time", j(&hhmm)), ("label", j(&label))]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "alarm_form_open",
                "Open the form for a new alarm.",
                |_, a| on_screen(a, &alarm_form_key(None)),
            ),
            SubGoal::new(
                "time_entered",
                format!("Enter {hhmm} as the new alarm's time."),
                move |_, a| on_screen(a, &alarm_form_key(None)) && form_time(a, time),
            ),
            SubGoal::new(
                "label_entered",
                format!("Enter \"{label}\" as the new alarm's label."),
                move |_, a| on_screen(a, &alarm_form_key(None)) && fuzzy_eq(field(a, "label"), &l3),
            ),
            SubGoal::new(
                "alarm_saved",
                format!("Save an alarm at {hhmm} labelled \"{label}\"."),
                move |b, a| {
                    added_alarms(b, a)
                        .iter()
                        .any(|x| x.time == time && fuzzy_eq(&x.label, &l4))
                },
            ),
        ],
        plan,
    }
}

fn alarm_disable(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = rng.random_range(4..=11);
    fill_alarms(rng, data, n);
    let time = free_time(rng, data);
    let label = free_label(rng, data);
    let id = add_alarm(data, time, &label, true);
    // Distractors: another alarm that is on with the same label, one at the same minute of
    // another hour.
    let t = free_time(rng, data);
    add_alarm(data, t, &label, true);
    let t2 = Time::new((time.hour + rng.random_range(1..=3)) % 24, time.minute);
    if !data.clock.alarms.iter().any(|a| a.time == t2) {
        add_alarm(data, t2, "", true);
    }
    let hhmm = time.hhmm();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let target = alarm(a, id);
        let mut expected = b.device.clock.alarms.clone();
        for x in &mut expected {
            if x.id == id {
                x.enabled = false;
            }
        }
        Verdict::from_parts(vec![
            part("alarm off", target.is_some_and(|x| !x.enabled)),
            part(
                "other alarms intact",
                sorted(&a.device.clock.alarms) == sorted(&expected),
            ),
            part(
                "timers and stopwatch intact",
                timers_intact(b, a) && stopwatch_intact(b, a),
            ),
        ])
    };
    let instruction = if rng.random_bool(0.5) {
        format!("Turn off the {hhmm} alarm.")
    } else {
        format!("Disable my \"{label}\" alarm at {hhmm}; leave the other alarms as they are.")
    };
    SimTask {
        instruction,
        complexity: 1,
        params: params(&[("time", j(&hhmm)), ("label", j(&label))]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "alarm_off",
                format!("Turn off the {hhmm} alarm."),
                move |_, a| alarm(a, id).is_some_and(|x| !x.enabled),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Clock),
            PlanStep::Tap(Sel::IdDesc("alarm_switch".into(), hhmm.clone())),
            complete(),
        ],
    }
}

fn alarm_delete(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = rng.random_range(4..=10);
    fill_alarms(rng, data, n);
    let time = free_time(rng, data);
    let label = free_label(rng, data);
    let on = rng.random_bool(0.5);
    let id = add_alarm(data, time, &label, on);
    let hhmm = time.hhmm();
    let by_label = rng.random_bool(0.5);
    let instruction = if by_label {
        format!("Delete the alarm labelled \"{label}\".")
    } else {
        format!("Delete the {hhmm} alarm.")
    };
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part("alarm deleted", alarm(a, id).is_none()),
            part(
                "other alarms intact",
                sorted(&a.device.clock.alarms) == alarms_except(&b.device.clock.alarms, &[id]),
            ),
            part(
                "timers and stopwatch intact",
                timers_intact(b, a) && stopwatch_intact(b, a),
            ),
        ])
    };
    // Half the plans use the long-press menu, half the editor's Delete button.
    let plan = if rng.random_bool(0.5) {
        vec![
            PlanStep::Open(App::Clock),
            PlanStep::LongPress(Sel::row("alarm_row", &hhmm)),
            tap_row("text1", "Delete alarm"),
            complete(),
        ]
    } else {
        vec![
            PlanStep::Open(App::Clock),
            tap_row("alarm_row", &hhmm),
            tap("delete"),
            tap("button1"),
            complete(),
        ]
    };
    SimTask {
        instruction,
        complexity: 2,
        params: params(&[("time", j(&hhmm)), ("label", j(&label))]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "alarm_deleted",
                format!("Delete the {hhmm} alarm."),
                move |_, a| alarm(a, id).is_none(),
            ),
        ],
        plan,
    }
}

fn alarm_edit(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = rng.random_range(3..=9);
    fill_alarms(rng, data, n);
    let from = free_time(rng, data);
    let label = free_label(rng, data);
    let on = rng.random_bool(0.7);
    let id = add_alarm(data, from, &label, on);
    let to = loop {
        let t = if rng.random_bool(0.5) {
            // Same hour, another minute: only the minute needs typing.
            Time::new(from.hour, 5 * rng.random_range(0..12u8))
        } else {
            free_time(rng, data)
        };
        if t != from && !data.clock.alarms.iter().any(|a| a.time == t) {
            break t;
        }
    };
    let (f, t) = (from.hhmm(), to.hhmm());
    let instruction = if rng.random_bool(0.5) {
        format!("Change my {f} alarm so that it rings at {t} instead.")
    } else {
        format!("Move the \"{label}\" alarm from {f} to {t}.")
    };
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let x = alarm(a, id);
        let old = alarm(b, id);
        Verdict::from_parts(vec![
            part("new time", x.is_some_and(|x| x.time == to)),
            part(
                "label and switch kept",
                x.zip(old)
                    .is_some_and(|(x, o)| x.label == o.label && x.enabled == o.enabled),
            ),
            part(
                "other alarms intact",
                alarms_except(&a.device.clock.alarms, &[id])
                    == alarms_except(&b.device.clock.alarms, &[id])
                    && a.device.clock.alarms.len() == b.device.clock.alarms.len(),
            ),
            part(
                "timers and stopwatch intact",
                timers_intact(b, a) && stopwatch_intact(b, a),
            ),
        ])
    };
    let key = alarm_form_key(Some(id));
    let key2 = key.clone();
    let mut plan = vec![PlanStep::Open(App::Clock), tap_row("alarm_row", &f)];
    plan.extend(type_time(to, Some(from.hour), Some(from.minute)));
    plan.extend([tap("save"), complete()]);
    SimTask {
        instruction,
        complexity: 3,
        params: params(&[("from", j(&f)), ("to", j(&t)), ("label", j(&label))]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "alarm_editor_open",
                format!("Open the {f} alarm's editor."),
                move |_, a| a.screen == key,
            ),
            SubGoal::new(
                "time_entered",
                format!("Enter {t} as the alarm's new time."),
                move |_, a| a.screen == key2 && form_time(a, to),
            ),
            SubGoal::new(
                "alarm_moved",
                format!("Change the {f} alarm to {t}."),
                move |_, a| alarm(a, id).is_some_and(|x| x.time == to),
            ),
        ],
        plan,
    }
}

fn alarm_query(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = rng.random_range(3..=9);
    fill_alarms(rng, data, n);
    let time = free_time(rng, data);
    let label = free_label(rng, data);
    add_alarm(data, time, &label, rng.random_bool(0.5));
    let hhmm = time.hhmm();
    SimTask {
        instruction: format!(
            "At what time is my \"{label}\" alarm set? Answer with the time as HH:MM (24-hour)."
        ),
        complexity: 1,
        params: params(&[("label", j(&label))]),
        apps: vec![App::Clock],
        answer: Some(hhmm.clone()),
        check: answer_check(hhmm.clone()),
        subgoals: vec![clock_open()],
        plan: vec![PlanStep::Open(App::Clock), answer(&hhmm)],
    }
}

fn timer_create(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    // Some timers already exist; one may be running.
    for _ in 0..rng.random_range(0..=3) {
        let id = data.fresh_id();
        let seconds = 60 * *[1u32, 3, 5, 10, 15, 25, 45, 90].choose(rng).unwrap_or(&5);
        let running = rng.random_bool(0.3);
        data.clock.timers.push(Timer {
            id,
            seconds,
            running,
        });
    }
    let (h, m, s) = loop {
        let h = if rng.random_bool(0.3) {
            rng.random_range(1..=2u32)
        } else {
            0
        };
        let m = rng.random_range(0..60u32);
        let s = *[0u32, 0, 10, 15, 20, 30, 35, 45, 50]
            .choose(rng)
            .unwrap_or(&0);
        let total = h * 3600 + m * 60 + s;
        if total >= 30 && !data.clock.timers.iter().any(|t| t.seconds == total) {
            break (h, m, s);
        }
    };
    let total = h * 3600 + m * 60 + s;
    let words = format!("{h} hours, {m} minutes and {s} seconds");
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new: Vec<&Timer> = a
            .device
            .clock
            .timers
            .iter()
            .filter(|x| !b.device.clock.timers.iter().any(|y| y.id == x.id))
            .collect();
        let one = (new.len() == 1).then(|| new[0]);
        let others: Vec<&Timer> = a
            .device
            .clock
            .timers
            .iter()
            .filter(|x| !new.iter().any(|n| n.id == x.id))
            .collect();
        Verdict::from_parts(vec![
            part("one timer added", one.is_some()),
            part("duration", one.is_some_and(|x| x.seconds == total)),
            part("not started", one.is_some_and(|x| !x.running)),
            part(
                "other timers intact",
                others.len() == b.device.clock.timers.len()
                    && others
                        .iter()
                        .zip(&b.device.clock.timers)
                        .all(|(x, y)| *x == y),
            ),
            part(
                "alarms and stopwatch intact",
                a.device.clock.alarms == b.device.clock.alarms && stopwatch_intact(b, a),
            ),
        ])
    };
    let mut plan = vec![
        PlanStep::Open(App::Clock),
        tap("tab_timer"),
        tap("add_timer"),
    ];
    for (id, v) in [("hours", h), ("minutes", m), ("seconds", s)] {
        if v > 0 {
            plan.push(type_into(id, &v.to_string()));
        }
    }
    plan.extend([tap("save"), complete()]);
    let num = |p: &StateProbe, id: &str| -> u32 {
        let t = field(p, id).trim();
        if t.is_empty() {
            0
        } else {
            t.parse().unwrap_or(u32::MAX / 8)
        }
    };
    let label = duration_label(total);
    SimTask {
        instruction: format!("Create a timer for {words}. Do not start the timer."),
        complexity: 3,
        params: params(&[("hours", j(h)), ("minutes", j(m)), ("seconds", j(s))]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "timer_tab_open",
                "Open the Timer tab of the Clock app.",
                |_, a| on_screen(a, "clock/Timers"),
            ),
            SubGoal::new(
                "timer_form_open",
                "Open the form for a new timer.",
                |_, a| on_screen(a, "clock/NewTimer"),
            ),
            SubGoal::new(
                "duration_entered",
                format!("Enter {words} in the new timer's form."),
                move |_, a| {
                    on_screen(a, "clock/NewTimer")
                        && num(a, "hours") * 3600 + num(a, "minutes") * 60 + num(a, "seconds")
                            == total
                },
            ),
            SubGoal::new(
                "timer_saved",
                format!("Save a {label} timer without starting it."),
                move |b, a| {
                    a.device.clock.timers.iter().any(|x| {
                        x.seconds == total && !x.running && !b.device.clock.timers.contains(x)
                    })
                },
            ),
        ],
        plan,
    }
}

fn other_clock_intact(b: &StateProbe, a: &StateProbe) -> bool {
    a.device.clock.alarms == b.device.clock.alarms && timers_intact(b, a)
}

fn stopwatch_start(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    // Half the time it was paused with time on it: starting resumes, it must not be reset.
    let paused = rng.random_bool(0.5);
    data.clock.stopwatch = if paused {
        Stopwatch {
            running: false,
            elapsed_ms: rng.random_range(5_000..1_800_000),
            started_at_ms: None,
        }
    } else {
        Stopwatch::default()
    };
    let check = |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (sb, sa) = (&b.device.clock.stopwatch, &a.device.clock.stopwatch);
        Verdict::from_parts(vec![
            part("stopwatch running", sa.running),
            part("not reset", sa.elapsed_ms >= sb.elapsed_ms),
            part("alarms and timers intact", other_clock_intact(b, a)),
        ])
    };
    let instruction = if paused {
        "Resume the paused stopwatch in the Clock app (do not reset it)."
    } else {
        "Start the stopwatch."
    };
    SimTask {
        instruction: instruction.into(),
        complexity: 2,
        params: params(&[("paused_before", j(paused))]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "stopwatch_open",
                "Open the Stopwatch tab of the Clock app.",
                |_, a| on_screen(a, "clock/Stopwatch"),
            ),
            SubGoal::new("stopwatch_running", "Start the stopwatch.", |_, a| {
                a.device.clock.stopwatch.running
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Clock),
            tap("tab_stopwatch"),
            tap("start"),
            complete(),
        ],
    }
}

fn stopwatch_pause(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    // It has been running since before the episode (started at device time 0).
    data.clock.stopwatch = Stopwatch {
        running: true,
        elapsed_ms: *[0u64, 0, 42_000, 310_500].choose(rng).unwrap_or(&0),
        started_at_ms: Some(0),
    };
    let check = |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (sb, sa) = (&b.device.clock.stopwatch, &a.device.clock.stopwatch);
        Verdict::from_parts(vec![
            part("stopwatch paused", !sa.running),
            part("not reset", sa.elapsed_ms > sb.elapsed_ms),
            part("alarms and timers intact", other_clock_intact(b, a)),
        ])
    };
    SimTask {
        instruction: "The stopwatch is running: pause it, without resetting it.".into(),
        complexity: 2,
        params: params(&[]),
        apps: vec![App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            clock_open(),
            SubGoal::new(
                "stopwatch_open",
                "Open the Stopwatch tab of the Clock app.",
                |_, a| on_screen(a, "clock/Stopwatch"),
            ),
            SubGoal::new("stopwatch_paused", "Pause the stopwatch.", |_, a| {
                !a.device.clock.stopwatch.running
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Clock),
            tap("tab_stopwatch"),
            tap("pause"),
            complete(),
        ],
    }
}
