//! The SimWorld screen painter: rasterises a screen's display list ([`DrawCmd`]s) into an RGBA
//! image, the screenshot an agent sees after every simulated step.
//!
//! Rendering is deterministic (the same display list always gives byte-identical pixels) and
//! fast: all per-pixel work happens inside tiny-skia, which the workspace compiles optimised even
//! in debug builds. Text uses the embedded DejaVu Sans fonts, parsed once per process; each
//! glyph is rasterised once by fontdue into a small pixmap of its colour (coverage as alpha),
//! cached per painter, and composited at a whole-pixel position.

use std::collections::HashMap;
use std::f32::consts::{FRAC_PI_2, PI};
use std::sync::{Arc, Mutex, OnceLock};

mod icons;

use icons::draw_icon;
use tiny_skia::{
    FillRule, IntSize, Mask, MaskType, Paint, Path, PathBuilder, Pixmap, PixmapMut, PixmapPaint,
    Rect, Shader, Stroke, Transform,
};

/// An opaque sRGB colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Color(pub u8, pub u8, pub u8);

impl Color {
    fn to_skia(self) -> tiny_skia::Color {
        tiny_skia::Color::from_rgba8(self.0, self.1, self.2, 255)
    }
}

/// A rectangle in pixel coordinates (f32, top-left origin).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RectF {
    /// Left edge.
    pub x: f32,
    /// Top edge.
    pub y: f32,
    /// Width.
    pub w: f32,
    /// Height.
    pub h: f32,
}

impl RectF {
    fn to_skia(self) -> Option<Rect> {
        Rect::from_xywh(self.x, self.y, self.w, self.h)
    }
}

/// The vector icons a screen can show; each is drawn from a few strokes and fills on a 24-unit
/// grid scaled into the icon's rectangle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[allow(missing_docs)]
pub enum Icon {
    Back,
    Plus,
    Search,
    Trash,
    Gear,
    Check,
    Close,
    Menu,
    More,
    Send,
    Edit,
    Folder,
    File,
    Clock,
    Alarm,
    Timer,
    Stopwatch,
    Calendar,
    Person,
    Message,
    Note,
    Wallet,
    Wifi,
    Bluetooth,
    Sun,
    Moon,
    Bell,
    Lock,
    Share,
    ChevronRight,
    Home,
    Grid,
    Battery,
    Signal,
    Star,
}

impl Icon {
    /// Every icon, in declaration order.
    pub const ALL: [Icon; 35] = [
        Icon::Back,
        Icon::Plus,
        Icon::Search,
        Icon::Trash,
        Icon::Gear,
        Icon::Check,
        Icon::Close,
        Icon::Menu,
        Icon::More,
        Icon::Send,
        Icon::Edit,
        Icon::Folder,
        Icon::File,
        Icon::Clock,
        Icon::Alarm,
        Icon::Timer,
        Icon::Stopwatch,
        Icon::Calendar,
        Icon::Person,
        Icon::Message,
        Icon::Note,
        Icon::Wallet,
        Icon::Wifi,
        Icon::Bluetooth,
        Icon::Sun,
        Icon::Moon,
        Icon::Bell,
        Icon::Lock,
        Icon::Share,
        Icon::ChevronRight,
        Icon::Home,
        Icon::Grid,
        Icon::Battery,
        Icon::Signal,
        Icon::Star,
    ];
}

/// One drawing command of a screen's display list.
#[derive(Clone, Debug, PartialEq)]
pub enum DrawCmd {
    /// Filled rectangle, optionally with rounded corners (radius in px, 0 = square).
    Fill {
        /// Area to fill.
        rect: RectF,
        /// Fill colour.
        color: Color,
        /// Corner radius in px, clamped to half the shorter side.
        radius: f32,
    },
    /// Rectangle outline of the given stroke width, drawn inside `rect`.
    Stroke {
        /// Outer edge of the outline.
        rect: RectF,
        /// Stroke colour.
        color: Color,
        /// Outer corner radius in px.
        radius: f32,
        /// Stroke width in px.
        width: f32,
    },
    /// Filled circle.
    Circle {
        /// Centre x.
        cx: f32,
        /// Centre y.
        cy: f32,
        /// Radius.
        r: f32,
        /// Fill colour.
        color: Color,
    },
    /// One line of text. (x, y) is the TOP-LEFT of the line box; the line box height is
    /// `Painter::line_height(size)`; every inked pixel of the glyphs falls inside
    /// [x, x + measure(text)] x [y, y + line_height(size)]. If `max_width` is Some(w) and the
    /// text is wider, it is truncated with a trailing "…" so it fits in w.
    Text {
        /// Left edge of the line box.
        x: f32,
        /// Top edge of the line box.
        y: f32,
        /// Font size in px (em size).
        size: f32,
        /// Text colour.
        color: Color,
        /// Use the bold face.
        bold: bool,
        /// The text; control characters are ignored.
        text: String,
        /// Truncate with "…" to fit this width.
        max_width: Option<f32>,
    },
    /// A simple vector icon drawn inside `rect` (centred, square, as large as fits).
    Icon {
        /// Area the icon is fitted into.
        rect: RectF,
        /// Which icon.
        icon: Icon,
        /// Ink colour.
        color: Color,
    },
}

/// Font sizes are quantised to this many steps per pixel, so measuring and drawing agree and
/// the glyph cache stays small.
const SIZE_STEPS: f32 = 4.0;
/// Largest font size honoured, in px; larger sizes are clamped.
const MAX_FONT_PX: f32 = 512.0;
/// The glyph cache is dropped wholesale when it grows past this many entries.
const GLYPH_CACHE_LIMIT: usize = 8192;
/// Upper bound on the bytes of line coverage masks the process keeps (both generations).
const LINE_CACHE_BYTES: usize = 32 << 20;
/// The character appended to truncated text.
const ELLIPSIS: char = '…';

struct Fonts {
    regular: fontdue::Font,
    bold: fontdue::Font,
}

/// DejaVu Sans, the font every SimWorld screen (and segactl's plots) draw text with.
pub static REGULAR_TTF: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/assets/fonts/DejaVuSans.ttf"
));
static BOLD_TTF: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/assets/fonts/DejaVuSans-Bold.ttf"
));

fn fonts() -> &'static Fonts {
    static FONTS: OnceLock<Fonts> = OnceLock::new();
    FONTS.get_or_init(|| {
        let parse = |bytes: &'static [u8]| {
            fontdue::Font::from_bytes(bytes, fontdue::FontSettings::default())
                .expect("the embedded DejaVu fonts are valid TrueType files")
        };
        Fonts {
            regular: parse(REGULAR_TTF),
            bold: parse(BOLD_TTF),
        }
    })
}

impl Fonts {
    fn face(&self, bold: bool) -> &fontdue::Font {
        if bold {
            &self.bold
        } else {
            &self.regular
        }
    }
}

/// A font size snapped to the quantisation grid; `0` means "draw nothing".
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct SizeQ(u16);

impl SizeQ {
    fn new(size: f32) -> SizeQ {
        // `as` saturates and maps NaN to 0, so any input gives a valid step count.
        SizeQ((size.min(MAX_FONT_PX) * SIZE_STEPS).round() as u16)
    }

    fn px(self) -> f32 {
        f32::from(self.0) / SIZE_STEPS
    }
}

/// Calls `visit(ch, pen_x)` for every drawable character, with the pen offset from the line's
/// start, and returns the line's total advance. Measuring and drawing both go through here.
fn lay_out(text: &str, size: SizeQ, bold: bool, mut visit: impl FnMut(char, f32)) -> f32 {
    if size.0 == 0 {
        return 0.0;
    }
    let font = fonts().face(bold);
    let px = size.px();
    let mut pen = 0.0_f32;
    let mut prev: Option<char> = None;
    for ch in text.chars().filter(|c| !c.is_control()) {
        if let Some(p) = prev {
            // Kerning never pulls a glyph back past its predecessor's origin, which keeps
            // `measure` monotone under appending.
            let kern = font.horizontal_kern(p, ch, px).unwrap_or(0.0);
            pen = (pen + kern).max(0.0);
        }
        visit(ch, pen);
        pen += font.metrics(ch, px).advance_width.max(0.0);
        prev = Some(ch);
    }
    pen
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct GlyphKey {
    ch: char,
    size: SizeQ,
    bold: bool,
}

/// A rasterised glyph: a pixmap whose alpha is the glyph's coverage, plus its offset from the
/// pen position on the baseline.
struct Glyph {
    pixmap: Pixmap,
    left: i32,
    top: i32,
}

fn rasterize_glyph(key: GlyphKey) -> Option<Glyph> {
    let (metrics, coverage) = fonts().face(key.bold).rasterize(key.ch, key.size.px());
    let (w, h) = (
        u32::try_from(metrics.width).ok()?,
        u32::try_from(metrics.height).ok()?,
    );
    let mask = Mask::from_vec(coverage, IntSize::from_wh(w, h)?)?;
    let mut pixmap = Pixmap::new(w, h)?;
    // Painting through the coverage mask turns it into a pixmap without a per-pixel loop here.
    pixmap.fill_rect(
        Rect::from_xywh(0.0, 0.0, w as f32, h as f32)?,
        &solid(Color(0, 0, 0)),
        Transform::identity(),
        Some(&mask),
    );
    Some(Glyph {
        pixmap,
        left: metrics.xmin,
        top: -(metrics.ymin + i32::try_from(h).ok()?),
    })
}

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct LineKey {
    text: String,
    size: SizeQ,
    bold: bool,
}

/// The coverage of a whole laid-out line, colour-independent: `mask` spans the union of the
/// glyph bitmaps, offset by (`left`, `top`) from the line's origin pixel on the baseline.
struct LineInk {
    mask: Mask,
    left: i32,
    top: i32,
    advance: f32,
}

impl LineInk {
    fn bytes(&self) -> usize {
        self.mask.data().len()
    }
}

/// Lays out and composites a line's glyphs into one coverage mask. Runs once per distinct
/// line; the compositing uses tiny-skia's (slow, high-precision) pattern pipeline, which is
/// why lines rather than glyphs are what each frame draws.
fn build_line(glyphs: &mut HashMap<GlyphKey, Option<Glyph>>, key: &LineKey) -> Option<LineInk> {
    let mut placed = Vec::new();
    let advance = lay_out(&key.text, key.size, key.bold, |ch, pen| {
        placed.push((ch, pen.round() as i32));
    });
    let mut bounds: Option<(i32, i32, i32, i32)> = None;
    for &(ch, pen) in &placed {
        let gk = GlyphKey {
            ch,
            size: key.size,
            bold: key.bold,
        };
        let Some(g) = glyphs.entry(gk).or_insert_with(|| rasterize_glyph(gk)) else {
            continue;
        };
        let (l, t) = (pen + g.left, g.top);
        let (r, b) = (l + g.pixmap.width() as i32, t + g.pixmap.height() as i32);
        bounds = Some(match bounds {
            None => (l, t, r, b),
            Some((l0, t0, r0, b0)) => (l0.min(l), t0.min(t), r0.max(r), b0.max(b)),
        });
    }
    let (left, top, right, bottom) = bounds?;
    let mut canvas = Pixmap::new(
        u32::try_from(right - left).ok()?,
        u32::try_from(bottom - top).ok()?,
    )?;
    for (ch, pen) in placed {
        let gk = GlyphKey {
            ch,
            size: key.size,
            bold: key.bold,
        };
        if let Some(Some(g)) = glyphs.get(&gk) {
            canvas.draw_pixmap(
                pen + g.left - left,
                g.top - top,
                g.pixmap.as_ref(),
                &PixmapPaint::default(),
                Transform::identity(),
                None,
            );
        }
    }
    Some(LineInk {
        mask: Mask::from_pixmap(canvas.as_ref(), MaskType::Alpha),
        left,
        top,
        advance,
    })
}

/// A two-generation cache: entries not used since the last rollover are dropped at the next
/// one, so a working set that fits stays cached and memory stays bounded.
struct LineCache {
    current: HashMap<LineKey, Option<Arc<LineInk>>>,
    previous: HashMap<LineKey, Option<Arc<LineInk>>>,
    current_bytes: usize,
    /// Both generations together stay within this many bytes of coverage.
    limit: usize,
}

impl LineCache {
    fn new(limit: usize) -> LineCache {
        LineCache {
            current: HashMap::new(),
            previous: HashMap::new(),
            current_bytes: 0,
            limit,
        }
    }

    /// The cached ink of `key` (`Some(None)`: a line known to have none), moved into the
    /// current generation.
    fn get(&mut self, key: &LineKey) -> Option<Option<Arc<LineInk>>> {
        if let Some(ink) = self.current.get(key) {
            return Some(ink.clone());
        }
        let ink = self.previous.remove(key)?;
        self.insert(key.clone(), ink.clone());
        Some(ink)
    }

    fn insert(&mut self, key: LineKey, ink: Option<Arc<LineInk>>) {
        let bytes = ink.as_ref().map_or(0, |i| i.bytes());
        if self.current_bytes + bytes > self.limit / 2 {
            self.previous = std::mem::take(&mut self.current);
            self.current_bytes = 0;
        }
        self.current_bytes += bytes;
        self.current.insert(key, ink);
    }

    /// Bytes of coverage held, both generations.
    #[cfg(test)]
    fn bytes(&self) -> usize {
        let held = |m: &HashMap<LineKey, Option<Arc<LineInk>>>| -> usize {
            m.values().flatten().map(|i| i.bytes()).sum()
        };
        held(&self.current) + held(&self.previous)
    }
}

/// The process's line cache, shared by every painter: the workers of a rollout draw the same
/// apps, so a line is rasterised once for all of them, and the bound holds for the process
/// (with one cache a painter, 16 MiB each, a heap profile of a long run found eight caches
/// still filling after 1,900 episodes, and a restarted worker starting an empty one).
fn lines() -> &'static Mutex<LineCache> {
    static LINES: OnceLock<Mutex<LineCache>> = OnceLock::new();
    LINES.get_or_init(|| Mutex::new(LineCache::new(LINE_CACHE_BYTES)))
}

/// The ink of `key` from the shared cache, built (outside its lock) on a miss.
fn line_ink(key: LineKey, build: impl FnOnce(&LineKey) -> Option<LineInk>) -> Option<Arc<LineInk>> {
    let lock = || {
        lines()
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    };
    if let Some(ink) = lock().get(&key) {
        return ink;
    }
    let ink = build(&key).map(Arc::new);
    lock().insert(key, ink.clone());
    ink
}

/// Rasterises display lists. Holds a glyph cache (lines are cached once for the process:
/// colour-independent coverage, at most [`LINE_CACHE_BYTES`]), so keep one per worker and
/// reuse it; the caches only change speed, never pixels.
pub struct Painter {
    glyphs: HashMap<GlyphKey, Option<Glyph>>,
}

impl Default for Painter {
    fn default() -> Self {
        Painter::new()
    }
}

impl Painter {
    /// A painter with empty caches; the fonts are parsed once per process, on the first call.
    pub fn new() -> Painter {
        fonts();
        Painter {
            glyphs: HashMap::new(),
        }
    }

    /// Height of a text line box at this font size, in px.
    pub fn line_height(&self, size: f32) -> f32 {
        let size = SizeQ::new(size);
        if size.0 == 0 {
            return 0.0;
        }
        fonts()
            .regular
            .horizontal_line_metrics(size.px())
            .map(|m| m.ascent - m.descent + m.line_gap)
            .unwrap_or(size.px() * 1.2)
    }

    fn ascent(size: SizeQ) -> f32 {
        fonts()
            .regular
            .horizontal_line_metrics(size.px())
            .map(|m| m.ascent)
            .unwrap_or(size.px())
    }

    /// Advance width of `text` in px, kerned exactly as it is drawn.
    pub fn measure(&self, text: &str, size: f32, bold: bool) -> f32 {
        lay_out(text, SizeQ::new(size), bold, |_, _| {})
    }

    /// The text as it will actually be drawn given `max_width`: unchanged if it fits, else the
    /// longest prefix (trailing spaces dropped) followed by "…" that fits, or "" if not even
    /// "…" fits.
    pub fn fit(&self, text: &str, size: f32, bold: bool, max_width: Option<f32>) -> String {
        let Some(max) = max_width else {
            return text.to_owned();
        };
        if self.measure(text, size, bold) <= max {
            return text.to_owned();
        }
        // `ends[n]` is the byte length of the first `n` chars.
        let ends: Vec<usize> = text
            .char_indices()
            .map(|(i, _)| i)
            .chain([text.len()])
            .collect();
        let candidate = |n: usize| {
            let mut s = text[..ends[n]].trim_end().to_owned();
            s.push(ELLIPSIS);
            s
        };
        let fits = |n: usize| self.measure(&candidate(n), size, bold) <= max;
        if !fits(0) {
            return String::new();
        }
        // Binary search for the longest fitting prefix; `lo` always fits, `hi` never is taken
        // unchecked. The full text is known not to fit, so at most `len - 1` chars are kept.
        let (mut lo, mut hi) = (0, ends.len().saturating_sub(2));
        while lo < hi {
            let mid = (lo + hi).div_ceil(2);
            if fits(mid) {
                lo = mid;
            } else {
                hi = mid - 1;
            }
        }
        candidate(lo)
    }

    /// Rasterise: fill the background, draw `cmds` in order (later over earlier), return RGBA8.
    ///
    /// A zero-sized (or too large for tiny-skia) canvas yields a plain background image.
    pub fn render(
        &mut self,
        width: u32,
        height: u32,
        background: Color,
        cmds: &[DrawCmd],
    ) -> image::RgbaImage {
        self.render_into(Vec::new(), width, height, background, cmds)
    }

    /// [`Painter::render`] into `buffer`'s allocation when it is the right size (a screenshot
    /// nobody holds any more): a 1080x2400 frame is 10 MB, and a fresh one per step costs the
    /// allocator's zeroing and, across the threads of a pool, page faults.
    pub fn render_into(
        &mut self,
        mut buffer: Vec<u8>,
        width: u32,
        height: u32,
        background: Color,
        cmds: &[DrawCmd],
    ) -> image::RgbaImage {
        let len = width as usize * height as usize * 4;
        if buffer.len() != len {
            buffer = vec![0; len];
        }
        let Some(mut pixmap) =
            IntSize::from_wh(width, height).and_then(|s| Pixmap::from_vec(buffer, s))
        else {
            let Color(r, g, b) = background;
            return image::RgbaImage::from_pixel(width, height, image::Rgba([r, g, b, 255]));
        };
        pixmap.fill(background.to_skia());
        for cmd in cmds {
            self.draw(&mut pixmap, cmd);
        }
        if self.glyphs.len() > GLYPH_CACHE_LIMIT {
            self.glyphs.clear();
        }
        // Every pixel is opaque (opaque background, opaque colours, source-over), so the
        // premultiplied buffer already is straight RGBA.
        image::RgbaImage::from_raw(width, height, pixmap.take())
            .expect("a tiny-skia pixmap holds exactly width * height * 4 bytes")
    }

    fn draw(&mut self, pixmap: &mut Pixmap, cmd: &DrawCmd) {
        match cmd {
            DrawCmd::Fill {
                rect,
                color,
                radius,
            } => {
                let paint = solid(*color);
                if *radius > 0.0 {
                    if let Some(path) = rounded_rect(*rect, *radius) {
                        pixmap.fill_path(
                            &path,
                            &paint,
                            FillRule::Winding,
                            Transform::identity(),
                            None,
                        );
                    }
                } else if let Some(r) = rect.to_skia() {
                    pixmap.fill_rect(r, &paint, Transform::identity(), None);
                }
            }
            DrawCmd::Stroke {
                rect,
                color,
                radius,
                width,
            } => draw_outline(pixmap, *rect, *color, *radius, *width),
            DrawCmd::Circle { cx, cy, r, color } => {
                if let Some(path) = PathBuilder::from_circle(*cx, *cy, *r) {
                    pixmap.fill_path(
                        &path,
                        &solid(*color),
                        FillRule::Winding,
                        Transform::identity(),
                        None,
                    );
                }
            }
            DrawCmd::Text {
                x,
                y,
                size,
                color,
                bold,
                text,
                max_width,
            } => {
                let fitted = self.fit(text, *size, *bold, *max_width);
                self.draw_text(pixmap, *x, *y, *size, *color, *bold, fitted);
            }
            DrawCmd::Icon { rect, icon, color } => draw_icon(pixmap, *rect, *icon, *color),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn draw_text(
        &mut self,
        pixmap: &mut Pixmap,
        x: f32,
        y: f32,
        size: f32,
        color: Color,
        bold: bool,
        text: String,
    ) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let size = SizeQ::new(size);
        let line_height = self.line_height(size.px());
        let key = LineKey { text, size, bold };
        let glyphs = &mut self.glyphs;
        let Some(ink) = line_ink(key, |k| build_line(glyphs, k)) else {
            return;
        };
        let (canvas_w, canvas_h) = (pixmap.width() as i32, pixmap.height() as i32);
        let (origin_x, baseline) = (x.round() as i32, (y + Self::ascent(size)).round() as i32);
        let (ink_x, ink_y) = (
            origin_x.saturating_add(ink.left),
            baseline.saturating_add(ink.top),
        );
        // The drawn area: the ink, clipped to the line box (the contract `measure` and
        // `line_height` promise to layout code) and to the canvas.
        let x0 = ink_x.max(x.floor() as i32).max(0);
        let y0 = ink_y.max(y.floor() as i32).max(0);
        let x1 = ink_x
            .saturating_add(ink.mask.width() as i32)
            .min((x + ink.advance).ceil() as i32)
            .min(canvas_w);
        let y1 = ink_y
            .saturating_add(ink.mask.height() as i32)
            .min((y + line_height).ceil() as i32)
            .min(canvas_h);
        if x0 >= x1 || y0 >= y1 {
            return;
        }
        // tiny-skia wants a mask the size of the target, so paint into the band of whole
        // canvas rows the line covers (contiguous in memory) through a band-sized copy of the
        // line's coverage: a few row copies here, the per-pixel blend in tiny-skia's fast path.
        let (w, band_h, ink_w) = (
            canvas_w as usize,
            (y1 - y0) as usize,
            ink.mask.width() as usize,
        );
        let span = (x1 - x0) as usize;
        let mut band = vec![0u8; w * band_h];
        let src = ink.mask.data();
        for row in 0..band_h {
            let s = (row + (y0 - ink_y) as usize) * ink_w + (x0 - ink_x) as usize;
            let d = row * w + x0 as usize;
            band[d..d + span].copy_from_slice(&src[s..s + span]);
        }
        let Some(band_mask) =
            IntSize::from_wh(w as u32, band_h as u32).and_then(|size| Mask::from_vec(band, size))
        else {
            return;
        };
        let rows = y0 as usize * w * 4..y1 as usize * w * 4;
        let Some(mut target) =
            PixmapMut::from_bytes(&mut pixmap.data_mut()[rows], w as u32, band_h as u32)
        else {
            return;
        };
        if let Some(area) = Rect::from_ltrb(x0 as f32, 0.0, x1 as f32, band_h as f32) {
            let paint = Paint {
                anti_alias: false,
                ..solid(color)
            };
            target.fill_rect(area, &paint, Transform::identity(), Some(&band_mask));
        }
    }
}

fn solid(color: Color) -> Paint<'static> {
    Paint {
        shader: Shader::SolidColor(color.to_skia()),
        anti_alias: true,
        ..Paint::default()
    }
}

fn draw_outline(pixmap: &mut Pixmap, rect: RectF, color: Color, radius: f32, width: f32) {
    if width.is_nan() || width <= 0.0 {
        return;
    }
    let half = width / 2.0;
    let inner = RectF {
        x: rect.x + half,
        y: rect.y + half,
        w: rect.w - width,
        h: rect.h - width,
    };
    let paint = solid(color);
    if inner.w <= 0.0 || inner.h <= 0.0 {
        // The outline is wider than the box: it covers all of it.
        if let Some(r) = rect.to_skia() {
            pixmap.fill_rect(r, &paint, Transform::identity(), None);
        }
        return;
    }
    let path = if radius > 0.0 {
        rounded_rect(inner, (radius - half).max(0.0))
    } else {
        inner.to_skia().map(PathBuilder::from_rect)
    };
    if let Some(path) = path {
        let stroke = Stroke {
            width,
            ..Stroke::default()
        };
        pixmap.stroke_path(&path, &paint, &stroke, Transform::identity(), None);
    }
}

/// A rectangle with circular corners of `radius` (clamped to half the shorter side).
fn rounded_rect(rect: RectF, radius: f32) -> Option<Path> {
    let r = radius.min(rect.w / 2.0).min(rect.h / 2.0);
    if r.is_nan() || r <= 0.0 {
        return rect.to_skia().map(PathBuilder::from_rect);
    }
    let (l, t, rt, b) = (rect.x, rect.y, rect.x + rect.w, rect.y + rect.h);
    let mut pb = PathBuilder::new();
    pb.move_to(l + r, t);
    pb.line_to(rt - r, t);
    arc(&mut pb, rt - r, t + r, r, -FRAC_PI_2, FRAC_PI_2);
    pb.line_to(rt, b - r);
    arc(&mut pb, rt - r, b - r, r, 0.0, FRAC_PI_2);
    pb.line_to(l + r, b);
    arc(&mut pb, l + r, b - r, r, FRAC_PI_2, FRAC_PI_2);
    pb.line_to(l, t + r);
    arc(&mut pb, l + r, t + r, r, PI, FRAC_PI_2);
    pb.close();
    pb.finish()
}

/// Appends a circular arc (centre, radius, start angle, signed sweep; y points down, so positive
/// sweeps turn clockwise on screen) as cubic segments of at most 90 degrees. The builder's
/// current point is assumed to be the arc's start, or the arc starts a new contour.
fn arc(pb: &mut PathBuilder, cx: f32, cy: f32, r: f32, start: f32, sweep: f32) {
    let at = |a: f32| (cx + r * a.cos(), cy + r * a.sin());
    if pb.is_empty() || pb.last_point().is_none() {
        let (x, y) = at(start);
        pb.move_to(x, y);
    }
    let segments = (sweep.abs() / FRAC_PI_2).ceil().max(1.0);
    let step = sweep / segments;
    let k = 4.0 / 3.0 * (step / 4.0).tan() * r;
    let mut a0 = start;
    for _ in 0..segments as u32 {
        let a1 = a0 + step;
        let (x0, y0) = at(a0);
        let (x3, y3) = at(a1);
        pb.cubic_to(
            x0 - k * a0.sin(),
            y0 + k * a0.cos(),
            x3 + k * a1.sin(),
            y3 - k * a1.cos(),
            x3,
            y3,
        );
        a0 = a1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BG: Color = Color(250, 250, 250);
    const INK: Color = Color(20, 30, 40);

    fn rect(x: f32, y: f32, w: f32, h: f32) -> RectF {
        RectF { x, y, w, h }
    }

    fn text(x: f32, y: f32, size: f32, bold: bool, s: &str) -> DrawCmd {
        DrawCmd::Text {
            x,
            y,
            size,
            color: INK,
            bold,
            text: s.to_owned(),
            max_width: None,
        }
    }

    fn bg_pixel() -> image::Rgba<u8> {
        image::Rgba([BG.0, BG.1, BG.2, 255])
    }

    fn screen(p: &Painter) -> Vec<DrawCmd> {
        let mut cmds = vec![DrawCmd::Fill {
            rect: rect(0.0, 0.0, 360.0, 40.0),
            color: Color(230, 224, 236),
            radius: 0.0,
        }];
        for i in 0..6 {
            let y = 50.0 + i as f32 * 60.0;
            cmds.push(DrawCmd::Fill {
                rect: rect(8.0, y, 344.0, 52.0),
                color: Color(255, 255, 255),
                radius: 12.0,
            });
            cmds.push(DrawCmd::Icon {
                rect: rect(16.0, y + 12.0, 28.0, 28.0),
                icon: Icon::ALL[i * 5],
                color: Color(79, 55, 139),
            });
            cmds.push(DrawCmd::Text {
                x: 56.3,
                y: y + 4.6,
                size: 18.0,
                color: INK,
                bold: i % 2 == 0,
                text: format!("Row {i}: a fairly long label that will not fit"),
                max_width: Some(280.0),
            });
            cmds.push(text(
                56.0,
                y + 6.0 + p.line_height(18.0),
                13.0,
                false,
                "detail",
            ));
        }
        cmds.push(DrawCmd::Circle {
            cx: 320.0,
            cy: 420.0,
            r: 24.5,
            color: Color(103, 80, 164),
        });
        cmds.push(DrawCmd::Stroke {
            rect: rect(4.0, 4.0, 100.0, 30.0),
            color: INK,
            radius: 8.0,
            width: 2.0,
        });
        cmds
    }

    fn ink(bytes: usize) -> Option<Arc<LineInk>> {
        let mask = Mask::new(bytes as u32, 1).expect("a non-empty mask");
        Some(Arc::new(LineInk {
            mask,
            left: 0,
            top: 0,
            advance: 1.0,
        }))
    }

    fn key(text: String) -> LineKey {
        LineKey {
            text,
            size: SizeQ::new(16.0),
            bold: false,
        }
    }

    #[test]
    fn the_line_cache_stays_within_its_bound_and_keeps_its_working_set() {
        let mut cache = LineCache::new(10_000);
        cache.insert(key("title".into()), ink(300));
        for i in 0..500 {
            cache.insert(key(format!("line {i}")), ink(300));
            // The line every screen draws is never dropped.
            assert!(
                cache.get(&key("title".into())).is_some(),
                "title dropped at {i}"
            );
            assert!(
                cache.bytes() <= 10_000,
                "{} bytes after {i} lines",
                cache.bytes()
            );
        }
        assert!(cache.get(&key("line 0".into())).is_none());
    }

    #[test]
    fn painters_share_one_line_cache() {
        // Text no other test draws, so no other test's lines can roll it out meanwhile.
        let text = "painters_share_one_line_cache 7f3a";
        let draw = |p: &mut Painter| {
            p.draw_text(
                &mut Pixmap::new(400, 40).unwrap(),
                2.0,
                2.0,
                18.0,
                Color(0, 0, 0),
                false,
                text.into(),
            )
        };
        draw(&mut Painter::new());
        // A second painter (another worker's) finds the line built: it never rasterises it.
        let k = LineKey {
            text: text.into(),
            size: SizeQ::new(18.0),
            bold: false,
        };
        let found = line_ink(k, |_| panic!("the second painter rebuilt a shared line"));
        assert!(found.is_some());
        draw(&mut Painter::new());
    }

    #[test]
    fn painter_is_send() {
        fn assert_send<T: Send>() {}
        assert_send::<Painter>();
    }

    #[test]
    fn same_display_list_gives_identical_pixels() {
        let mut warm = Painter::new();
        let cmds = screen(&warm);
        let first = warm.render(360, 460, BG, &cmds);
        let second = warm.render(360, 460, BG, &cmds);
        let fresh = Painter::new().render(360, 460, BG, &cmds);
        assert_eq!(first.as_raw(), second.as_raw());
        assert_eq!(
            first.as_raw(),
            fresh.as_raw(),
            "cache state must not change pixels"
        );
        assert!(first.pixels().all(|px| px.0[3] == 255), "output is opaque");
    }

    #[test]
    fn text_inks_only_inside_its_line_box() {
        let mut p = Painter::new();
        let cases = [
            (10.0, 12.0, 20.0, false, "Hello, World"),
            (7.3, 5.6, 17.5, true, "Ågjpq|()[]{}…"),
            (3.5, 9.5, 31.0, false, "fjord ÿ Ñ ½ WAVE"),
            (0.0, 0.0, 11.0, true, "j_/\\@%"),
        ];
        for (x, y, size, bold, s) in cases {
            let img = p.render(400, 80, BG, &[text(x, y, size, bold, s)]);
            let (x1, y1) = (x + p.measure(s, size, bold), y + p.line_height(size));
            let mut inside = 0;
            for (px, py, pixel) in img.enumerate_pixels() {
                if *pixel == bg_pixel() {
                    continue;
                }
                let (fx, fy) = (px as f32, py as f32);
                assert!(
                    fx + 1.0 > x && fx < x1 && fy + 1.0 > y && fy < y1,
                    "{s:?}: pixel ({px}, {py}) outside [{x}, {x1}] x [{y}, {y1}]"
                );
                inside += 1;
            }
            assert!(
                inside > 20 * s.chars().count() / 2,
                "{s:?}: only {inside} pixels"
            );
        }
    }

    #[test]
    fn text_partly_off_canvas_does_not_panic() {
        let mut p = Painter::new();
        let cmds = [
            text(-30.0, -10.0, 24.0, false, "clipped at the top-left"),
            text(300.0, 90.0, 24.0, true, "clipped at the bottom-right"),
            text(f32::NAN, 10.0, 24.0, false, "nan"),
            text(1e30, -1e30, 1e9, false, "huge"),
            text(10.0, 10.0, -3.0, false, "negative size"),
        ];
        p.render(320, 100, BG, &cmds);
        assert_eq!(p.render(0, 0, BG, &cmds).dimensions(), (0, 0));
    }

    #[test]
    fn fit_truncates_long_text_with_an_ellipsis() {
        let p = Painter::new();
        let long = "The quick brown fox jumps over the lazy dog";
        let fitted = p.fit(long, 20.0, false, Some(150.0));
        assert!(fitted.ends_with('…'), "{fitted:?}");
        assert!(p.measure(&fitted, 20.0, false) <= 150.0);
        let kept = fitted.trim_end_matches('…');
        assert!(long.starts_with(kept) && !kept.is_empty());
        // The longest such prefix was kept: one more char would not fit.
        let next: String = long.chars().take(kept.chars().count() + 1).collect();
        assert!(p.measure(&format!("{}…", next.trim_end()), 20.0, false) > 150.0);

        assert_eq!(p.fit("short", 20.0, false, Some(150.0)), "short");
        assert_eq!(p.fit(long, 20.0, false, None), long);
        assert_eq!(p.fit(long, 20.0, true, Some(1.0)), "");
        assert_eq!(p.fit("", 20.0, true, Some(f32::NAN)), "");
    }

    #[test]
    fn rounded_fill_has_soft_corners_and_a_solid_centre() {
        let mut p = Painter::new();
        let fill = Color(200, 40, 40);
        let img = p.render(
            100,
            100,
            BG,
            &[DrawCmd::Fill {
                rect: rect(10.0, 10.0, 80.0, 60.0),
                color: fill,
                radius: 16.0,
            }],
        );
        let solid_px = image::Rgba([fill.0, fill.1, fill.2, 255]);
        assert_eq!(*img.get_pixel(50, 40), solid_px);
        assert_eq!(*img.get_pixel(50, 10), solid_px, "straight edges are crisp");
        assert_eq!(*img.get_pixel(10, 10), bg_pixel(), "the corner is cut");
        let partial = (10..30)
            .flat_map(|y| (10..30).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let px = *img.get_pixel(x, y);
                px != solid_px && px != bg_pixel()
            })
            .count();
        assert!(
            partial >= 10,
            "antialiased corner, got {partial} partial pixels"
        );
    }

    #[test]
    fn stroke_outlines_without_filling() {
        let mut p = Painter::new();
        let img = p.render(
            60,
            60,
            BG,
            &[DrawCmd::Stroke {
                rect: rect(10.0, 10.0, 40.0, 40.0),
                color: INK,
                radius: 0.0,
                width: 4.0,
            }],
        );
        assert_eq!(*img.get_pixel(30, 30), bg_pixel());
        assert_eq!(
            *img.get_pixel(30, 11),
            image::Rgba([INK.0, INK.1, INK.2, 255])
        );
        assert_eq!(
            *img.get_pixel(30, 9),
            bg_pixel(),
            "the stroke stays inside its rect"
        );
    }

    #[test]
    fn every_icon_is_distinct_and_inked() {
        let mut p = Painter::new();
        let images: Vec<(Icon, Vec<u8>)> = Icon::ALL
            .iter()
            .map(|&icon| {
                let img = p.render(
                    48,
                    48,
                    BG,
                    &[DrawCmd::Icon {
                        rect: rect(0.0, 0.0, 48.0, 48.0),
                        icon,
                        color: INK,
                    }],
                );
                let inked = img.pixels().filter(|px| **px != bg_pixel()).count();
                assert!(inked > 40, "{icon:?} inks only {inked} pixels");
                (icon, img.into_raw())
            })
            .collect();
        for (i, (a, pa)) in images.iter().enumerate() {
            for (b, pb) in &images[i + 1..] {
                let differing = pa.chunks(4).zip(pb.chunks(4)).filter(|(x, y)| x != y);
                assert!(differing.count() > 30, "{a:?} and {b:?} look alike");
            }
        }
    }

    #[test]
    fn measure_is_monotone_under_appending() {
        let p = Painter::new();
        for s in ["AVAVA To. Ty, LT\"", "Wi-Fi & Bluetooth · 12:45", "ffi…  x"] {
            for bold in [false, true] {
                let mut prev = 0.0;
                for end in s.char_indices().map(|(i, c)| i + c.len_utf8()) {
                    let w = p.measure(&s[..end], 19.0, bold);
                    assert!(w >= prev, "{:?} shrank: {w} < {prev}", &s[..end]);
                    prev = w;
                }
            }
        }
        assert_eq!(p.measure("", 20.0, false), 0.0);
        assert!(p.measure("W", 20.0, true) > p.measure("i", 20.0, true));
        assert!(p.line_height(24.0) > p.line_height(12.0));
    }
}
