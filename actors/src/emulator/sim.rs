//! SimWorld: a deterministic, seeded Android phone that runs anywhere.
//!
//! Eight apps of the kinds AndroidWorld uses ([`apps`]), a launcher and app drawer, a status
//! bar, an Android-like back stack, a soft keyboard that takes focus and covers the lower part
//! of the screen, scrolling lists, dialogs and permission prompts. Screens are rendered as real
//! images ([`render`]) from the same widgets that make the UI tree ([`ui`]), so the tree says
//! exactly what is drawn. Tasks ([`tasks`]) follow AndroidWorld's contract.
//!
//! Realism knobs ([`apps::Realism`], all seeded per instance): screens that take time to settle
//! (a tap before then misses), layout jitter between instances, random system pop-ups, and
//! permission prompts on first launch.
//!
//! The same (task instance, action sequence) always gives the same screens, byte for byte.

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::action::{Action, Point, ScrollDirection};
use crate::emulator::env::{EmulatorError, Env, StepOutcome, TaskJudge};
use crate::observation::{Observation, Screenshot, UiElement};
use crate::task::{splitmix64, StateProbe, TaskInstance, Verdict};

pub mod apps;
pub mod content;
pub mod oracle;
pub mod render;
pub mod state;
pub mod system;
pub mod tasks;

use apps::ui::{Handler, Jitter, Screen};
use apps::{App, Realism, Route, World};
use render::Painter;
use tasks::SimTask;

/// Milliseconds an ordinary action takes on the device.
pub const ACTION_MS: u64 = 350;
/// Milliseconds a `wait` lets pass.
pub const WAIT_MS: u64 = 1_000;

/// How a SimWorld device is built.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    pub width: u32,
    pub height: u32,
    pub realism: Realism,
}

impl Default for SimConfig {
    fn default() -> SimConfig {
        SimConfig {
            width: 1080,
            height: 2400,
            realism: Realism::default(),
        }
    }
}

struct Episode {
    task: TaskInstance,
    sim: SimTask,
    world: World,
    steps: u32,
    done: bool,
}

/// The SimWorld environment.
pub struct SimWorld {
    cfg: SimConfig,
    painter: Painter,
    episode: Option<Episode>,
    /// The composed current screen, until the next step changes it.
    screen: Option<Arc<Screen>>,
    /// The last screenshots handed out: one its holders have all dropped is drawn over again.
    shots: Vec<Screenshot>,
}

/// How many handed-out screenshots SimWorld watches for reuse: the one being acted on and the
/// one before it, which a worker drops as it renders the next.
const RECYCLED_SHOTS: usize = 2;

impl SimWorld {
    pub fn new(cfg: SimConfig) -> SimWorld {
        SimWorld {
            cfg,
            painter: Painter::new(),
            episode: None,
            screen: None,
            shots: Vec::new(),
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The task being played.
    pub fn task(&self) -> Option<(&TaskInstance, &SimTask)> {
        self.episode.as_ref().map(|e| (&e.task, &e.sim))
    }

    /// The device (for tests and tools).
    pub fn world(&self) -> Option<&World> {
        self.episode.as_ref().map(|e| &e.world)
    }

    /// The device, to change it from outside an action (the simulated adb device's `settings
    /// put`, `pm clear`, snapshot loads); the next screen is composed afresh.
    pub fn world_mut(&mut self) -> Option<&mut World> {
        self.screen = None;
        self.episode.as_mut().map(|e| &mut e.world)
    }

    /// Builds the initial device and the task for an instance (deterministic in its seed).
    pub fn build_world(
        cfg: &SimConfig,
        instance: &TaskInstance,
    ) -> Result<(World, SimTask), EmulatorError> {
        let template = tasks::find(&instance.template)
            .ok_or_else(|| EmulatorError::UnknownTask(instance.template.clone()))?;
        let (data, sim) = tasks::generate(template, instance.seed, &cfg.realism);
        let mut layout = ChaCha8Rng::seed_from_u64(splitmix64(instance.seed ^ 0x1a_e0));
        let jitter = if cfg.realism.jitter {
            content::jitter(&mut layout)
        } else {
            Jitter::default()
        };
        let home_apps = content::home_layout(&mut layout);
        let world = World {
            data,
            ui: apps::UiState::default(),
            jitter,
            home_apps,
            realism: cfg.realism.clone(),
            rng: ChaCha8Rng::seed_from_u64(splitmix64(instance.seed ^ 0x005e_771e)),
        };
        Ok((world, sim))
    }

    fn episode(&self) -> Result<&Episode, EmulatorError> {
        self.episode.as_ref().ok_or(EmulatorError::NotReset)
    }

    fn current_screen(&mut self) -> Result<Arc<Screen>, EmulatorError> {
        if let Some(s) = &self.screen {
            return Ok(s.clone());
        }
        let ep = self.episode.as_ref().ok_or(EmulatorError::NotReset)?;
        let screen = Arc::new(system::compose(
            &ep.world,
            &self.painter,
            self.cfg.width,
            self.cfg.height,
        ));
        self.screen = Some(screen.clone());
        Ok(screen)
    }

    /// The composed current screen (display list and widgets), for tests and tools.
    pub fn screen(&mut self) -> Result<Arc<Screen>, EmulatorError> {
        self.current_screen()
    }

    /// The UI tree without rendering (the oracle and fast tests read only this).
    pub fn ui_tree(&mut self) -> Result<Vec<UiElement>, EmulatorError> {
        Ok(self
            .current_screen()?
            .widgets
            .iter()
            .map(|w| w.element.clone())
            .collect())
    }

    /// The pixels of a handed-out screenshot no one holds any more, if there is one.
    fn free_buffer(&mut self) -> Vec<u8> {
        let Some(i) = self
            .shots
            .iter()
            .position(|s| Arc::strong_count(s) == 1 && Arc::weak_count(s) == 0)
        else {
            return Vec::new();
        };
        Arc::try_unwrap(self.shots.remove(i)).map_or_else(|_| Vec::new(), |img| img.into_raw())
    }

    /// Renders the current screen.
    pub fn render(&mut self) -> Result<image::RgbaImage, EmulatorError> {
        let screen = self.current_screen()?;
        Ok(self.painter.render(
            self.cfg.width,
            self.cfg.height,
            screen.background,
            &screen.cmds,
        ))
    }

    fn apply(&mut self, action: &Action, screen: &Screen) -> bool {
        let (w, h) = (self.cfg.width, self.cfg.height);
        let Some(ep) = self.episode.as_mut() else {
            return false;
        };
        let world = &mut ep.world;
        let settled = world.settled();
        let hit = |p: Point, long: bool| -> Option<(Handler, UiElement)> {
            let (px, py) = p.to_pixels(w, h);
            let (px, py) = (px as i32, py as i32);
            screen.widgets.iter().rev().find_map(|wd| {
                if !wd.element.bounds.contains(px, py) || !wd.element.enabled {
                    return None;
                }
                if long {
                    wd.on_long_press
                        .clone()
                        .map(|e| (Handler::Ev(e), wd.element.clone()))
                } else {
                    wd.on_click.clone().map(|hd| (hd, wd.element.clone()))
                }
            })
        };
        match action {
            Action::Click { x, y } | Action::LongPress { x, y } => {
                if !settled {
                    return false;
                }
                let long = matches!(action, Action::LongPress { .. });
                match hit(Point::new(*x, *y), long) {
                    Some((Handler::Ev(ev), _)) => {
                        world.handle(ev);
                        true
                    }
                    Some((Handler::Slider(target), el)) => {
                        let (px, _) = Point::new(*x, *y).to_pixels(w, h);
                        let b = el.bounds;
                        let frac = (px as f32 - b.left as f32) / b.width().max(1) as f32;
                        // Taps within the end zones snap to the extremes, as a thumb would.
                        let value = if frac <= 0.03 {
                            0
                        } else if frac >= 0.97 {
                            100
                        } else {
                            (frac * 100.0).round() as u8
                        };
                        world.set_slider(target, value);
                        true
                    }
                    None => false,
                }
            }
            Action::Scroll {
                direction,
                at,
                from,
                ..
            } => {
                if !settled || world.ui.dialog.is_some() {
                    return false;
                }
                let Some(info) = &screen.scroll else {
                    return false;
                };
                if let Some(p) = at.or(*from) {
                    let (px, py) = p.to_pixels(w, h);
                    if !info.viewport.contains(px as i32, py as i32) {
                        return false;
                    }
                }
                let page = info.visible.saturating_sub(1).max(1);
                let first = match direction {
                    ScrollDirection::Down => (info.first + page).min(info.max_first),
                    ScrollDirection::Up => info.first.saturating_sub(page),
                    ScrollDirection::Left | ScrollDirection::Right => info.first,
                };
                world.ui.scroll.insert(info.key.clone(), first);
                first != info.first
            }
            Action::OpenApp { app } => match App::find(app) {
                Some(app) => {
                    world.launch(app);
                    true
                }
                None => false,
            },
            Action::InputText { text } => settled && world.type_text(text),
            Action::NavigateHome => {
                world.go_home();
                true
            }
            Action::NavigateBack => {
                world.back();
                true
            }
            Action::Wait => true,
            Action::Complete { .. } | Action::Impossible => {
                ep.done = true;
                true
            }
        }
    }
}

impl SimWorld {
    /// Resets to a task without rendering the first screen (for tree-only drivers).
    /// The sub-goals of the episode's task (`None` before a reset).
    pub fn subgoals(&self) -> Option<&[tasks::SubGoal]> {
        self.episode.as_ref().map(|ep| ep.sim.subgoals.as_slice())
    }

    pub fn reset_without_render(&mut self, task: &TaskInstance) -> Result<(), EmulatorError> {
        let (world, sim) = SimWorld::build_world(&self.cfg, task)?;
        self.episode = Some(Episode {
            task: task.clone(),
            sim,
            world,
            steps: 0,
            done: false,
        });
        self.screen = None;
        Ok(())
    }
}

impl Env for SimWorld {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        self.reset_without_render(task)?;
        self.observe()
    }

    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        let screen = self.current_screen()?;
        let buffer = self.free_buffer();
        let image = self.painter.render_into(
            buffer,
            self.cfg.width,
            self.cfg.height,
            screen.background,
            &screen.cmds,
        );
        let screenshot = Arc::new(image);
        self.shots.push(screenshot.clone());
        if self.shots.len() > RECYCLED_SHOTS {
            self.shots.remove(0);
        }
        let ep = self.episode()?;
        Ok(Observation {
            screenshot,
            ui: Some(Arc::new(
                screen.widgets.iter().map(|w| w.element.clone()).collect(),
            )),
            foreground: ep.world.ui.foreground().map(|a| a.package().to_string()),
            time_ms: ep.world.ui.now_ms,
        })
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        if self.episode()?.done {
            return Err(EmulatorError::EpisodeOver);
        }
        let screen = self.current_screen()?;
        let before = {
            let ui = &self.episode()?.world.ui;
            (ui.top().key(), ui.stack.len())
        };
        let effective = self.apply(action, &screen);
        let ep = self.episode.as_mut().ok_or(EmulatorError::NotReset)?;
        let elapsed = match action {
            Action::Wait => WAIT_MS,
            Action::InputText { text } => ACTION_MS + 15 * text.chars().count() as u64,
            _ => ACTION_MS,
        };
        let world = &mut ep.world;
        world.ui.now_ms += elapsed;
        if world
            .ui
            .toast
            .as_ref()
            .is_some_and(|(_, until)| *until <= world.ui.now_ms)
        {
            world.ui.toast = None;
        }
        let after = (world.ui.top().key(), world.ui.stack.len());
        if effective && after != before && !matches!(world.ui.top(), Route::Home) {
            world.after_transition();
        }
        if !ep.done {
            world.maybe_popup();
        }
        ep.steps += 1;
        if ep.steps >= ep.task.step_budget {
            ep.done = true;
        }
        self.screen = None;
        Ok(StepOutcome {
            effective,
            done: ep.done,
            elapsed_ms: elapsed,
        })
    }

    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        let tree = self.ui_tree()?;
        let ep = self.episode()?;
        Ok(system::probe(&ep.world, &tree))
    }

    fn close(&mut self) -> Result<(), EmulatorError> {
        self.episode = None;
        self.screen = None;
        self.shots.clear();
        Ok(())
    }
}

impl TaskJudge for SimWorld {
    fn judge(
        &self,
        task: &TaskInstance,
        before: &StateProbe,
        after: &StateProbe,
        answer: Option<&str>,
    ) -> Result<Verdict, EmulatorError> {
        match &self.episode {
            Some(ep) if ep.task == *task => Ok((ep.sim.check)(before, after, answer)),
            _ => {
                let (_, sim) = SimWorld::build_world(&self.cfg, task)?;
                Ok((sim.check)(before, after, answer))
            }
        }
    }
}
