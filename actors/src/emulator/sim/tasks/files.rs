//! Task templates: files.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
