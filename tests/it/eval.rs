//! `segactl eval` as a user runs it: fixtures, the oracle's full marks, the model policy (a
//! clear error without a checkpoint, a table with one), and a predictions file with a broken
//! line.

use crate::common::{scratch, segactl, text};

#[test]
fn eval_screenspot_oracle_model_and_predictions() {
    let dir = scratch("eval", "cli");
    let fx = dir.join("fixtures");
    crate::common::make_fixtures(&fx, "settings.wifi,contacts.add");
    let data = fx.join("screenspot");
    let out = dir.join("out");
    let o = segactl(&[
        "eval",
        "--bench",
        "screenspot",
        "--data",
        data.to_str().unwrap(),
        "--policy",
        "oracle",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("Mobile Text") && t.contains("Avg"), "{t}");
    let row = t
        .lines()
        .find(|l| l.starts_with("oracle"))
        .expect("the oracle's row");
    assert!(row.trim_end().ends_with("100.0"), "{row}");
    let table = std::fs::read_to_string(out.join("screenspot/table.csv")).unwrap();
    assert!(table.lines().nth(1).unwrap().ends_with("100.00"), "{table}");

    let o = segactl(&[
        "eval",
        "--bench",
        "screenspot",
        "--data",
        data.to_str().unwrap(),
        "--policy",
        "model",
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--policy model needs --model DIR"),
        "{}",
        text(&o)
    );
    // sega-tiny with random weights: it runs, and scores what random weights score.
    let model = dir.join("sega-tiny");
    let o = segactl(&[
        "model",
        "init",
        "--out",
        model.to_str().unwrap(),
        "--vocab-size",
        "2048",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = segactl(&[
        "eval",
        "--bench",
        "screenspot",
        "--data",
        data.to_str().unwrap(),
        "--policy",
        "model",
        "--model",
        model.to_str().unwrap(),
        "--max-new-tokens",
        "4",
        "--limit",
        "6",
        "--out",
        dir.join("model-out").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.lines().any(|l| l.starts_with("model:sega-tiny")),
        "the model's row: {t}"
    );

    let preds = dir.join("preds.jsonl");
    std::fs::write(
        &preds,
        "{\"id\": \"mobile-0\", \"action\": {\"type\": \"click\", \"x\": 0.5}}\nnot json\n",
    )
    .unwrap();
    let o = segactl(&[
        "eval",
        "--bench",
        "screenspot",
        "--data",
        data.to_str().unwrap(),
        "--predictions",
        preds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("2 unparsable lines") && t.contains("line 2"),
        "{t}"
    );

    let o = segactl(&[
        "eval",
        "--bench",
        "guiodyssey",
        "--data",
        dir.join("nope").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("nope"), "{}", text(&o));
}
