//! The icon set: each [`Icon`] sketched on a 24-unit grid as stroked and filled paths, then
//! scaled into its rectangle.

use std::f32::consts::{FRAC_PI_2, PI, TAU};

use tiny_skia::{FillRule, LineCap, LineJoin, Path, PathBuilder, Pixmap, Stroke, Transform};

use super::{arc, rounded_rect, solid, Color, Icon, RectF};

/// How an icon part is painted.
#[derive(Clone, Copy)]
enum Ink {
    Stroke,
    Fill,
    FillEvenOdd,
}

/// An icon under construction on the 24-unit grid: a list of paths and how to paint each.
#[derive(Default)]
struct Sketch {
    parts: Vec<(Path, Ink)>,
}

type Pt = (f32, f32);

impl Sketch {
    fn push(&mut self, pb: PathBuilder, ink: Ink) {
        if let Some(path) = pb.finish() {
            self.parts.push((path, ink));
        }
    }

    fn poly(pts: &[Pt], closed: bool) -> PathBuilder {
        let mut pb = PathBuilder::new();
        for (i, &(x, y)) in pts.iter().enumerate() {
            if i == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
        }
        if closed {
            pb.close();
        }
        pb
    }

    /// An open stroked polyline.
    fn line(&mut self, pts: &[Pt]) -> &mut Self {
        self.push(Self::poly(pts, false), Ink::Stroke);
        self
    }

    /// A closed stroked polygon.
    fn outline(&mut self, pts: &[Pt]) -> &mut Self {
        self.push(Self::poly(pts, true), Ink::Stroke);
        self
    }

    /// A filled polygon.
    fn solid(&mut self, pts: &[Pt]) -> &mut Self {
        self.push(Self::poly(pts, true), Ink::Fill);
        self
    }

    fn ring(&mut self, cx: f32, cy: f32, r: f32) -> &mut Self {
        let mut pb = PathBuilder::new();
        pb.push_circle(cx, cy, r);
        self.push(pb, Ink::Stroke);
        self
    }

    fn dot(&mut self, cx: f32, cy: f32, r: f32) -> &mut Self {
        let mut pb = PathBuilder::new();
        pb.push_circle(cx, cy, r);
        self.push(pb, Ink::Fill);
        self
    }

    fn arc(&mut self, cx: f32, cy: f32, r: f32, start: f32, sweep: f32) -> &mut Self {
        let mut pb = PathBuilder::new();
        arc(&mut pb, cx, cy, r, start, sweep);
        self.push(pb, Ink::Stroke);
        self
    }

    fn rounded(&mut self, rect: RectF, r: f32, ink: Ink) -> &mut Self {
        if let Some(path) = rounded_rect(rect, r) {
            self.parts.push((path, ink));
        }
        self
    }
}

fn rf(x: f32, y: f32, w: f32, h: f32) -> RectF {
    RectF { x, y, w, h }
}

/// Points alternating between two radii around a centre, starting straight up.
fn star_points(cx: f32, cy: f32, outer: f32, inner: f32, points: u32) -> Vec<Pt> {
    (0..points * 2)
        .map(|i| {
            let a = -FRAC_PI_2 + i as f32 * PI / points as f32;
            let r = if i % 2 == 0 { outer } else { inner };
            (cx + r * a.cos(), cy + r * a.sin())
        })
        .collect()
}

/// The signed sweep from angle `from` to angle `to` that passes through (or avoids) `via`.
fn sweep_between(from: f32, to: f32, via: f32, through: bool) -> f32 {
    let ccw = (to - from).rem_euclid(TAU);
    let contains = (via - from).rem_euclid(TAU) < ccw;
    if contains == through {
        ccw
    } else {
        ccw - TAU
    }
}

/// A crescent: the part of the disc (12, 12.5, r 9) outside the disc (17, 7.5, r 7).
fn moon(s: &mut Sketch) {
    let (ax, ay, ra) = (12.0_f32, 12.5_f32, 9.0_f32);
    let (bx, by, rb) = (17.0_f32, 7.5_f32, 7.0_f32);
    let (dx, dy) = (bx - ax, by - ay);
    let d = dx.hypot(dy);
    let along = (ra * ra - rb * rb + d * d) / (2.0 * d);
    let half = (ra * ra - along * along).max(0.0).sqrt();
    let (px, py) = (ax + along * dx / d, ay + along * dy / d);
    let (i1, i2) = (
        (px - half * dy / d, py + half * dx / d),
        (px + half * dy / d, py - half * dx / d),
    );
    let toward_b = dy.atan2(dx);
    let a1 = (i1.1 - ay).atan2(i1.0 - ax);
    let a2 = (i2.1 - ay).atan2(i2.0 - ax);
    let b2 = (i2.1 - by).atan2(i2.0 - bx);
    let b1 = (i1.1 - by).atan2(i1.0 - bx);
    let mut pb = PathBuilder::new();
    pb.move_to(i1.0, i1.1);
    arc(
        &mut pb,
        ax,
        ay,
        ra,
        a1,
        sweep_between(a1, a2, toward_b, false),
    );
    arc(
        &mut pb,
        bx,
        by,
        rb,
        b2,
        sweep_between(b2, b1, toward_b + PI, true),
    );
    pb.close();
    s.push(pb, Ink::Fill);
}

fn sketch(icon: Icon) -> Sketch {
    let mut s = Sketch::default();
    match icon {
        Icon::Back => {
            s.line(&[(20.0, 12.0), (4.5, 12.0)])
                .line(&[(11.0, 5.0), (4.0, 12.0), (11.0, 19.0)]);
        }
        Icon::Plus => {
            s.line(&[(12.0, 4.5), (12.0, 19.5)])
                .line(&[(4.5, 12.0), (19.5, 12.0)]);
        }
        Icon::Search => {
            s.ring(10.0, 10.0, 6.0).line(&[(14.5, 14.5), (20.0, 20.0)]);
        }
        Icon::Trash => {
            s.line(&[(4.0, 6.0), (20.0, 6.0)])
                .line(&[(9.0, 6.0), (9.0, 3.5), (15.0, 3.5), (15.0, 6.0)])
                .line(&[(6.0, 6.0), (7.0, 20.5), (17.0, 20.5), (18.0, 6.0)])
                .line(&[(10.0, 10.0), (10.0, 16.5)])
                .line(&[(14.0, 10.0), (14.0, 16.5)]);
        }
        Icon::Gear => {
            let teeth = 8;
            let mut pts = Vec::new();
            for i in 0..teeth {
                let c = i as f32 * TAU / teeth as f32;
                let w = PI / teeth as f32 * 0.5;
                for (a, r) in [
                    (c - w * 1.5, 7.5),
                    (c - w, 10.5),
                    (c + w, 10.5),
                    (c + w * 1.5, 7.5),
                ] {
                    pts.push((12.0 + r * f32::cos(a), 12.0 + r * f32::sin(a)));
                }
            }
            let mut pb = Sketch::poly(&pts, true);
            pb.push_circle(12.0, 12.0, 3.5);
            s.push(pb, Ink::FillEvenOdd);
        }
        Icon::Check => {
            s.line(&[(4.5, 12.5), (9.5, 17.5), (19.5, 7.0)]);
        }
        Icon::Close => {
            s.line(&[(6.0, 6.0), (18.0, 18.0)])
                .line(&[(18.0, 6.0), (6.0, 18.0)]);
        }
        Icon::Menu => {
            for y in [6.0, 12.0, 18.0] {
                s.line(&[(4.0, y), (20.0, y)]);
            }
        }
        Icon::More => {
            for y in [5.0, 12.0, 19.0] {
                s.dot(12.0, y, 2.0);
            }
        }
        Icon::Send => {
            s.solid(&[(3.0, 3.5), (21.5, 12.0), (3.0, 20.5), (5.5, 12.0)]);
        }
        Icon::Edit => {
            s.outline(&[
                (4.0, 20.0),
                (4.5, 15.5),
                (15.5, 4.5),
                (19.5, 8.5),
                (8.5, 19.5),
            ])
            .line(&[(13.0, 7.0), (17.0, 11.0)]);
        }
        Icon::Folder => {
            s.outline(&[
                (3.0, 5.5),
                (9.5, 5.5),
                (11.5, 8.0),
                (21.0, 8.0),
                (21.0, 19.0),
                (3.0, 19.0),
            ]);
        }
        Icon::File => {
            s.outline(&[
                (6.0, 3.0),
                (14.0, 3.0),
                (19.0, 8.0),
                (19.0, 21.0),
                (6.0, 21.0),
            ])
            .line(&[(14.0, 3.0), (14.0, 8.0), (19.0, 8.0)]);
        }
        Icon::Clock => {
            s.ring(12.0, 12.0, 9.0)
                .line(&[(12.0, 7.0), (12.0, 12.0), (15.5, 14.0)]);
        }
        Icon::Alarm => {
            s.ring(12.0, 13.0, 7.5)
                .line(&[(12.0, 9.5), (12.0, 13.0), (14.5, 14.5)])
                .line(&[(3.0, 6.0), (6.0, 3.0)])
                .line(&[(18.0, 3.0), (21.0, 6.0)])
                .line(&[(7.0, 19.5), (5.0, 21.5)])
                .line(&[(17.0, 19.5), (19.0, 21.5)]);
        }
        Icon::Timer => {
            s.line(&[(5.5, 3.0), (18.5, 3.0)])
                .line(&[(5.5, 21.0), (18.5, 21.0)])
                .outline(&[
                    (7.5, 3.0),
                    (16.5, 3.0),
                    (12.5, 12.0),
                    (16.5, 21.0),
                    (7.5, 21.0),
                    (11.5, 12.0),
                ])
                .solid(&[(9.0, 20.0), (15.0, 20.0), (12.0, 16.0)]);
        }
        Icon::Stopwatch => {
            s.ring(12.0, 14.0, 8.0)
                .line(&[(9.5, 2.5), (14.5, 2.5)])
                .line(&[(12.0, 2.5), (12.0, 6.0)])
                .line(&[(12.0, 14.0), (12.0, 9.5)])
                .line(&[(18.0, 6.5), (19.5, 5.0)]);
        }
        Icon::Calendar => {
            s.rounded(rf(3.5, 5.0, 17.0, 16.0), 2.0, Ink::Stroke)
                .line(&[(3.5, 10.0), (20.5, 10.0)])
                .line(&[(8.0, 2.5), (8.0, 7.0)])
                .line(&[(16.0, 2.5), (16.0, 7.0)])
                .rounded(rf(13.5, 13.5, 4.0, 4.0), 0.5, Ink::Fill);
        }
        Icon::Person => {
            s.ring(12.0, 7.5, 4.0);
            let mut pb = PathBuilder::new();
            pb.move_to(4.0, 21.0);
            pb.cubic_to(4.0, 14.0, 20.0, 14.0, 20.0, 21.0);
            s.push(pb, Ink::Stroke);
        }
        Icon::Message => {
            s.outline(&[
                (3.0, 4.0),
                (21.0, 4.0),
                (21.0, 17.0),
                (10.0, 17.0),
                (5.5, 21.0),
                (5.5, 17.0),
                (3.0, 17.0),
            ])
            .line(&[(7.5, 9.0), (16.5, 9.0)])
            .line(&[(7.5, 12.5), (13.5, 12.5)]);
        }
        Icon::Note => {
            s.rounded(rf(5.0, 3.0, 14.0, 18.0), 1.5, Ink::Stroke)
                .line(&[(8.5, 8.0), (15.5, 8.0)])
                .line(&[(8.5, 12.0), (15.5, 12.0)])
                .line(&[(8.5, 16.0), (12.5, 16.0)]);
        }
        Icon::Wallet => {
            s.rounded(rf(3.0, 6.5, 18.0, 13.5), 2.0, Ink::Stroke)
                .line(&[(5.0, 6.5), (16.0, 3.0), (17.0, 6.5)])
                .line(&[(21.0, 10.5), (16.0, 10.5), (16.0, 15.5), (21.0, 15.5)])
                .dot(18.0, 13.0, 1.0);
        }
        Icon::Wifi => {
            for r in [4.5, 9.0, 13.5] {
                s.arc(12.0, 20.0, r, -PI * 0.75, PI * 0.5);
            }
            s.dot(12.0, 20.0, 1.5);
        }
        Icon::Bluetooth => {
            s.line(&[
                (6.5, 7.0),
                (17.0, 16.5),
                (12.0, 21.5),
                (12.0, 2.5),
                (17.0, 7.5),
                (6.5, 17.0),
            ]);
        }
        Icon::Sun => {
            s.ring(12.0, 12.0, 4.0);
            for i in 0..8 {
                let a = i as f32 * TAU / 8.0;
                let (c, sn) = (a.cos(), a.sin());
                s.line(&[
                    (12.0 + 7.0 * c, 12.0 + 7.0 * sn),
                    (12.0 + 9.5 * c, 12.0 + 9.5 * sn),
                ]);
            }
        }
        Icon::Moon => moon(&mut s),
        Icon::Bell => {
            let mut pb = PathBuilder::new();
            pb.move_to(6.0, 17.0);
            pb.line_to(6.0, 11.0);
            pb.cubic_to(6.0, 7.0, 8.5, 4.5, 12.0, 4.5);
            pb.cubic_to(15.5, 4.5, 18.0, 7.0, 18.0, 11.0);
            pb.line_to(18.0, 17.0);
            s.push(pb, Ink::Stroke);
            s.line(&[(4.0, 17.0), (20.0, 17.0)])
                .line(&[(12.0, 2.5), (12.0, 4.5)])
                .dot(12.0, 20.5, 2.0);
        }
        Icon::Lock => {
            s.rounded(rf(5.0, 11.0, 14.0, 10.0), 1.5, Ink::Stroke);
            let mut pb = PathBuilder::new();
            pb.move_to(8.0, 11.0);
            pb.line_to(8.0, 8.0);
            arc(&mut pb, 12.0, 8.0, 4.0, PI, PI);
            pb.line_to(16.0, 11.0);
            s.push(pb, Ink::Stroke);
            s.dot(12.0, 16.0, 1.5);
        }
        Icon::Share => {
            s.line(&[(18.0, 5.0), (6.0, 12.0), (18.0, 19.0)])
                .dot(18.0, 5.0, 2.8)
                .dot(6.0, 12.0, 2.8)
                .dot(18.0, 19.0, 2.8);
        }
        Icon::ChevronRight => {
            s.line(&[(9.0, 5.0), (16.0, 12.0), (9.0, 19.0)]);
        }
        Icon::Home => {
            s.line(&[(3.0, 12.0), (12.0, 4.0), (21.0, 12.0)])
                .line(&[(6.0, 10.0), (6.0, 20.0), (18.0, 20.0), (18.0, 10.0)])
                .line(&[(10.0, 20.0), (10.0, 15.0), (14.0, 15.0), (14.0, 20.0)]);
        }
        Icon::Grid => {
            for (x, y) in [(3.5, 3.5), (13.5, 3.5), (3.5, 13.5), (13.5, 13.5)] {
                s.rounded(rf(x, y, 7.0, 7.0), 1.5, Ink::Fill);
            }
        }
        Icon::Battery => {
            s.rounded(rf(2.5, 7.0, 17.0, 10.0), 1.5, Ink::Stroke)
                .rounded(rf(20.0, 10.0, 2.0, 4.0), 0.5, Ink::Fill)
                .rounded(rf(5.0, 9.5, 9.0, 5.0), 0.5, Ink::Fill);
        }
        Icon::Signal => {
            for (i, h) in [4.0, 8.0, 12.5, 17.0].into_iter().enumerate() {
                let x = 3.0 + 5.0 * i as f32;
                s.rounded(rf(x, 21.0 - h, 3.2, h), 0.5, Ink::Fill);
            }
        }
        Icon::Star => {
            s.solid(&star_points(12.0, 12.5, 10.0, 4.2, 5));
        }
    }
    s
}

pub(super) fn draw_icon(pixmap: &mut Pixmap, rect: RectF, icon: Icon, color: Color) {
    let side = rect.w.min(rect.h);
    if side.is_nan() || side <= 0.0 {
        return;
    }
    let scale = side / 24.0;
    let transform = Transform::from_row(
        scale,
        0.0,
        0.0,
        scale,
        rect.x + (rect.w - side) / 2.0,
        rect.y + (rect.h - side) / 2.0,
    );
    let paint = solid(color);
    let stroke = Stroke {
        width: 2.0,
        line_cap: LineCap::Round,
        line_join: LineJoin::Round,
        ..Stroke::default()
    };
    for (path, ink) in &sketch(icon).parts {
        match ink {
            Ink::Stroke => pixmap.stroke_path(path, &paint, &stroke, transform, None),
            Ink::Fill => pixmap.fill_path(path, &paint, FillRule::Winding, transform, None),
            Ink::FillEvenOdd => pixmap.fill_path(path, &paint, FillRule::EvenOdd, transform, None),
        }
    }
}
