//! The launcher: a home screen with the date and this instance's app icons, and the app
//! drawer listing every app.

use crate::emulator::sim::apps::ui::ScreenBuilder;
use crate::emulator::sim::apps::{App, Ev, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::TODAY;

pub fn build_home(world: &World, b: &mut ScreenBuilder<'_>) {
    let top = b.m.status_bar + b.m.px(120.0);
    b.content_from(top);
    let weekday = [
        "Monday",
        "Tuesday",
        "Wednesday",
        "Thursday",
        "Friday",
        "Saturday",
        "Sunday",
    ][TODAY.weekday()];
    b.paragraph(
        "date",
        &format!("{weekday}, {}", TODAY.spoken()),
        64.0,
        true,
    );
    b.paragraph("weather", "Partly cloudy, 18°C", 40.0, false);
    let mut cells: Vec<(Icon, &str, String, Ev)> = world
        .home_apps
        .iter()
        .map(|a| {
            (
                a.icon(),
                a.name(),
                format!("app_{}", a.name().to_lowercase()),
                Ev::Launch(*a),
            )
        })
        .collect();
    cells.push((
        Icon::Grid,
        "All apps",
        "all_apps".to_string(),
        Ev::OpenDrawer,
    ));
    let cells: Vec<(Icon, &str, &str, Ev)> = cells
        .iter()
        .map(|(i, l, id, e)| (*i, *l, id.as_str(), e.clone()))
        .collect();
    b.grid(&cells, 4);
}

pub fn build_drawer(_world: &World, b: &mut ScreenBuilder<'_>) {
    b.app_bar("All apps", true, &[]);
    let mut apps = App::ALL.to_vec();
    apps.sort_by_key(|a| a.name());
    let ids: Vec<String> = apps
        .iter()
        .map(|a| format!("app_{}", a.name().to_lowercase()))
        .collect();
    let cells: Vec<(Icon, &str, &str, Ev)> = apps
        .iter()
        .zip(&ids)
        .map(|(a, id)| (a.icon(), a.name(), id.as_str(), Ev::Launch(*a)))
        .collect();
    b.grid(&cells, 4);
}
