//! GUIOdyssey (Lu et al. 2024) as released: `annotations/<episode_id>.json`, screenshots in
//! `screenshots/`, and split files `splits/{random,task,device,app}_split.json` (`{"train",
//! "test"}` lists of annotation file names). An episode is `{episode_id, device_info: {w, h},
//! task_info: {category, instruction, …}, step_length, steps: [{step, screenshot, action, info,
//! ps}]}`; when `splits/random_split.json` exists its test list is evaluated, else every file.
//!
//! Coordinates are on a 0–1000 grid. `CLICK` carries `[[x, y]]` or a key (`KEY_HOME`,
//! `KEY_BACK`; `KEY_APPSELECT` has no counterpart in our action space and its steps are
//! skipped and counted); `SCROLL` carries the finger's start and end points, so the content
//! direction is the opposite of the finger's (GUIOdyssey's own converter labels a finger moving
//! up `SCROLL: UP`; we call that scrolling down). `TEXT` (documented as `TYPE`) carries the
//! text; `COMPLETE` and `INCOMPLETE` (`IMPOSSIBLE`) end the episode. A step's optional
//! `sam2_bbox` (`[x1, y1, x2, y2]`, 0–1000, in later releases) is the target box of
//! GUIOdyssey's click rule.

use std::path::Path;

use serde_json::{json, Value};

use crate::action::{Action, Point, ScrollDirection};

use super::fixtures::{create_dir, write_file, RecordedEpisode};
use super::metrics::NormBox;
use super::{read_json, Bench, Dataset, EvalError, EvalStep, Fields, Shot};

pub const SPLIT: &str = "splits/random_split.json";

/// Reads the random split's test episodes (or every annotation) under `dir`.
pub fn load(dir: &Path) -> Result<Dataset, EvalError> {
    let anno = dir.join("annotations");
    let files: Vec<String> = if dir.join(SPLIT).exists() {
        let path = dir.join(SPLIT);
        let doc = read_json(&path)?;
        let f = Fields::new(&path, "", &doc);
        f.get("test")?
            .as_array()
            .ok_or_else(|| f.problem("test", "expected a list of annotation file names"))?
            .iter()
            .map(|v| {
                let name = v
                    .as_str()
                    .ok_or_else(|| f.problem("test", format!("{v} is not a name")))?;
                Ok(if name.ends_with(".json") {
                    name.to_string()
                } else {
                    format!("{name}.json")
                })
            })
            .collect::<Result<_, EvalError>>()?
    } else {
        let mut names: Vec<String> = std::fs::read_dir(&anno)
            .map_err(EvalError::io("list", &anno))?
            .filter_map(Result::ok)
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| n.ends_with(".json"))
            .collect();
        names.sort();
        names
    };
    let mut steps = Vec::new();
    let mut skipped = Vec::new();
    for name in files {
        episode(dir, &anno.join(&name), &mut steps, &mut skipped)?;
    }
    if steps.is_empty() {
        return Err(EvalError::field(
            &anno,
            "(directory)",
            "no GUIOdyssey steps found",
        ));
    }
    for s in &skipped {
        tracing::warn!("guiodyssey: skipped {s}");
    }
    Ok(Dataset {
        bench: Bench::GuiOdyssey,
        root: dir.to_path_buf(),
        steps,
    })
}

fn episode(
    dir: &Path,
    path: &Path,
    out: &mut Vec<EvalStep>,
    skipped: &mut Vec<String>,
) -> Result<(), EvalError> {
    let doc = read_json(path)?;
    let f = Fields::new(path, "", &doc);
    let id = f.str("episode_id")?.to_string();
    let device = Fields::new(path, "device_info", f.get("device_info")?);
    let (w, h) = (device.num("w")?, device.num("h")?);
    if w < 1.0 || h < 1.0 {
        return Err(device.problem("w", format!("screen size {w}x{h}")));
    }
    let task = Fields::new(path, "task_info", f.get("task_info")?);
    let instruction = task.str("instruction")?.to_string();
    let category = task.str("category")?.to_string();
    let raw_steps = f
        .get("steps")?
        .as_array()
        .ok_or_else(|| f.problem("steps", "expected an array"))?;
    let first = out.len();
    for (k, s) in raw_steps.iter().enumerate() {
        let sf = Fields::new(path, format!("steps[{k}]"), s);
        let action = sf.str("action")?;
        let Some(target) =
            parse_action(action, sf.get("info")?).map_err(|e| sf.problem("info", e))?
        else {
            skipped.push(format!(
                "{}: steps[{k}] ({action} {})",
                path.display(),
                s["info"]
            ));
            continue;
        };
        let target_box = match s.get("sam2_bbox") {
            None | Some(Value::Null) => None,
            Some(_) => {
                let b = sf.nums("sam2_bbox", 4)?;
                let t = |v: f64| (v / 1000.0) as f32;
                Some(NormBox::new(t(b[0]), t(b[1]), t(b[2]), t(b[3])))
            }
        };
        out.push(EvalStep {
            id: format!("{id}-{k}"),
            episode: id.clone(),
            index: k as u32,
            episode_len: 0,
            goal: instruction.clone(),
            instruction: instruction.clone(),
            shot: Shot::File(dir.join("screenshots").join(sf.str("screenshot")?)),
            width: w as u32,
            height: h as u32,
            ui: None,
            target,
            target_box,
            group: category.clone(),
        });
    }
    let n = (out.len() - first) as u32;
    for s in &mut out[first..] {
        s.episode_len = n;
    }
    Ok(())
}

/// A GUIOdyssey action as ours; `Ok(None)` for a key with no counterpart (`KEY_APPSELECT`).
pub fn parse_action(action: &str, info: &Value) -> Result<Option<Action>, String> {
    let point = |v: &Value| -> Result<Point, String> {
        match v.as_array().map(Vec::as_slice) {
            Some([x, y]) => match (x.as_f64(), y.as_f64()) {
                (Some(x), Some(y))
                    if (0.0..=1000.0).contains(&x) && (0.0..=1000.0).contains(&y) =>
                {
                    Ok(Point::from_thousandths(x as f32, y as f32))
                }
                _ => Err(format!("{v} is not a point on the 0-1000 grid")),
            },
            _ => Err(format!("{v} is not [x, y]")),
        }
    };
    let points = |n: usize| -> Result<Vec<Point>, String> {
        let arr = info
            .as_array()
            .filter(|a| a.len() == n)
            .ok_or_else(|| format!("{action} expects {n} point(s), got {info}"))?;
        arr.iter().map(point).collect()
    };
    Ok(Some(match (action, info.as_str()) {
        ("CLICK" | "LONG_PRESS", Some("KEY_HOME")) | ("HOME", _) => Action::NavigateHome,
        ("CLICK" | "LONG_PRESS", Some("KEY_BACK")) | ("BACK", _) => Action::NavigateBack,
        ("CLICK" | "LONG_PRESS", Some("KEY_APPSELECT")) => return Ok(None),
        ("CLICK", _) => {
            let p = points(1)?[0];
            Action::click(p.x, p.y)
        }
        ("LONG_PRESS", _) => {
            let p = points(1)?[0];
            Action::LongPress { x: p.x, y: p.y }
        }
        ("SCROLL", _) => {
            let p = points(2)?;
            let direction = ScrollDirection::from_finger(p[0], p[1])
                .ok_or_else(|| format!("a scroll from {info} does not move"))?;
            Action::Scroll {
                direction,
                at: None,
                from: Some(p[0]),
                to: Some(p[1]),
            }
        }
        ("TEXT" | "TYPE", Some(text)) => Action::InputText {
            text: text.to_string(),
        },
        ("TEXT" | "TYPE", None) => return Err(format!("{action} expects the text, got {info}")),
        ("COMPLETE", _) => Action::Complete { answer: None },
        ("INCOMPLETE" | "IMPOSSIBLE", _) => Action::Impossible,
        (other, _) => return Err(format!("unknown action {other:?}")),
    }))
}

/// Our action as GUIOdyssey's `(action, info)`; `None` for what it cannot express (open app,
/// wait).
pub fn encode_action(a: &Action) -> Option<(&'static str, Value)> {
    let t = |p: Point| {
        let (x, y) = p.to_thousandths();
        json!([x, y])
    };
    Some(match a {
        Action::Click { x, y } => ("CLICK", json!([t(Point::new(*x, *y))])),
        Action::LongPress { x, y } => ("LONG_PRESS", json!([t(Point::new(*x, *y))])),
        Action::Scroll {
            direction,
            from,
            to,
            ..
        } => {
            let (s, e) = match (from, to) {
                (Some(s), Some(e)) => (*s, *e),
                _ => direction.finger_swipe(Point::new(0.5, 0.5), 0.4),
            };
            ("SCROLL", json!([t(s), t(e)]))
        }
        Action::InputText { text } => ("TEXT", json!(text)),
        Action::NavigateHome => ("CLICK", json!("KEY_HOME")),
        Action::NavigateBack => ("CLICK", json!("KEY_BACK")),
        Action::Complete { .. } => ("COMPLETE", json!("")),
        Action::Impossible => ("INCOMPLETE", json!("")),
        Action::OpenApp { .. } | Action::Wait => return None,
    })
}

/// Writes annotations, screenshots and `splits/random_split.json` (all in `test`) for the
/// episodes GUIOdyssey's action space can express. Returns how many it wrote.
pub fn write(dir: &Path, episodes: &[RecordedEpisode]) -> Result<usize, EvalError> {
    for sub in ["annotations", "screenshots", "splits"] {
        create_dir(&dir.join(sub))?;
    }
    let mut names = Vec::new();
    'episodes: for ep in episodes {
        let mut steps = Vec::new();
        for (k, s) in ep.steps.iter().enumerate() {
            let Some((action, info)) = encode_action(&s.action) else {
                continue 'episodes;
            };
            let shot = format!("{}_{k}.png", ep.id);
            write_file(&dir.join("screenshots").join(&shot), &s.png)?;
            let mut step =
                json!({"step": k, "screenshot": shot, "action": action, "info": info, "ps": ""});
            if let Some(t) = &s.target {
                let b = super::metrics::NormBox::from_bounds(&t.bounds, ep.width, ep.height);
                let g = |v: f32| (v * 1000.0).round() as i64;
                step["sam2_bbox"] = json!([g(b.left), g(b.top), g(b.right), g(b.bottom)]);
            }
            steps.push(step);
        }
        let doc = json!({
            "episode_id": ep.id,
            "device_info": {"product": "SimWorld", "release_version": "14", "sdk_version": "34",
                            "h": ep.height, "w": ep.width, "device_name": "Medium Phone"},
            "task_info": {
                "category": if ep.task.family == "cross_app" { "Multi_Apps" } else { "General_Tool" },
                "app": ep.task.apps,
                "meta_task": ep.task.template,
                "task": ep.task.instruction,
                "instruction": ep.task.instruction,
            },
            "step_length": steps.len(),
            "steps": steps,
        });
        let name = format!("{}.json", ep.id);
        let body = serde_json::to_vec_pretty(&doc).map_err(|e| EvalError::Output(e.to_string()))?;
        write_file(&dir.join("annotations").join(&name), &body)?;
        names.push(name);
    }
    let split = json!({"train": [], "test": names});
    write_file(&dir.join(SPLIT), split.to_string().as_bytes())?;
    Ok(names.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finger_up_is_content_down() {
        // GUIOdyssey labels this swipe "SCROLL: UP" (the finger's way); the content scrolls down.
        let a = parse_action("SCROLL", &json!([[500, 800], [500, 200]]))
            .unwrap()
            .unwrap();
        match a {
            Action::Scroll { direction, .. } => assert_eq!(direction, ScrollDirection::Down),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn keys_and_round_trip() {
        assert_eq!(
            parse_action("CLICK", &json!("KEY_BACK")).unwrap(),
            Some(Action::NavigateBack)
        );
        assert_eq!(
            parse_action("CLICK", &json!("KEY_APPSELECT")).unwrap(),
            None
        );
        for a in [
            Action::click(0.25, 0.5),
            Action::LongPress { x: 0.1, y: 0.2 },
            Action::InputText {
                text: "milk".into(),
            },
            Action::NavigateHome,
            Action::Complete { answer: None },
            Action::Impossible,
        ] {
            let (act, info) = encode_action(&a).unwrap();
            assert_eq!(parse_action(act, &info).unwrap(), Some(a));
        }
        for d in ScrollDirection::ALL {
            let (act, info) = encode_action(&Action::scroll(d)).unwrap();
            let back = parse_action(act, &info).unwrap().unwrap();
            assert!(matches!(back, Action::Scroll { direction, .. } if direction == d));
        }
    }

    #[test]
    fn malformed_info_is_explained() {
        assert!(parse_action("CLICK", &json!([[5000, 1]]))
            .unwrap_err()
            .contains("0-1000"));
        assert!(parse_action("SCROLL", &json!([[1, 1]]))
            .unwrap_err()
            .contains("2 point"));
        assert!(parse_action("FLY", &json!(""))
            .unwrap_err()
            .contains("unknown action"));
        assert!(parse_action("SCROLL", &json!([[5, 5], [5, 5]]))
            .unwrap_err()
            .contains("does not move"));
    }
}
