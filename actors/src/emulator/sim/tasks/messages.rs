//! Task templates: messages.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
