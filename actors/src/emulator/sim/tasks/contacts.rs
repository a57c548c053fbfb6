//! Task templates: contacts.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
