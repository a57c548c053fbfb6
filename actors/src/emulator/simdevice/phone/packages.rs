//! The commands that change the simulated phone from outside its UI, as `adb shell` changes a
//! real one: `am force-stop`, `pm clear`, `settings put`, `svc wifi|bluetooth|data`, `cmd
//! connectivity airplane-mode`, `cmd uimode night` — what a reset without a snapshot uses —
//! and the snapshots behind the emulator console's `avd snapshot save|load`.
//!
//! `pm clear` restores an app's data to what the device was provisioned with (the last
//! `simworld load`, or boot): the image's data, as an emulator's wiped app comes back with
//! what its system image holds. Like Android, it does not touch system settings (they live in
//! the settings provider, not in the Settings app) nor shared storage (`/sdcard`, where the
//! Files app's files are).

use crate::emulator::adb::probe::KEYS;
use crate::emulator::sim::apps::{App, World};
use crate::emulator::sim::state::PhoneData;

use super::Phone;

/// The whole device at one moment (what `avd snapshot save` keeps).
#[derive(Clone)]
pub struct PhoneSnapshot {
    loaded: Option<(String, u64)>,
    world: Option<World>,
    baseline: Option<PhoneData>,
    storage: super::Storage,
}

/// Closes every screen of `app`, as Android kills its process and drops its activities.
fn force_stop(world: &mut World, app: App) {
    let before = world.ui.stack.len();
    world.ui.stack.retain(|r| r.app() != Some(app));
    if world.ui.stack.is_empty() {
        // The launcher is never an app's screen, so this cannot happen; keep the invariant anyway.
        world.ui.stack.push(crate::emulator::sim::apps::Route::Home);
    }
    if world.ui.stack.len() != before {
        world.ui.focus = None;
        world.ui.fields.clear();
        world.ui.selection.clear();
        world.ui.dialog = None;
    }
}

/// Puts `app`'s private data back to `baseline`'s.
fn clear_data(data: &mut PhoneData, baseline: &PhoneData, app: App) {
    match app {
        App::Clock => data.clock = baseline.clock.clone(),
        App::Contacts => data.contacts = baseline.contacts.clone(),
        App::Messages => data.threads = baseline.threads.clone(),
        App::Calendar => data.events = baseline.events.clone(),
        App::Notes => {
            data.notes = baseline.notes.clone();
            data.note_folders = baseline.note_folders.clone();
        }
        App::Expenses => data.expenses = baseline.expenses.clone(),
        // System settings and shared storage are not app data.
        App::Settings | App::Files => {}
    }
    // Clearing data also resets the app's runtime permissions.
    match baseline.permissions.get(app.package()) {
        Some(granted) => {
            data.permissions.insert(app.package().to_string(), *granted);
        }
        None => {
            data.permissions.remove(app.package());
        }
    }
}

impl Phone {
    pub fn snapshot(&self) -> PhoneSnapshot {
        PhoneSnapshot {
            loaded: self.loaded.clone(),
            world: self.sim.world().cloned(),
            baseline: self.baseline.clone(),
            storage: self.storage.clone(),
        }
    }

    /// Puts the device back exactly as it was when `snap` was taken (UI, data, and the
    /// randomness of its delays and pop-ups), so the same actions give the same screens.
    pub fn restore(&mut self, snap: &PhoneSnapshot) -> Result<(), String> {
        if let Some((template, seed)) = &snap.loaded {
            self.load(template, *seed)?;
        }
        if let (Some(world), Some(w)) = (&snap.world, self.sim.world_mut()) {
            *w = world.clone();
        }
        self.loaded = snap.loaded.clone();
        self.baseline = snap.baseline.clone();
        self.storage = snap.storage.clone();
        Ok(())
    }

    /// `am force-stop PKG`: silent, status 0, also for a package that is not running.
    pub(super) fn force_stop(&mut self, package: Option<&str>) -> (Vec<u8>, i32) {
        let Some(package) = package else {
            return (b"Error: no package specified\n".to_vec(), 1);
        };
        if let (Some(app), Some(w)) = (App::from_package(package), self.sim.world_mut()) {
            force_stop(w, app);
        }
        (Vec::new(), 0)
    }

    /// `pm clear PKG`: `Success`, or `Failed` (status 1) for a package that is not installed.
    pub(super) fn pm(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        match a.as_slice() {
            ["clear", .., package] if !package.starts_with('-') => {
                let Some(app) = App::from_package(package) else {
                    return (b"Failed\n".to_vec(), 1);
                };
                let baseline = self.baseline.clone();
                if let Some(w) = self.sim.world_mut() {
                    force_stop(w, app);
                    if let Some(b) = &baseline {
                        clear_data(&mut w.data, b, app);
                    }
                }
                (b"Success\n".to_vec(), 0)
            }
            ["clear", ..] => (b"Error: no package specified\n".to_vec(), 1),
            ["list", "packages", ..] => {
                let s: String = App::ALL
                    .iter()
                    .map(|a| format!("package:{}\n", a.package()))
                    .collect();
                (s.into_bytes(), 0)
            }
            _ => (
                b"usage: pm clear [--user USER_ID] PACKAGE | pm list packages\n".to_vec(),
                1,
            ),
        }
    }

    /// `settings put NAMESPACE KEY VALUE` for the keys the probe reads (with Android's
    /// encodings); other keys are refused, as this device has nowhere to keep them.
    pub(super) fn settings_put(&mut self, ns: &str, key: &str, value: &str) -> (Vec<u8>, i32) {
        let Some(k) = KEYS.iter().find(|k| k.namespace == ns && k.name == key) else {
            return (
                format!("segactl simdevice: setting {ns}/{key} is not simulated\n").into_bytes(),
                1,
            );
        };
        let Some(w) = self.sim.world_mut() else {
            return (b"segactl simdevice: no device loaded\n".to_vec(), 1);
        };
        match (k.set)(&mut w.data.settings, value) {
            Some(()) => (Vec::new(), 0),
            None => (
                format!("segactl simdevice: {value:?} is not a value of {ns}/{key}\n").into_bytes(),
                1,
            ),
        }
    }

    fn set_switch(&mut self, f: impl FnOnce(&mut PhoneData, bool), on: bool) -> (Vec<u8>, i32) {
        match self.sim.world_mut() {
            Some(w) => {
                f(&mut w.data, on);
                (Vec::new(), 0)
            }
            None => (b"segactl simdevice: no device loaded\n".to_vec(), 1),
        }
    }

    /// `svc wifi|bluetooth|data enable|disable`.
    pub(super) fn svc(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let on = match a.get(1) {
            Some(&"enable") => true,
            Some(&"disable") => false,
            _ => {
                return (
                    b"usage: svc [wifi|bluetooth|data] [enable|disable]\n".to_vec(),
                    1,
                )
            }
        };
        match a.first() {
            Some(&"wifi") => self.set_switch(|d, v| d.settings.wifi = v, on),
            Some(&"bluetooth") => self.set_switch(|d, v| d.settings.bluetooth = v, on),
            Some(&"data") => self.set_switch(|d, v| d.settings.mobile_data = v, on),
            _ => (
                b"usage: svc [wifi|bluetooth|data] [enable|disable]\n".to_vec(),
                1,
            ),
        }
    }

    /// `cmd connectivity airplane-mode enable|disable`, `cmd uimode night yes|no`.
    pub(super) fn cmd(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        match a.as_slice() {
            ["connectivity", "airplane-mode", v @ ("enable" | "disable")] => {
                self.set_switch(|d, on| d.settings.airplane = on, *v == "enable")
            }
            ["uimode", "night", v @ ("yes" | "no")] => {
                self.set_switch(|d, on| d.settings.dark_theme = on, *v == "yes")
            }
            [service, ..] => (
                format!("cmd: Can't find service: {service}\n").into_bytes(),
                20,
            ),
            [] => (
                b"cmd: No service specified; use -l to list all services\n".to_vec(),
                20,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::emulator::sim::apps::Realism;
    use crate::emulator::sim::SimConfig;
    use crate::emulator::simdevice::phone::Phone;

    fn phone() -> Phone {
        let cfg = SimConfig {
            width: 270,
            height: 600,
            realism: Realism::none(),
        };
        let mut p = Phone::new(cfg, 0);
        p.load("settings.wifi", 3).unwrap();
        p
    }

    fn out(p: &mut Phone, line: &str) -> (String, i32) {
        let (o, st) = p.run(line);
        (String::from_utf8_lossy(&o).into_owned(), st)
    }

    #[test]
    fn settings_put_svc_and_cmd_change_what_settings_get_reads() {
        let mut p = phone();
        assert_eq!(out(&mut p, "svc wifi disable").1, 0);
        assert_eq!(out(&mut p, "settings get global wifi_on").0, "0\n");
        assert_eq!(out(&mut p, "svc wifi enable").1, 0);
        assert_eq!(out(&mut p, "settings get global wifi_on").0, "1\n");
        assert_eq!(
            out(&mut p, "settings put system screen_brightness 255").1,
            0
        );
        assert_eq!(
            out(&mut p, "settings get system screen_brightness").0,
            "255\n"
        );
        assert_eq!(out(&mut p, "cmd connectivity airplane-mode enable").1, 0);
        assert_eq!(out(&mut p, "settings get global airplane_mode_on").0, "1\n");
        assert_eq!(out(&mut p, "cmd uimode night yes").1, 0);
        assert_eq!(out(&mut p, "settings get secure ui_night_mode").0, "2\n");
        let (o, st) = out(&mut p, "settings put global no_such_key 1");
        assert_eq!(st, 1);
        assert!(o.contains("not simulated"), "{o}");
        assert_eq!(
            out(&mut p, "settings put system screen_brightness lots").1,
            1
        );
        assert_eq!(out(&mut p, "cmd nosuchservice x").1, 20);
    }

    #[test]
    fn pm_clear_restores_app_data_and_force_stop_closes_the_app() {
        let mut p = phone();
        let before = p.sim.world().unwrap().data.clone();
        // Open Contacts and change its data behind its back.
        assert_eq!(out(&mut p, "monkey -p com.google.android.contacts 1").1, 0);
        let w = p.sim.world_mut().unwrap();
        w.data.contacts.clear();
        w.data.settings.wifi = !before.settings.wifi;
        assert!(p.sim.world().unwrap().ui.foreground().is_some());
        let (o, st) = out(&mut p, "pm clear com.google.android.contacts");
        assert_eq!((o.as_str(), st), ("Success\n", 0));
        let w = p.sim.world().unwrap();
        assert_eq!(w.data.contacts, before.contacts, "contacts restored");
        assert_ne!(
            w.data.settings.wifi, before.settings.wifi,
            "settings are not app data"
        );
        assert_eq!(w.ui.foreground(), None, "the cleared app was stopped");
        assert_eq!(
            out(&mut p, "pm clear com.example.none"),
            ("Failed\n".into(), 1)
        );

        assert_eq!(out(&mut p, "monkey -p com.android.settings 1").1, 0);
        assert!(p.sim.world().unwrap().ui.foreground().is_some());
        assert_eq!(
            out(&mut p, "am force-stop com.android.settings"),
            (String::new(), 0)
        );
        assert_eq!(p.sim.world().unwrap().ui.foreground(), None);
        assert_eq!(
            out(&mut p, "am force-stop com.example.none"),
            (String::new(), 0)
        );
    }

    #[test]
    fn a_snapshot_restores_the_whole_device() {
        let mut p = phone();
        let snap = p.snapshot();
        let shot = p.framebuffer().unwrap();
        out(&mut p, "monkey -p com.android.settings 1");
        out(&mut p, "svc wifi disable");
        p.load("files.delete", 9).unwrap();
        p.restore(&snap).unwrap();
        assert_eq!(p.framebuffer().unwrap(), shot);
        assert_eq!(
            out(&mut p, "simworld status").0,
            "settings.wifi 3 actions=1\n"
        );
    }
}
