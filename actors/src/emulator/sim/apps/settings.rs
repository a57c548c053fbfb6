//! Settings: a long main list (it scrolls), sub-pages with toggles, a brightness slider, a
//! single-choice screen-timeout dialog, per-app info pages with permission switches, and the
//! "About phone" page (model, Android version, build number).

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder, SliderTarget};
use crate::emulator::sim::apps::{App, Dialog, Ev as AppEv, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::SCREEN_TIMEOUTS;

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    Main,
    Network,
    Connected,
    Apps,
    AppInfo(App),
    Battery,
    Sound,
    Display,
    Location,
    About,
    /// A page with nothing to change (Storage, Accessibility, …): its title.
    Static(&'static str),
}

impl Page {
    pub fn root() -> Page {
        Page::Main
    }
}

/// The switches of the settings pages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Switch {
    Wifi,
    Airplane,
    MobileData,
    Bluetooth,
    BatterySaver,
    DoNotDisturb,
    Vibrate,
    DarkTheme,
    AdaptiveBrightness,
    Location,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    Toggle(Switch),
    ChooseTimeout,
    SetTimeout(u32),
    TogglePermission(App),
}

fn push(p: Page) -> AppEv {
    AppEv::Push(crate::emulator::sim::apps::Route::Settings(p))
}

fn ev(e: Ev) -> AppEv {
    AppEv::Settings(e)
}

pub fn timeout_label(s: u32) -> String {
    if s < 60 {
        format!("{s} seconds")
    } else if s == 60 {
        "1 minute".into()
    } else {
        format!("{} minutes", s / 60)
    }
}

const MAIN: &[(&str, &str, Icon)] = &[
    (
        "Network & internet",
        "Wi-Fi, mobile, data usage",
        Icon::Wifi,
    ),
    ("Connected devices", "Bluetooth, pairing", Icon::Bluetooth),
    ("Apps", "Recent apps, default apps", Icon::Grid),
    (
        "Notifications",
        "Notification history, conversations",
        Icon::Bell,
    ),
    ("Battery", "80% - Battery Saver", Icon::Battery),
    ("Storage", "41% used - 75.5 GB free", Icon::Folder),
    ("Sound & vibration", "Volume, Do Not Disturb", Icon::Bell),
    ("Display", "Dark theme, brightness, timeout", Icon::Sun),
    ("Wallpaper & style", "Colors, themed icons", Icon::Star),
    ("Accessibility", "Display, interaction, audio", Icon::Person),
    (
        "Security & privacy",
        "App security, device lock",
        Icon::Lock,
    ),
    ("Location", "Location services", Icon::Signal),
    ("System", "Languages, gestures, backup", Icon::Gear),
    ("About phone", "Model, Android version", Icon::More),
];

fn target(title: &str) -> Page {
    match title {
        "Network & internet" => Page::Network,
        "Connected devices" => Page::Connected,
        "Apps" => Page::Apps,
        "Battery" => Page::Battery,
        "Sound & vibration" => Page::Sound,
        "Display" => Page::Display,
        "Location" => Page::Location,
        "About phone" => Page::About,
        "Notifications" => Page::Static("Notifications"),
        "Storage" => Page::Static("Storage"),
        "Wallpaper & style" => Page::Static("Wallpaper & style"),
        "Accessibility" => Page::Static("Accessibility"),
        "Security & privacy" => Page::Static("Security & privacy"),
        _ => Page::Static("System"),
    }
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    let s = &w.data.settings;
    match page {
        Page::Main => {
            b.app_bar(
                "Settings",
                false,
                &[(Icon::Search, "Search settings", "search", AppEv::Back)],
            );
            for (title, sub, icon) in MAIN {
                b.item(Item {
                    id: "row",
                    title,
                    subtitle: Some(sub),
                    icon: Some(*icon),
                    on_click: Some(push(target(title))),
                    ..Item::default()
                });
            }
        }
        Page::Network => {
            b.app_bar("Network & internet", true, &[]);
            b.toggle(
                "wifi",
                "Wi-Fi",
                Some(if s.wifi && !s.airplane {
                    "Connected to HomeNet-5G"
                } else {
                    "Off"
                }),
                s.wifi,
                ev(Ev::Toggle(Switch::Wifi)),
            );
            b.toggle(
                "mobile_data",
                "Mobile data",
                Some("Carrier"),
                s.mobile_data,
                ev(Ev::Toggle(Switch::MobileData)),
            );
            b.toggle(
                "airplane",
                "Airplane mode",
                None,
                s.airplane,
                ev(Ev::Toggle(Switch::Airplane)),
            );
            b.item(Item {
                id: "row",
                title: "Data usage",
                subtitle: Some("2.3 GB used this month"),
                ..Item::default()
            });
        }
        Page::Connected => {
            b.app_bar("Connected devices", true, &[]);
            b.toggle(
                "bluetooth",
                "Bluetooth",
                Some(if s.bluetooth { "On" } else { "Off" }),
                s.bluetooth,
                ev(Ev::Toggle(Switch::Bluetooth)),
            );
            b.section("Previously connected");
            b.item(Item {
                id: "device",
                title: "Galaxy Buds",
                subtitle: Some("Disconnected"),
                icon: Some(Icon::Bluetooth),
                ..Item::default()
            });
        }
        Page::Apps => {
            b.app_bar("Apps", true, &[]);
            let mut apps = App::ALL.to_vec();
            apps.sort_by_key(|a| a.name());
            for app in apps {
                b.item(Item {
                    id: "app_row",
                    title: app.name(),
                    subtitle: Some(app.package()),
                    icon: Some(app.icon()),
                    on_click: Some(push(Page::AppInfo(app))),
                    ..Item::default()
                });
            }
        }
        Page::AppInfo(app) => {
            b.app_bar(&format!("{} info", app.name()), true, &[]);
            b.detail("package", "Package", app.package());
            match app.permission() {
                Some(perm) => {
                    let granted = w
                        .data
                        .permissions
                        .get(app.package())
                        .copied()
                        .unwrap_or(true);
                    b.toggle(
                        "permission",
                        &format!("Access {perm}"),
                        Some(if granted { "Allowed" } else { "Not allowed" }),
                        granted,
                        ev(Ev::TogglePermission(*app)),
                    );
                }
                None => b.detail("permissions", "Permissions", "No permissions requested"),
            }
        }
        Page::Battery => {
            b.app_bar("Battery", true, &[]);
            b.detail("level", "Battery level", "80%");
            b.toggle(
                "battery_saver",
                "Battery Saver",
                Some("Extends battery life"),
                s.battery_saver,
                ev(Ev::Toggle(Switch::BatterySaver)),
            );
        }
        Page::Sound => {
            b.app_bar("Sound & vibration", true, &[]);
            b.slider(
                "ring_volume",
                "Ring volume",
                s.ring_volume * 10,
                SliderTarget::RingVolume,
            );
            b.toggle(
                "dnd",
                "Do Not Disturb",
                Some(if s.do_not_disturb { "On" } else { "Off" }),
                s.do_not_disturb,
                ev(Ev::Toggle(Switch::DoNotDisturb)),
            );
            b.toggle(
                "vibrate",
                "Vibrate for calls",
                None,
                s.vibrate,
                ev(Ev::Toggle(Switch::Vibrate)),
            );
        }
        Page::Display => {
            b.app_bar("Display", true, &[]);
            b.slider(
                "brightness",
                "Brightness level",
                s.brightness,
                SliderTarget::Brightness,
            );
            b.toggle(
                "adaptive_brightness",
                "Adaptive brightness",
                None,
                s.adaptive_brightness,
                ev(Ev::Toggle(Switch::AdaptiveBrightness)),
            );
            b.toggle(
                "dark_theme",
                "Dark theme",
                None,
                s.dark_theme,
                ev(Ev::Toggle(Switch::DarkTheme)),
            );
            b.item(Item {
                id: "screen_timeout",
                title: "Screen timeout",
                subtitle: Some(&timeout_label(s.screen_timeout_s)),
                on_click: Some(ev(Ev::ChooseTimeout)),
                ..Item::default()
            });
        }
        Page::Location => {
            b.app_bar("Location", true, &[]);
            b.toggle(
                "location",
                "Use location",
                None,
                s.location,
                ev(Ev::Toggle(Switch::Location)),
            );
        }
        Page::About => {
            b.app_bar("About phone", true, &[]);
            b.detail("device_name", "Device name", &s.device_name);
            b.detail("model", "Model", &s.model);
            b.detail("android_version", "Android version", &s.android_version);
            b.detail("build_number", "Build number", &s.build_number);
        }
        Page::Static(title) => {
            b.app_bar(title, true, &[]);
            b.empty("Nothing to change here");
        }
    }
}

pub fn handle(e: Ev, w: &mut World) {
    let s = &mut w.data.settings;
    match e {
        Ev::Toggle(sw) => {
            let v = match sw {
                Switch::Wifi => &mut s.wifi,
                Switch::Airplane => &mut s.airplane,
                Switch::MobileData => &mut s.mobile_data,
                Switch::Bluetooth => &mut s.bluetooth,
                Switch::BatterySaver => &mut s.battery_saver,
                Switch::DoNotDisturb => &mut s.do_not_disturb,
                Switch::Vibrate => &mut s.vibrate,
                Switch::DarkTheme => &mut s.dark_theme,
                Switch::AdaptiveBrightness => &mut s.adaptive_brightness,
                Switch::Location => &mut s.location,
            };
            *v = !*v;
        }
        Ev::ChooseTimeout => {
            let selected = SCREEN_TIMEOUTS
                .iter()
                .position(|t| *t == s.screen_timeout_s);
            w.ui.dialog = Some(Dialog::Choice {
                title: "Screen timeout".into(),
                options: SCREEN_TIMEOUTS
                    .iter()
                    .map(|t| (timeout_label(*t), ev(Ev::SetTimeout(*t))))
                    .collect(),
                selected,
            });
        }
        Ev::SetTimeout(t) => {
            s.screen_timeout_s = t;
            w.ui.dialog = None;
        }
        Ev::TogglePermission(app) => {
            let granted = w
                .data
                .permissions
                .entry(app.package().to_string())
                .or_insert(true);
            *granted = !*granted;
        }
    }
}
