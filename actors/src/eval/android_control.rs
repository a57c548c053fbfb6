//! AndroidControl (Li et al. 2024) as released on `gs://gresearch/android_control`: GZIP
//! TFRecord shards `android_control-NNNNN-of-MMMMM`, each record a `tf.train.Example` with
//! `episode_id` (int64), `goal` (bytes), `screenshots` (PNG bytes, one per observation),
//! `accessibility_trees` (serialized `AndroidAccessibilityForest`), `screenshot_widths`,
//! `screenshot_heights`, `actions` (JSON, one fewer than screenshots) and `step_instructions`;
//! plus `splits.json` (`{"train", "validation", "test"}` episode ids) — when present, only the
//! test split is evaluated.
//!
//! Actions are in absolute pixels (`{"action_type": "click", "x": 561, "y": 535}`). Scroll
//! directions name the way the content moves (AndroidWorld's `scroll` convention), which is
//! ours, so they pass through; the finger moves the other way. The target box of a click is the
//! smallest accessibility node under the ground-truth point, as OS-Atlas scores it.

use std::collections::{BTreeSet, HashMap};
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use prost::Message;
use serde_json::json;

use crate::action::{Action, Point, ScrollDirection};
use crate::observation::{Bounds, UiElement};

use super::fixtures::{create_dir, write_file, RecordedEpisode};
use super::metrics::NormBox;
use super::tfrecord::{self, A11yForest, A11yNode, A11yRect, A11yTree, A11yWindow, Example};
use super::tfrecord::{Feature, Features, Kind};
use super::{read_json, Bench, Dataset, EvalError, EvalStep, Fields, Shot};

/// Which instruction the agent gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    /// The step's low-level instruction.
    Low,
    /// Only the episode's goal.
    High,
}

pub const SHARD_PREFIX: &str = "android_control";
pub const SPLITS: &str = "splits.json";

/// Reads every shard under `dir` (the test split when `splits.json` is there).
pub fn load(dir: &Path, level: Level) -> Result<Dataset, EvalError> {
    let mut shards: Vec<_> = std::fs::read_dir(dir)
        .map_err(EvalError::io("list", dir))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(SHARD_PREFIX) && !n.ends_with(".json"))
        })
        .collect();
    shards.sort();
    if shards.is_empty() {
        return Err(EvalError::field(
            dir,
            "android_control-*",
            "no AndroidControl TFRecord shard is here",
        ));
    }
    let test = test_split(dir)?;
    let mut steps = Vec::new();
    for shard in &shards {
        let file = std::fs::File::open(shard).map_err(EvalError::io("open", shard))?;
        let records = tfrecord::read_records(flate2::read::MultiGzDecoder::new(file))
            .map_err(|e| EvalError::field(shard, "(TFRecord framing)", e))?;
        for (r, bytes) in records.iter().enumerate() {
            let ex = Example::decode(bytes.as_slice()).map_err(|e| {
                EvalError::field(
                    shard,
                    format!("record {r}"),
                    format!("not a tf.train.Example: {e}"),
                )
            })?;
            let episode = Episode::parse(shard, r, &ex)?;
            if test.as_ref().is_some_and(|t| !t.contains(&episode.id)) {
                continue;
            }
            episode.steps(shard, r, level, &mut steps)?;
        }
    }
    Ok(Dataset {
        bench: match level {
            Level::Low => Bench::AndroidControlLow,
            Level::High => Bench::AndroidControlHigh,
        },
        root: dir.to_path_buf(),
        steps,
    })
}

fn test_split(dir: &Path) -> Result<Option<BTreeSet<i64>>, EvalError> {
    let path = dir.join(SPLITS);
    if !path.exists() {
        return Ok(None);
    }
    let doc = read_json(&path)?;
    let f = Fields::new(&path, "", &doc);
    let ids = f
        .get("test")?
        .as_array()
        .ok_or_else(|| f.problem("test", "expected an array of episode ids"))?;
    ids.iter()
        .map(|v| {
            v.as_i64()
                .ok_or_else(|| f.problem("test", format!("{v} is not an integer id")))
        })
        .collect::<Result<BTreeSet<_>, _>>()
        .map(Some)
}

struct Episode {
    id: i64,
    goal: String,
    screenshots: Vec<Vec<u8>>,
    trees: Vec<Vec<u8>>,
    widths: Vec<i64>,
    heights: Vec<i64>,
    actions: Vec<Vec<u8>>,
    instructions: Vec<Vec<u8>>,
}

impl Episode {
    fn parse(shard: &Path, r: usize, ex: &Example) -> Result<Episode, EvalError> {
        let empty = HashMap::new();
        let map = ex.features.as_ref().map_or(&empty, |f| &f.feature);
        let at = |name: &str| format!("record {r}: {name}");
        let bytes = |name: &str| -> Result<Vec<Vec<u8>>, EvalError> {
            match map.get(name).and_then(|f| f.kind.as_ref()) {
                Some(Kind::BytesList(b)) => Ok(b.value.clone()),
                Some(_) => Err(EvalError::field(shard, at(name), "expected a bytes list")),
                None => Err(EvalError::field(shard, at(name), "missing")),
            }
        };
        let ints = |name: &str| -> Result<Vec<i64>, EvalError> {
            match map.get(name).and_then(|f| f.kind.as_ref()) {
                Some(Kind::Int64List(b)) => Ok(b.value.clone()),
                Some(_) => Err(EvalError::field(shard, at(name), "expected an int64 list")),
                None => Err(EvalError::field(shard, at(name), "missing")),
            }
        };
        let id = *ints("episode_id")?
            .first()
            .ok_or_else(|| EvalError::field(shard, at("episode_id"), "empty"))?;
        let goal = bytes("goal")?
            .first()
            .map(|g| String::from_utf8_lossy(g).into_owned())
            .ok_or_else(|| EvalError::field(shard, at("goal"), "empty"))?;
        let ep = Episode {
            id,
            goal,
            screenshots: bytes("screenshots")?,
            trees: bytes("accessibility_trees")?,
            widths: ints("screenshot_widths")?,
            heights: ints("screenshot_heights")?,
            actions: bytes("actions")?,
            instructions: bytes("step_instructions")?,
        };
        let n = ep.actions.len();
        let checks = [
            ("screenshots", ep.screenshots.len(), n + 1),
            ("accessibility_trees", ep.trees.len(), ep.screenshots.len()),
            ("screenshot_widths", ep.widths.len(), ep.screenshots.len()),
            ("screenshot_heights", ep.heights.len(), ep.screenshots.len()),
            ("step_instructions", ep.instructions.len(), n),
        ];
        for (name, have, want) in checks {
            if have != want {
                return Err(EvalError::field(
                    shard,
                    at(name),
                    format!("episode {id} has {have}, expected {want} ({n} actions)"),
                ));
            }
        }
        Ok(ep)
    }

    fn steps(
        &self,
        shard: &Path,
        r: usize,
        level: Level,
        out: &mut Vec<EvalStep>,
    ) -> Result<(), EvalError> {
        let n = self.actions.len() as u32;
        for (k, raw) in self.actions.iter().enumerate() {
            let field = format!("record {r} (episode {}): actions[{k}]", self.id);
            let (w, h) = (self.widths[k], self.heights[k]);
            if w <= 0 || h <= 0 {
                return Err(EvalError::field(
                    shard,
                    field,
                    format!("screen size {w}x{h}"),
                ));
            }
            let (w, h) = (w as u32, h as u32);
            let target = parse_action(raw, w, h).map_err(|e| EvalError::field(shard, &field, e))?;
            let forest = A11yForest::decode(self.trees[k].as_slice()).map_err(|e| {
                EvalError::field(
                    shard,
                    format!("record {r} (episode {}): accessibility_trees[{k}]", self.id),
                    format!("not an AndroidAccessibilityForest: {e}"),
                )
            })?;
            let ui = elements(&forest);
            let target_box = target.point().and_then(|p| {
                let (px, py) = ((p.x * w as f32) as i32, (p.y * h as f32) as i32);
                ui.iter()
                    .filter(|e| e.bounds.contains(px, py))
                    .min_by_key(|e| e.bounds.area())
                    .map(|e| NormBox::from_bounds(&e.bounds, w, h))
            });
            let low = String::from_utf8_lossy(&self.instructions[k]).into_owned();
            out.push(EvalStep {
                id: format!("{}-{k}", self.id),
                episode: self.id.to_string(),
                index: k as u32,
                episode_len: n,
                goal: self.goal.clone(),
                instruction: match level {
                    Level::Low => low,
                    Level::High => self.goal.clone(),
                },
                shot: Shot::Png(Arc::new(self.screenshots[k].clone())),
                width: w,
                height: h,
                ui: Some(Arc::new(ui)),
                target,
                target_box,
                group: "all".into(),
            });
        }
        Ok(())
    }
}

/// AndroidControl's action JSON (absolute pixels) as ours.
pub fn parse_action(raw: &[u8], width: u32, height: u32) -> Result<Action, String> {
    let v: serde_json::Value = serde_json::from_slice(raw).map_err(|e| format!("not JSON: {e}"))?;
    let kind = v["action_type"]
        .as_str()
        .ok_or("action_type: missing or not a string")?;
    let num = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| format!("{kind}: {k}: missing or not a number"))
    };
    let text = |k: &str| {
        v[k].as_str()
            .map(str::to_string)
            .ok_or_else(|| format!("{kind}: {k}: missing or not a string"))
    };
    let point = || -> Result<Point, String> {
        let p = Point::from_pixels(num("x")? as f32, num("y")? as f32, width, height);
        if p.is_on_screen() {
            Ok(p)
        } else {
            Err(format!(
                "{kind}: ({}, {}) is off the {width}x{height} screen",
                v["x"], v["y"]
            ))
        }
    };
    Ok(match kind {
        "click" => {
            let p = point()?;
            Action::click(p.x, p.y)
        }
        "long_press" => {
            let p = point()?;
            Action::LongPress { x: p.x, y: p.y }
        }
        "scroll" => {
            let d = text("direction")?;
            Action::scroll(
                ScrollDirection::parse(&d)
                    .ok_or_else(|| format!("scroll: direction {d:?} is not up/down/left/right"))?,
            )
        }
        "open_app" => Action::OpenApp {
            app: text("app_name")?,
        },
        "input_text" => Action::InputText {
            text: text("text")?,
        },
        "navigate_home" => Action::NavigateHome,
        "navigate_back" => Action::NavigateBack,
        "wait" => Action::Wait,
        other => {
            return Err(format!(
                "action_type {other:?} is not an AndroidControl action"
            ))
        }
    })
}

/// Our action as AndroidControl's JSON; `None` for actions it has no encoding for (complete,
/// impossible: its episodes end without one).
pub fn encode_action(a: &Action, width: u32, height: u32) -> Option<serde_json::Value> {
    Some(match a {
        Action::Click { x, y } => {
            let (px, py) = Point::new(*x, *y).to_pixels(width, height);
            json!({"action_type": "click", "x": px, "y": py})
        }
        Action::LongPress { x, y } => {
            let (px, py) = Point::new(*x, *y).to_pixels(width, height);
            json!({"action_type": "long_press", "x": px, "y": py})
        }
        Action::Scroll { direction, .. } => {
            json!({"action_type": "scroll", "direction": direction.as_str()})
        }
        Action::OpenApp { app } => json!({"action_type": "open_app", "app_name": app}),
        Action::InputText { text } => json!({"action_type": "input_text", "text": text}),
        Action::NavigateHome => json!({"action_type": "navigate_home"}),
        Action::NavigateBack => json!({"action_type": "navigate_back"}),
        Action::Wait => json!({"action_type": "wait"}),
        Action::Complete { .. } | Action::Impossible => return None,
    })
}

/// The forest's nodes as our UI elements, windows in layer order (bottom first).
fn elements(forest: &A11yForest) -> Vec<UiElement> {
    let mut windows: Vec<&A11yWindow> = forest.windows.iter().collect();
    windows.sort_by_key(|w| w.layer);
    windows
        .iter()
        .filter_map(|w| w.tree.as_ref())
        .flat_map(|t| t.nodes.iter())
        .map(|n| {
            let b = n.bounds_in_screen.clone().unwrap_or_default();
            UiElement {
                text: n.text.clone(),
                content_desc: n.content_description.clone(),
                resource_id: n.view_id_resource_name.clone(),
                class: n.class_name.clone(),
                package: n.package_name.clone(),
                bounds: Bounds::new(b.left, b.top, b.right, b.bottom),
                clickable: n.is_clickable,
                long_clickable: n.is_long_clickable,
                scrollable: n.is_scrollable,
                editable: n.is_editable,
                checkable: n.is_checkable,
                checked: n.is_checked,
                focused: n.is_focused,
                enabled: n.is_enabled,
            }
        })
        .collect()
}

fn forest(tree: &[UiElement], width: u32, height: u32) -> A11yForest {
    let rect = |b: &Bounds| A11yRect {
        left: b.left,
        top: b.top,
        right: b.right,
        bottom: b.bottom,
    };
    let nodes = tree
        .iter()
        .enumerate()
        .map(|(i, e)| A11yNode {
            unique_id: i as i32,
            bounds_in_screen: Some(rect(&e.bounds)),
            class_name: e.class.clone(),
            content_description: e.content_desc.clone(),
            package_name: e.package.clone(),
            text: e.text.clone(),
            view_id_resource_name: e.resource_id.clone(),
            is_checkable: e.checkable,
            is_checked: e.checked,
            is_clickable: e.clickable,
            is_editable: e.editable,
            is_enabled: e.enabled,
            is_focused: e.focused,
            is_long_clickable: e.long_clickable,
            is_scrollable: e.scrollable,
            is_visible_to_user: true,
        })
        .collect();
    A11yForest {
        windows: vec![A11yWindow {
            bounds_in_screen: Some(rect(&Bounds::new(0, 0, width as i32, height as i32))),
            layer: 0,
            tree: Some(A11yTree { nodes }),
        }],
    }
}

/// Writes one GZIP TFRecord shard and `splits.json` (every episode in `test`). Returns the
/// number of episodes written.
pub fn write(dir: &Path, episodes: &[RecordedEpisode]) -> Result<usize, EvalError> {
    create_dir(dir)?;
    let path = dir.join(format!("{SHARD_PREFIX}-00000-of-00001"));
    let file = std::fs::File::create(&path).map_err(EvalError::io("create", &path))?;
    let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
    let mut ids = Vec::new();
    for (n, ep) in episodes.iter().enumerate() {
        let (w, h) = (ep.width, ep.height);
        let mut shots = Vec::new();
        let mut trees = Vec::new();
        let mut actions = Vec::new();
        let mut instructions = Vec::new();
        for step in &ep.steps {
            let Some(a) = encode_action(&step.action, w, h) else {
                continue;
            };
            shots.push(step.png.as_ref().clone());
            trees.push(forest(&step.tree, w, h).encode_to_vec());
            actions.push(a.to_string().into_bytes());
            instructions.push(step.instruction.clone().into_bytes());
        }
        if actions.is_empty() {
            continue;
        }
        shots.push(ep.final_png.as_ref().clone());
        trees.push(forest(&ep.final_tree, w, h).encode_to_vec());
        let id = 1000 + n as i64;
        ids.push(id);
        let count = shots.len();
        let feature: HashMap<String, Feature> = [
            ("episode_id", Feature::ints(vec![id])),
            (
                "goal",
                Feature::bytes(vec![ep.task.instruction.clone().into_bytes()]),
            ),
            ("screenshots", Feature::bytes(shots)),
            ("accessibility_trees", Feature::bytes(trees)),
            (
                "screenshot_widths",
                Feature::ints(vec![i64::from(w); count]),
            ),
            (
                "screenshot_heights",
                Feature::ints(vec![i64::from(h); count]),
            ),
            ("actions", Feature::bytes(actions)),
            ("step_instructions", Feature::bytes(instructions)),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let ex = Example {
            features: Some(Features { feature }),
        };
        tfrecord::write_record(&mut gz, &ex.encode_to_vec())
            .map_err(EvalError::io("write", &path))?;
    }
    gz.finish()
        .and_then(|mut f| f.flush())
        .map_err(EvalError::io("write", &path))?;
    let splits = json!({"train": [], "validation": [], "test": ids});
    write_file(&dir.join(SPLITS), splits.to_string().as_bytes())?;
    Ok(ids.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_round_trip_through_pixels() {
        let (w, h) = (1080, 2400);
        for a in [
            Action::click(0.5, 0.25),
            Action::LongPress { x: 0.1, y: 0.9 },
            Action::scroll(ScrollDirection::Down),
            Action::OpenApp {
                app: "Clock".into(),
            },
            Action::InputText { text: "hi".into() },
            Action::NavigateBack,
            Action::NavigateHome,
            Action::Wait,
        ] {
            let j = encode_action(&a, w, h).unwrap().to_string();
            assert_eq!(parse_action(j.as_bytes(), w, h).unwrap(), a, "{j}");
        }
        assert!(encode_action(&Action::Impossible, w, h).is_none());
    }

    #[test]
    fn bad_actions_name_the_field() {
        let e = parse_action(br#"{"action_type": "click", "x": 5}"#, 100, 100).unwrap_err();
        assert!(e.contains("y: missing"), "{e}");
        let e =
            parse_action(br#"{"action_type": "click", "x": 500, "y": 5}"#, 100, 100).unwrap_err();
        assert!(e.contains("off the 100x100 screen"), "{e}");
        let e = parse_action(
            br#"{"action_type": "scroll", "direction": "sideways"}"#,
            1,
            1,
        )
        .unwrap_err();
        assert!(e.contains("sideways"), "{e}");
        assert!(parse_action(b"{", 1, 1).unwrap_err().contains("not JSON"));
    }
}
