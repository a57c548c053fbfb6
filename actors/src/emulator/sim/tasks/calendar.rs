//! Task templates: calendar.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
