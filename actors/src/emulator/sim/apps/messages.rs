//! Messages (skeleton until the app lands).

use crate::emulator::sim::apps::World;
use crate::emulator::sim::ui::ScreenBuilder;

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    Main,
}

impl Page {
    pub fn root() -> Page {
        Page::Main
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {}

pub fn build(_page: &Page, _w: &World, b: &mut ScreenBuilder<'_>) {
    b.app_bar("Messages", false, &[]);
}

pub fn handle(e: Ev, _w: &mut World) {
    match e {}
}
