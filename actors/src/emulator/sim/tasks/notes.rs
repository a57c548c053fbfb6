//! Task templates: notes.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
