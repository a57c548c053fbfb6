//! Task templates: expenses.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
