//! The weight-free screenshot encoder (ψ), the default; CLIP / SigLIP towers are in
//! [`super::vision`].

use image::RgbaImage;

use super::{l2_normalize, ImageEncoder, MemoryError};

/// Columns of the working grid every screenshot is averaged down to.
const GRID_W: usize = 36;
/// Rows of the working grid (a phone screen is about 2.2 times taller than wide).
const GRID_H: usize = 80;
/// Grid cells per side of one thumbnail cell.
const THUMB_POOL: usize = 4;
const THUMB_W: usize = GRID_W / THUMB_POOL;
const THUMB_H: usize = GRID_H / THUMB_POOL;
/// Colour histogram: 4 levels per channel.
const COLOUR_BINS: usize = 64;
/// Edge orientations over [0, π), and the spatial cells that keep one histogram each.
const EDGE_BINS: usize = 8;
const EDGE_CELLS_W: usize = 3;
const EDGE_CELLS_H: usize = 4;
/// Every n-th pixel of every n-th row is read: text strokes need not be seen, layout must.
const SAMPLE_STRIDE: u32 = 2;

/// The weight-free screenshot embedding, deterministic and resolution-independent.
///
/// A screenshot is averaged onto a 36 x 80 grid (sampling every second pixel), from which three
/// blocks are built and concatenated:
/// 1. layout and colour: a 9 x 20 RGB thumbnail (540 values), each channel mean-centred;
/// 2. palette: a 64-bin (4 x 4 x 4) colour histogram of the sampled pixels, square-rooted
///    (Hellinger) so a dominant background does not swamp accents, mean-centred;
/// 3. structure: 8-bin edge-orientation histograms (Sobel on the grey grid, weighted by
///    magnitude) in 3 x 4 spatial cells, square-rooted, mean-centred.
///
/// Each block is L2-normalised and weighted, and the whole vector L2-normalised again, so the
/// dot product is a weighted mean of the blocks' correlations. The same screen after a small
/// change (a toast, a toggled switch, another scroll position or layout jitter) stays close;
/// another app's screen, with its own colours and layout, falls away. It sees no text: two
/// screens of one app that differ only in their words look alike.
#[derive(Clone, Debug, Default)]
pub struct ScreenDescriptorEncoder;

impl ScreenDescriptorEncoder {
    const W_THUMB: f32 = 1.0;
    const W_COLOUR: f32 = 0.8;
    const W_EDGES: f32 = 0.8;
    /// Length of the descriptor.
    pub const DIM: usize =
        THUMB_W * THUMB_H * 3 + COLOUR_BINS + EDGE_CELLS_W * EDGE_CELLS_H * EDGE_BINS;

    pub fn new() -> ScreenDescriptorEncoder {
        ScreenDescriptorEncoder
    }

    /// One screenshot's descriptor.
    pub fn encode(&self, img: &RgbaImage) -> Vec<f32> {
        let (w, h) = img.dimensions();
        let mut sums = vec![[0.0f32; 3]; GRID_W * GRID_H];
        let mut counts = vec![0u32; GRID_W * GRID_H];
        let mut colour = [0.0f32; COLOUR_BINS];
        for y in (0..h).step_by(SAMPLE_STRIDE as usize) {
            let gy = (y as usize * GRID_H) / h as usize;
            for x in (0..w).step_by(SAMPLE_STRIDE as usize) {
                let gx = (x as usize * GRID_W) / w as usize;
                let p = img.get_pixel(x, y).0;
                let cell = gy * GRID_W + gx;
                for (sum, &v) in sums[cell].iter_mut().zip(&p[..3]) {
                    *sum += f32::from(v);
                }
                counts[cell] += 1;
                let bin = usize::from(p[0] >> 6) * 16
                    + usize::from(p[1] >> 6) * 4
                    + usize::from(p[2] >> 6);
                colour[bin] += 1.0;
            }
        }
        // Mean colour per grid cell in [0, 1]; a cell no sample hit (tiny images) is black.
        let grid: Vec<[f32; 3]> = sums
            .iter()
            .zip(&counts)
            .map(|(s, &n)| {
                let n = n.max(1) as f32 * 255.0;
                [s[0] / n, s[1] / n, s[2] / n]
            })
            .collect();

        let mut thumb = vec![0.0f32; THUMB_W * THUMB_H * 3];
        for ty in 0..THUMB_H {
            for tx in 0..THUMB_W {
                for gy in ty * THUMB_POOL..(ty + 1) * THUMB_POOL {
                    for gx in tx * THUMB_POOL..(tx + 1) * THUMB_POOL {
                        let g = grid[gy * GRID_W + gx];
                        for (c, &v) in g.iter().enumerate() {
                            thumb[(c * THUMB_H + ty) * THUMB_W + tx] += v;
                        }
                    }
                }
            }
        }
        for channel in thumb.chunks_mut(THUMB_W * THUMB_H) {
            centre(channel);
        }
        l2_normalize(&mut thumb);

        let mut colour: Vec<f32> = colour.iter().map(|n| n.sqrt()).collect();
        centre(&mut colour);
        l2_normalize(&mut colour);

        let mut edges = edge_histograms(&grid);
        edges.iter_mut().for_each(|e| *e = e.sqrt());
        centre(&mut edges);
        l2_normalize(&mut edges);

        let mut v = Vec::with_capacity(Self::DIM);
        v.extend(thumb.iter().map(|x| x * Self::W_THUMB));
        v.extend(colour.iter().map(|x| x * Self::W_COLOUR));
        v.extend(edges.iter().map(|x| x * Self::W_EDGES));
        l2_normalize(&mut v);
        v
    }
}

/// Subtracts the mean, so a block's dot product is a correlation, not shared brightness.
fn centre(v: &mut [f32]) {
    let mean = v.iter().sum::<f32>() / v.len().max(1) as f32;
    v.iter_mut().for_each(|x| *x -= mean);
}

/// Magnitude-weighted Sobel orientation histograms of the grey grid, per spatial cell.
fn edge_histograms(grid: &[[f32; 3]]) -> Vec<f32> {
    let grey: Vec<f32> = grid
        .iter()
        .map(|c| 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2])
        .collect();
    let at = |x: usize, y: usize| grey[y * GRID_W + x];
    let mut hist = vec![0.0f32; EDGE_CELLS_W * EDGE_CELLS_H * EDGE_BINS];
    for y in 1..GRID_H - 1 {
        for x in 1..GRID_W - 1 {
            let gx = (at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x - 1, y) + at(x - 1, y + 1));
            let gy = (at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x, y - 1) + at(x + 1, y - 1));
            let mag = (gx * gx + gy * gy).sqrt();
            if mag < 1e-4 {
                continue;
            }
            // Unsigned orientation: dark-on-light and light-on-dark edges count alike.
            let angle = gy.atan2(gx).rem_euclid(std::f32::consts::PI);
            let bin =
                ((angle / std::f32::consts::PI * EDGE_BINS as f32) as usize).min(EDGE_BINS - 1);
            let cell = (y * EDGE_CELLS_H / GRID_H) * EDGE_CELLS_W + x * EDGE_CELLS_W / GRID_W;
            hist[cell * EDGE_BINS + bin] += mag;
        }
    }
    hist
}

impl ImageEncoder for ScreenDescriptorEncoder {
    fn dim(&self) -> usize {
        Self::DIM
    }

    fn encode_batch(&self, images: &[&RgbaImage]) -> Result<Vec<Vec<f32>>, MemoryError> {
        Ok(images.iter().map(|img| self.encode(img)).collect())
    }

    fn name(&self) -> &str {
        "screen-descriptor-v1"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::Action;
    use crate::emulator::env::Env;
    use crate::emulator::sim::apps::App;
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::memory::encoders::dot;

    /// A settled screen of `app` in the world of `template`'s instance `index`.
    fn app_screen(world: &mut SimWorld, template: &str, index: u32, app: App) -> RgbaImage {
        let t = tasks::find(template).expect("template exists");
        world.reset(&tasks::instance(t, 7, index)).expect("reset");
        world
            .step(&Action::OpenApp {
                app: app.name().to_string(),
            })
            .expect("open app");
        // Let a slow screen settle and a permission dialog show, as a real visit would.
        world.step(&Action::Wait).expect("wait");
        world.step(&Action::Wait).expect("wait");
        world.render().expect("render")
    }

    #[test]
    fn descriptor_ranks_the_same_app_above_other_apps() {
        let enc = ScreenDescriptorEncoder::new();
        let mut world = SimWorld::new(SimConfig::default());
        let names: Vec<&str> = tasks::all().iter().map(|t| t.name).collect();
        // Two different worlds (data, jitter, pop-ups) per app.
        let (ta, tb) = (names[0], names[names.len() / 2]);
        let mut shots = Vec::new();
        for app in App::ALL {
            shots.push((app, app_screen(&mut world, ta, 0, app)));
            shots.push((app, app_screen(&mut world, tb, 1, app)));
        }
        let imgs: Vec<&RgbaImage> = shots.iter().map(|(_, i)| i).collect();
        let v = enc.encode_batch(&imgs).expect("encode");
        assert_eq!(v[0].len(), enc.dim());
        let (mut wins, mut total) = (0, 0);
        let (mut same_sum, mut other_sum, mut other_n) = (0.0, 0.0, 0);
        for i in 0..v.len() {
            let twin = i ^ 1;
            let s_same = dot(&v[i], &v[twin]);
            same_sum += s_same;
            for j in 0..v.len() {
                if shots[j].0 == shots[i].0 {
                    continue;
                }
                let s_other = dot(&v[i], &v[j]);
                other_sum += s_other;
                other_n += 1;
                total += 1;
                if s_same > s_other {
                    wins += 1;
                }
            }
        }
        let rate = wins as f64 / total as f64;
        println!(
            "descriptor: same-app other-world mean {:.3}, other-app mean {:.3}, ranked first {wins}/{total} ({rate:.3})",
            same_sum / v.len() as f32,
            other_sum / other_n as f32
        );
        assert!(
            rate >= 0.9,
            "same app ranked above another app only {rate:.3} of the time"
        );
    }

    /// The screen before and after one small change: toggling the first switch of Settings,
    /// or scrolling a list down a page in the other apps.
    fn small_change(
        world: &mut SimWorld,
        template: &str,
        index: u32,
        app: App,
    ) -> Option<(RgbaImage, RgbaImage)> {
        let before = app_screen(world, template, index, app);
        let (w, h) = (world.config().width as f32, world.config().height as f32);
        let action = if app == App::Settings {
            let tree = world.ui_tree().expect("tree");
            let switch = tree.iter().find(|e| e.class == "android.widget.Switch")?;
            let b = switch.bounds;
            Action::Click {
                x: (b.left + b.right) as f32 / 2.0 / w,
                y: (b.top + b.bottom) as f32 / 2.0 / h,
            }
        } else {
            Action::Scroll {
                direction: crate::action::ScrollDirection::Down,
                at: None,
                from: None,
                to: None,
            }
        };
        world.step(&action).expect("step");
        world.step(&Action::Wait).expect("wait");
        let after = world.render().expect("render");
        (before != after).then_some((before, after))
    }

    /// A toast drawn over the screen, as Android shows one: a dark pill above the bottom edge.
    fn with_toast(img: &RgbaImage) -> RgbaImage {
        let mut out = img.clone();
        let (w, h) = out.dimensions();
        let (x0, x1, y0, y1) = (w / 5, w - w / 5, h - h / 6, h - h / 6 + h / 25);
        for y in y0..y1 {
            for x in x0..x1 {
                // Light stripes stand in for the message text.
                let text = (y - y0) % 12 < 5 && (x - x0) % 9 < 6 && y > y0 + h / 100;
                let c = if text { 235 } else { 50 };
                out.put_pixel(x, y, image::Rgba([c, c, c, 255]));
            }
        }
        out
    }

    /// The content below the status bar moved up by `dy` pixels, as a short scroll would.
    fn scrolled(img: &RgbaImage, dy: u32) -> RgbaImage {
        let (w, h) = img.dimensions();
        let (row, top) = (w as usize * 4, (h / 30) as usize);
        let mut out = img.clone();
        let buf: &mut [u8] = &mut out;
        buf.copy_within((top + dy as usize) * row..h as usize * row, top * row);
        out
    }

    #[test]
    fn descriptor_keeps_a_slightly_changed_screen_closest() {
        let enc = ScreenDescriptorEncoder::new();
        // No random pop-ups or permission dialogs: the one change is the one made here.
        let mut cfg = SimConfig::default();
        cfg.realism.popup_rate = 0.0;
        cfg.realism.permission_rate = 0.0;
        let mut world = SimWorld::new(cfg);
        let names: Vec<&str> = tasks::all().iter().map(|t| t.name).collect();
        let (mut wins, mut pair_total, mut firsts, mut total, mut stepped) = (0, 0, 0, 0, 0);
        let (mut same_min, mut other_max) = (1.0f32, -1.0f32);
        for (k, template) in names.iter().step_by(names.len() / 3).take(3).enumerate() {
            let index = k as u32;
            let screens: Vec<(App, RgbaImage)> = App::ALL
                .iter()
                .map(|&a| (a, app_screen(&mut world, template, index, a)))
                .collect();
            for (app, before) in &screens {
                let mut changed = vec![with_toast(before), scrolled(before, before.height() / 24)];
                if let Some((b, after)) = small_change(&mut world, template, index, *app) {
                    if &b == before {
                        changed.push(after);
                        stepped += 1;
                    }
                }
                let mut batch = vec![before];
                batch.extend(changed.iter());
                let first_other = batch.len();
                batch.extend(screens.iter().filter(|(a, _)| a != app).map(|(_, i)| i));
                let v = enc.encode_batch(&batch).expect("encode");
                let others: Vec<f32> = v[first_other..].iter().map(|o| dot(&v[0], o)).collect();
                let best_other = others.iter().copied().fold(-1.0f32, f32::max);
                other_max = other_max.max(best_other);
                for c in &v[1..first_other] {
                    let same = dot(&v[0], c);
                    same_min = same_min.min(same);
                    total += 1;
                    if same > best_other {
                        firsts += 1;
                    }
                    pair_total += others.len();
                    wins += others.iter().filter(|&&o| same > o).count();
                }
            }
        }
        let rate = wins as f64 / pair_total as f64;
        println!(
            "descriptor: {total} changed screens ({stepped} by a real step), min changed-vs-original {same_min:.3}, max original-vs-other-app {other_max:.3}; changed above another app {wins}/{pair_total} ({rate:.3}), above every other app {firsts}/{total}"
        );
        assert!(total >= 48);
        // Measured 0.806: a toast (a dark pill ~2.5% of the screen) or a 100-pixel scroll moves
        // a list screen below the look-alike list apps (Contacts, Messages, Calendar and
        // Expenses share a layout, ~0.85-0.90 apart). The floor guards against regressions; a
        // better descriptor should raise it.
        assert!(
            rate >= 0.75,
            "a changed screen ranked above another app only {rate:.3} of the time"
        );
    }
}
