//! Task templates: cross_app.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
