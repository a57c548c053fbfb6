//! The apps of SimWorld and the system UI around them: which apps exist, the routes (screens)
//! of each, the events widgets fire, the UI state (back stack, focus, drafts, dialogs), and the
//! dispatch that routes an event to its app.
//!
//! Each app is a module with a `Page` enum (its screens), an `Ev` enum (what its widgets do),
//! `build(page, world, builder)` that describes a screen, and `handle(ev, world)` that changes
//! the data. Navigation behaves like Android's: Back first hides the keyboard, then closes a
//! dialog, then pops the screen; Home clears everything to the launcher.

use std::collections::BTreeMap;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::render::Icon;
use super::state::PhoneData;

pub mod calendar;
pub mod clock;
pub mod contacts;
pub mod expenses;
pub mod files;
pub mod launcher;
pub mod messages;
pub mod notes;
pub mod settings;
pub mod ui;

use ui::{Jitter, SliderTarget};

/// The installed apps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum App {
    Settings,
    Clock,
    Contacts,
    Messages,
    Calendar,
    Notes,
    Files,
    Expenses,
}

impl App {
    pub const ALL: [App; 8] = [
        App::Settings,
        App::Clock,
        App::Contacts,
        App::Messages,
        App::Calendar,
        App::Notes,
        App::Files,
        App::Expenses,
    ];

    /// The launcher label (what `open_app` takes).
    pub fn name(self) -> &'static str {
        match self {
            App::Settings => "Settings",
            App::Clock => "Clock",
            App::Contacts => "Contacts",
            App::Messages => "Messages",
            App::Calendar => "Calendar",
            App::Notes => "Notes",
            App::Files => "Files",
            App::Expenses => "Expenses",
        }
    }

    /// The Android package name.
    pub fn package(self) -> &'static str {
        match self {
            App::Settings => "com.android.settings",
            App::Clock => "com.google.android.deskclock",
            App::Contacts => "com.google.android.contacts",
            App::Messages => "com.google.android.apps.messaging",
            App::Calendar => "com.simplemobiletools.calendar.pro",
            App::Notes => "net.gsantner.markor",
            App::Files => "com.google.android.documentsui",
            App::Expenses => "com.arduia.expense",
        }
    }

    pub fn icon(self) -> Icon {
        match self {
            App::Settings => Icon::Gear,
            App::Clock => Icon::Clock,
            App::Contacts => Icon::Person,
            App::Messages => Icon::Message,
            App::Calendar => Icon::Calendar,
            App::Notes => Icon::Note,
            App::Files => Icon::Folder,
            App::Expenses => Icon::Wallet,
        }
    }

    /// The runtime permission the app asks for on first launch, if any.
    pub fn permission(self) -> Option<&'static str> {
        match self {
            App::Contacts => Some("contacts"),
            App::Messages => Some("SMS messages"),
            App::Files => Some("files and media"),
            App::Calendar => Some("your calendar"),
            _ => None,
        }
    }

    /// Finds an app by launcher label or package, case-insensitively (what `open_app` does).
    pub fn find(name: &str) -> Option<App> {
        let n = name.trim().to_lowercase();
        App::ALL
            .into_iter()
            .find(|a| a.name().to_lowercase() == n || a.package() == n)
    }

    pub fn from_package(package: &str) -> Option<App> {
        App::ALL.into_iter().find(|a| a.package() == package)
    }
}

/// A screen: the launcher's or one of an app's pages.
#[derive(Clone, Debug, PartialEq)]
pub enum Route {
    Home,
    Drawer,
    /// An app whose permission was refused: a screen asking for it.
    PermissionNeeded(App),
    Settings(settings::Page),
    Clock(clock::Page),
    Contacts(contacts::Page),
    Messages(messages::Page),
    Calendar(calendar::Page),
    Notes(notes::Page),
    Files(files::Page),
    Expenses(expenses::Page),
}

impl Route {
    /// The app this screen belongs to (`None` for the launcher).
    pub fn app(&self) -> Option<App> {
        Some(match self {
            Route::Home | Route::Drawer => return None,
            Route::PermissionNeeded(app) => *app,
            Route::Settings(_) => App::Settings,
            Route::Clock(_) => App::Clock,
            Route::Contacts(_) => App::Contacts,
            Route::Messages(_) => App::Messages,
            Route::Calendar(_) => App::Calendar,
            Route::Notes(_) => App::Notes,
            Route::Files(_) => App::Files,
            Route::Expenses(_) => App::Expenses,
        })
    }

    /// The app's first screen.
    pub fn root(app: App) -> Route {
        match app {
            App::Settings => Route::Settings(settings::Page::root()),
            App::Clock => Route::Clock(clock::Page::root()),
            App::Contacts => Route::Contacts(contacts::Page::root()),
            App::Messages => Route::Messages(messages::Page::root()),
            App::Calendar => Route::Calendar(calendar::Page::root()),
            App::Notes => Route::Notes(notes::Page::root()),
            App::Files => Route::Files(files::Page::root()),
            App::Expenses => Route::Expenses(expenses::Page::root()),
        }
    }

    /// A stable name for the screen (probes, scroll keys): `contacts/Detail(12)`.
    pub fn key(&self) -> String {
        match self {
            Route::Home => "home".into(),
            Route::Drawer => "drawer".into(),
            Route::PermissionNeeded(app) => format!("{}/permission", app.name().to_lowercase()),
            Route::Settings(p) => format!("settings/{p:?}"),
            Route::Clock(p) => format!("clock/{p:?}"),
            Route::Contacts(p) => format!("contacts/{p:?}"),
            Route::Messages(p) => format!("messages/{p:?}"),
            Route::Calendar(p) => format!("calendar/{p:?}"),
            Route::Notes(p) => format!("notes/{p:?}"),
            Route::Files(p) => format!("files/{p:?}"),
            Route::Expenses(p) => format!("expenses/{p:?}"),
        }
    }
}

/// What a widget does.
#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    /// The app bar's up arrow (same as the system Back).
    Back,
    Launch(App),
    OpenDrawer,
    /// Open a screen on top of the current one.
    Push(Route),
    /// Focus a text field (by id): the keyboard comes up.
    Focus(String),
    /// Empty a text field.
    ClearField(String),
    /// Close the dialog.
    DismissDialog,
    /// The permission dialog's answer.
    Permission {
        app: App,
        allow: bool,
    },
    /// A system notice's positive button.
    AcceptNotice(Notice),
    /// Ask for an app's permission again (the "permission needed" screen's button).
    AskPermission(App),
    Settings(settings::Ev),
    Clock(clock::Ev),
    Contacts(contacts::Ev),
    Messages(messages::Ev),
    Calendar(calendar::Ev),
    Notes(notes::Ev),
    Files(files::Ev),
    Expenses(expenses::Ev),
}

/// Random system pop-ups that interrupt whatever is on screen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Notice {
    BatterySaver,
    SystemUpdate,
    RateApp,
}

impl Notice {
    pub const ALL: [Notice; 3] = [Notice::BatterySaver, Notice::SystemUpdate, Notice::RateApp];

    /// (title, message, positive button, negative button).
    pub fn texts(self) -> (&'static str, &'static str, &'static str, &'static str) {
        match self {
            Notice::BatterySaver => (
                "Battery low",
                "15% remaining. Turn on Battery Saver?",
                "Turn on",
                "No thanks",
            ),
            Notice::SystemUpdate => (
                "System update",
                "A new update is ready to install.",
                "Install",
                "Later",
            ),
            Notice::RateApp => (
                "Enjoying this app?",
                "Tell us what you think with a rating.",
                "Rate",
                "Not now",
            ),
        }
    }
}

/// A dialog over the current screen.
#[derive(Clone, Debug, PartialEq)]
pub enum Dialog {
    /// "Allow X to access your contacts?"
    Permission(App),
    /// A random system pop-up.
    Notice(Notice),
    /// A confirmation ("Delete contact?") that fires `ev` when confirmed.
    Confirm {
        title: String,
        message: String,
        confirm: String,
        ev: Ev,
    },
    /// A list of options (a single-choice setting, a "move to" target, a context menu).
    Choice {
        title: String,
        options: Vec<(String, Ev)>,
        selected: Option<usize>,
    },
}

/// Everything about the UI that is not app data.
#[derive(Clone, Debug)]
pub struct UiState {
    /// Device time since the episode started.
    pub now_ms: u64,
    /// The back stack; the bottom is always the launcher.
    pub stack: Vec<Route>,
    /// The focused text field's id.
    pub focus: Option<String>,
    /// Text fields of the current form: id -> draft.
    pub fields: BTreeMap<String, String>,
    /// Scroll positions (first visible row) by screen key.
    pub scroll: BTreeMap<String, usize>,
    pub dialog: Option<Dialog>,
    /// The screen ignores input and shows a spinner until then.
    pub settle_until_ms: u64,
    /// A transient message and when it disappears.
    pub toast: Option<(String, u64)>,
    /// Multi-selection (file manager), by item key.
    pub selection: Vec<String>,
}

impl Default for UiState {
    fn default() -> UiState {
        UiState {
            now_ms: 0,
            stack: vec![Route::Home],
            focus: None,
            fields: BTreeMap::new(),
            scroll: BTreeMap::new(),
            dialog: None,
            settle_until_ms: 0,
            toast: None,
            selection: Vec::new(),
        }
    }
}

impl UiState {
    pub fn top(&self) -> &Route {
        self.stack.last().expect("the launcher is never popped")
    }

    pub fn push(&mut self, route: Route) {
        self.focus = None;
        self.stack.push(route);
    }

    /// Leaves a form: drops its drafts and focus.
    pub fn pop(&mut self) {
        if self.stack.len() > 1 {
            self.stack.pop();
        }
        self.focus = None;
        self.fields.clear();
        self.selection.clear();
    }

    /// Replaces the current screen.
    pub fn replace(&mut self, route: Route) {
        self.focus = None;
        if self.stack.len() > 1 {
            self.stack.pop();
        }
        self.stack.push(route);
    }

    /// Opens a form with its fields pre-filled.
    pub fn open_form(&mut self, route: Route, fields: &[(&str, String)]) {
        self.push(route);
        self.fields = fields
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
    }

    pub fn field(&self, id: &str) -> &str {
        self.fields.get(id).map_or("", String::as_str)
    }

    pub fn toast(&mut self, text: &str) {
        self.toast = Some((text.to_string(), self.now_ms + 2_000));
    }

    pub fn scroll_of(&self, key: &str) -> usize {
        self.scroll.get(key).copied().unwrap_or(0)
    }

    pub fn foreground(&self) -> Option<App> {
        self.top().app()
    }
}

/// The realism knobs of a SimWorld device (all seeded).
#[derive(Clone, Debug, PartialEq)]
pub struct Realism {
    /// Probability that a screen change takes time to settle.
    pub slow_screen_rate: f64,
    /// Settle delay range for slow screens, ms.
    pub settle_ms: (u64, u64),
    /// Probability of a random system pop-up after a step.
    pub popup_rate: f64,
    /// Per-instance layout jitter, on or off.
    pub jitter: bool,
    /// Apps that need a runtime permission start without it with this probability.
    pub permission_rate: f64,
}

impl Default for Realism {
    fn default() -> Realism {
        Realism {
            slow_screen_rate: 0.25,
            settle_ms: (500, 1_600),
            popup_rate: 0.03,
            jitter: true,
            permission_rate: 0.5,
        }
    }
}

impl Realism {
    /// No delays, pop-ups, jitter or permission prompts: a perfectly tame phone.
    pub fn none() -> Realism {
        Realism {
            slow_screen_rate: 0.0,
            settle_ms: (0, 0),
            popup_rate: 0.0,
            jitter: false,
            permission_rate: 0.0,
        }
    }
}

/// The device: data, UI, and the per-instance randomness of the system (delays, pop-ups).
#[derive(Clone, Debug)]
pub struct World {
    pub data: PhoneData,
    pub ui: UiState,
    pub jitter: Jitter,
    /// The launcher's icon order for this instance.
    pub home_apps: Vec<App>,
    pub realism: Realism,
    /// Drives settle delays and pop-ups; seeded per instance, separate from task generation.
    pub rng: ChaCha8Rng,
}

impl World {
    /// Launches an app at its root screen (Android's launcher intent on a cleared task).
    pub fn launch(&mut self, app: App) {
        self.ui.stack.truncate(1);
        self.ui.focus = None;
        self.ui.fields.clear();
        self.ui.selection.clear();
        self.ui.dialog = None;
        self.ui.stack.push(Route::root(app));
        if app.permission().is_some()
            && !self
                .data
                .permissions
                .get(app.package())
                .copied()
                .unwrap_or(true)
        {
            self.ui.dialog = Some(Dialog::Permission(app));
        }
    }

    pub fn go_home(&mut self) {
        self.ui.stack.truncate(1);
        self.ui.focus = None;
        self.ui.fields.clear();
        self.ui.selection.clear();
        self.ui.dialog = None;
    }

    /// Android's Back.
    pub fn back(&mut self) {
        if self.ui.focus.take().is_some() {
            return;
        }
        if let Some(dialog) = self.ui.dialog.take() {
            if let Dialog::Permission(app) = dialog {
                self.deny(app);
            }
            return;
        }
        if !self.ui.selection.is_empty() {
            self.ui.selection.clear();
            return;
        }
        if self.ui.stack.len() > 1 {
            self.ui.pop();
        }
    }

    fn deny(&mut self, app: App) {
        if self.ui.top().app() == Some(app) {
            self.ui.replace(Route::PermissionNeeded(app));
        }
    }

    /// Applies an event.
    pub fn handle(&mut self, ev: Ev) {
        match ev {
            Ev::Back => self.back(),
            Ev::Launch(app) => self.launch(app),
            Ev::OpenDrawer => self.ui.push(Route::Drawer),
            Ev::Push(route) => self.ui.push(route),
            Ev::Focus(id) => {
                self.ui.fields.entry(id.clone()).or_default();
                self.ui.focus = Some(id);
            }
            Ev::ClearField(id) => {
                self.ui.fields.insert(id.clone(), String::new());
                self.ui.focus = Some(id);
            }
            Ev::DismissDialog => self.ui.dialog = None,
            Ev::AskPermission(app) => self.ui.dialog = Some(Dialog::Permission(app)),
            Ev::Permission { app, allow } => {
                self.ui.dialog = None;
                self.data
                    .permissions
                    .insert(app.package().to_string(), allow);
                if allow {
                    if matches!(self.ui.top(), Route::PermissionNeeded(_)) {
                        self.ui.replace(Route::root(app));
                    }
                } else {
                    self.deny(app);
                }
            }
            Ev::AcceptNotice(notice) => {
                self.ui.dialog = None;
                if notice == Notice::BatterySaver {
                    self.data.settings.battery_saver = true;
                }
            }
            Ev::Settings(e) => settings::handle(e, self),
            Ev::Clock(e) => clock::handle(e, self),
            Ev::Contacts(e) => contacts::handle(e, self),
            Ev::Messages(e) => messages::handle(e, self),
            Ev::Calendar(e) => calendar::handle(e, self),
            Ev::Notes(e) => notes::handle(e, self),
            Ev::Files(e) => files::handle(e, self),
            Ev::Expenses(e) => expenses::handle(e, self),
        }
    }

    /// Sets a slider's value.
    pub fn set_slider(&mut self, target: SliderTarget, value: u8) {
        match target {
            SliderTarget::Brightness => self.data.settings.brightness = value,
            SliderTarget::RingVolume => {
                self.data.settings.ring_volume = ((u32::from(value) + 5) / 10) as u8
            }
        }
    }

    /// Types text into the focused field (Android's `input text` appends at the cursor, which
    /// SimWorld keeps at the end). Returns whether any field took it.
    pub fn type_text(&mut self, text: &str) -> bool {
        match &self.ui.focus {
            Some(id) => {
                let field = self.ui.fields.entry(id.clone()).or_default();
                field.push_str(text);
                // Fields hold one line, as Android's single-line inputs do; the note body
                // keeps newlines.
                if !id.ends_with("body") {
                    *field = field.replace(['\n', '\r'], " ");
                }
                true
            }
            None => false,
        }
    }

    /// The random part of a screen change: maybe a delay before it settles.
    pub fn after_transition(&mut self) {
        let r = &self.realism;
        if r.slow_screen_rate > 0.0 && self.rng.random_bool(r.slow_screen_rate) {
            let (lo, hi) = r.settle_ms;
            let delay = self.rng.random_range(lo..=hi.max(lo));
            self.ui.settle_until_ms = self.ui.now_ms + delay;
        }
    }

    /// The random part of any step: maybe a system pop-up.
    pub fn maybe_popup(&mut self) {
        let rate = self.realism.popup_rate;
        if rate > 0.0 && self.ui.dialog.is_none() && self.rng.random_bool(rate) {
            let i = self.rng.random_range(0..Notice::ALL.len());
            self.ui.dialog = Some(Dialog::Notice(Notice::ALL[i]));
        }
    }

    pub fn settled(&self) -> bool {
        self.ui.now_ms >= self.ui.settle_until_ms
    }
}
