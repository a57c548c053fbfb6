//! Task templates: clock.

use crate::emulator::sim::tasks::Template;

pub const TEMPLATES: &[Template] = &[];
