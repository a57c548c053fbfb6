//! ScreenSpot (SeeClick, v1 layout): `screenspot_mobile.json`, `screenspot_desktop.json` and
//! `screenspot_web.json` (any of them), each an array of `{"img_filename", "bbox": [x, y, w, h]
//! in pixels, "instruction", "data_type": "text" | "icon", "data_source"}`, with the images in
//! `screenspot_imgs/`. Each sample is a one-step episode whose ground truth is a click at the
//! box centre; SeeClick scores a point inside the box, edges included.

use std::path::Path;

use serde_json::json;

use crate::action::Action;

use super::fixtures::{create_dir, write_file, RecordedEpisode};
use super::metrics::NormBox;
use super::{read_json, Bench, Dataset, EvalError, EvalStep, Fields, Shot};

/// The platform files, in the paper's column order.
pub const PLATFORMS: [&str; 3] = ["mobile", "desktop", "web"];
pub const IMAGES: &str = "screenspot_imgs";

/// Reads every platform file present under `dir`.
pub fn load(dir: &Path) -> Result<Dataset, EvalError> {
    let mut steps = Vec::new();
    let mut found = false;
    for platform in PLATFORMS {
        let path = dir.join(format!("screenspot_{platform}.json"));
        if !path.exists() {
            continue;
        }
        found = true;
        let doc = read_json(&path)?;
        let entries = doc
            .as_array()
            .ok_or_else(|| EvalError::field(&path, "(whole file)", "expected a JSON array"))?;
        for (i, entry) in entries.iter().enumerate() {
            steps.push(sample(dir, &path, platform, i, entry)?);
        }
    }
    if !found {
        return Err(EvalError::field(
            dir,
            "screenspot_{mobile,desktop,web}.json",
            "none of the ScreenSpot annotation files is here",
        ));
    }
    Ok(Dataset {
        bench: Bench::ScreenSpot,
        root: dir.to_path_buf(),
        steps,
    })
}

fn sample(
    dir: &Path,
    path: &Path,
    platform: &str,
    i: usize,
    entry: &serde_json::Value,
) -> Result<EvalStep, EvalError> {
    let f = Fields::new(path, format!("entry {i}"), entry);
    let img = f.str("img_filename")?;
    let bbox = f.nums("bbox", 4)?;
    let instruction = f.str("instruction")?.to_string();
    let data_type = f.str("data_type")?;
    if !matches!(data_type, "text" | "icon") {
        return Err(f.problem(
            "data_type",
            format!("expected text or icon, got {data_type:?}"),
        ));
    }
    let image = dir.join(IMAGES).join(img);
    let (width, height) = image::image_dimensions(&image)
        .map_err(|e| f.problem("img_filename", format!("{}: {e}", image.display())))?;
    let (x, y, w, h) = (bbox[0], bbox[1], bbox[2], bbox[3]);
    if w <= 0.0 || h <= 0.0 || x < 0.0 || y < 0.0 {
        return Err(f.problem(
            "bbox",
            format!("{bbox:?} is not [x, y, w, h] with w, h > 0"),
        ));
    }
    let (iw, ih) = (f64::from(width), f64::from(height));
    let b = NormBox::new(
        (x / iw) as f32,
        (y / ih) as f32,
        ((x + w) / iw) as f32,
        ((y + h) / ih) as f32,
    );
    let id = format!("{platform}-{i}");
    Ok(EvalStep {
        episode: id.clone(),
        id,
        index: 0,
        episode_len: 1,
        goal: instruction.clone(),
        instruction,
        shot: Shot::File(image),
        width,
        height,
        ui: None,
        target: Action::click((b.left + b.right) / 2.0, (b.top + b.bottom) / 2.0),
        target_box: Some(b),
        group: format!("{platform}/{data_type}"),
    })
}

/// Writes a mobile ScreenSpot set: one sample per oracle tap on a labelled element. Returns
/// the number of samples.
pub fn write(dir: &Path, episodes: &[RecordedEpisode]) -> Result<usize, EvalError> {
    create_dir(&dir.join(IMAGES))?;
    let mut entries = Vec::new();
    for ep in episodes {
        for (k, step) in ep.steps.iter().enumerate() {
            let Some(t) = step.target.as_ref() else {
                continue;
            };
            if !matches!(step.action, Action::Click { .. })
                || t.label().is_empty()
                || t.bounds.is_empty()
            {
                continue;
            }
            let name = format!("{}_{k}.png", ep.id);
            write_file(&dir.join(IMAGES).join(&name), &step.png)?;
            let b = t.bounds;
            entries.push(json!({
                "img_filename": name,
                "bbox": [b.left, b.top, b.width(), b.height()],
                "instruction": t.label(),
                "data_type": if t.text.is_empty() { "icon" } else { "text" },
                "data_source": "android",
            }));
        }
    }
    let body = serde_json::to_vec_pretty(&entries).map_err(|e| EvalError::Output(e.to_string()))?;
    write_file(&dir.join("screenspot_mobile.json"), &body)?;
    Ok(entries.len())
}
